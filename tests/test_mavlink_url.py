"""parse_mavlink_url: every accepted form, and a named reason for every rejected one."""

from __future__ import annotations

import asyncio
import os
import select
import tty

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion.adapters.mavlink_transport import Transport
from cap_companion.adapters.mavlink_url import MavlinkUrl, parse_mavlink_url
from sim_vehicle.testing import free_tcp_port

VALID = [
    # url, parsed
    ("tcp:127.0.0.1:5760", MavlinkUrl("tcp", host="127.0.0.1", port=5760)),
    ("tcp:localhost:5770", MavlinkUrl("tcp", host="localhost", port=5770)),
    ("tcpin:0.0.0.0:5760", MavlinkUrl("tcpin", host="0.0.0.0", port=5760)),
    ("udpin:0.0.0.0:14550", MavlinkUrl("udpin", host="0.0.0.0", port=14550)),
    ("udpout:127.0.0.2:14550", MavlinkUrl("udpout", host="127.0.0.2", port=14550)),
    # pymavlink reads a bare udp: as a listener
    ("udp:127.0.0.1:14551", MavlinkUrl("udpin", host="127.0.0.1", port=14551)),
    ("UDPIN:127.0.0.1:65535", MavlinkUrl("udpin", host="127.0.0.1", port=65535)),
    ("  tcp:127.0.0.1:1  ", MavlinkUrl("tcp", host="127.0.0.1", port=1)),
    ("/dev/ttyAMA0,921600", MavlinkUrl("serial", device="/dev/ttyAMA0", baud=921600)),
    ("/dev/ttyUSB0", MavlinkUrl("serial", device="/dev/ttyUSB0", baud=115200)),
    ("/dev/pts/3,57600", MavlinkUrl("serial", device="/dev/pts/3", baud=57600)),
    ("/dev/serial/by-id/usb-ArduPilot_fmuv3-if00,115200",
     MavlinkUrl("serial", device="/dev/serial/by-id/usb-ArduPilot_fmuv3-if00", baud=115200)),
    ("COM3", MavlinkUrl("serial", device="COM3", baud=115200)),
    ("COM12,57600", MavlinkUrl("serial", device="COM12", baud=57600)),
]

INVALID = [
    # url, words the error must contain
    ("tcp:127.0.0.1:notaport", "port 'notaport' is not a number"),
    ("udpin:127.0.0.1:", "port '' is not a number"),
    ("udp:127.0.0.1:99999", "port 99999 is outside 1..65535"),
    ("tcp:127.0.0.1:0", "port 0 is outside 1..65535"),
    ("tcp:127.0.0.1:-5", "port '-5' is not a number"),
    ("tcp:127.0.0.1", "expected tcp:HOST:PORT"),
    ("tcp:", "expected tcp:HOST:PORT"),
    ("tcp::5760", "no host"),
    ("udpout:my host:14550", "white space"),
    ("tcp:[::1]:5760", "expected tcp:HOST:PORT"),
    ("udpp:127.0.0.1:14550", "unknown scheme 'udpp'"),
    ("serial:/dev/ttyUSB0", "unknown scheme 'serial'"),
    ("127.0.0.1:14550", "has no scheme: write udpin:127.0.0.1:14550"),
    ("/dev/ttyUSB0:57600", "the baud rate follows a comma"),
    ("/dev/ttyUSB0,fast", "baud 'fast' is not a number"),
    ("/dev/ttyUSB0,0", "baud must be positive"),
    ("/dev/ttyUSB0,115200,8N1", "expected DEVICE[,BAUD], got 3"),
    ("/dev/", "no device name"),
    ("COM3,", "baud '' is not a number"),
    ("ttyUSB0", "neither a network URL nor a serial device"),
    ("", "empty MAVLink URL"),
    ("   ", "empty MAVLink URL"),
]


@pytest.mark.parametrize(("url", "parsed"), VALID, ids=[v[0] for v in VALID])
def test_accepted_forms(url: str, parsed: MavlinkUrl) -> None:
    got = parse_mavlink_url(url)
    assert got == parsed
    # The canonical form parses back to the same address.
    assert parse_mavlink_url(str(got)) == got


@pytest.mark.parametrize(("url", "reason"), INVALID, ids=[v[0] or "empty" for v in INVALID])
def test_rejected_forms_name_the_problem(url: str, reason: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_mavlink_url(url)
    assert reason in str(err.value), str(err.value)


def test_a_parsed_serial_url_opens_a_real_pty_through_the_companions_transport() -> None:
    """What the companion does with it: its transport opens the device at that baud, and
    MAVLink crosses the line both ways."""
    master_fd, slave_fd = os.openpty()
    tty.setraw(slave_fd)
    url = parse_mavlink_url(f"{os.ttyname(slave_fd)},57600")
    got: list[bytes] = []

    async def main() -> None:
        link = Transport(url, got.append)
        task = asyncio.create_task(link.run())
        try:
            for _ in range(200):
                if link.connected:
                    break
                await asyncio.sleep(0.02)
            assert link._serial.baudrate == 57600
            own = mavlink.MAVLink(None, srcSystem=7, srcComponent=191)
            assert link.write(own.heartbeat_encode(18, 8, 0, 0, 4).pack(own))
            peer = mavlink.MAVLink(None)
            heard: list = []
            for _ in range(250):
                if select.select([master_fd], [], [], 0)[0]:
                    heard += peer.parse_buffer(os.read(master_fd, 280)) or []
                if heard:
                    break
                await asyncio.sleep(0.02)
            assert heard[0].get_type() == "HEARTBEAT" and heard[0].get_srcSystem() == 7
            vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            os.write(master_fd, vehicle.heartbeat_encode(1, 3, 0, 0, 3).pack(vehicle))
            for _ in range(250):
                if got:
                    break
                await asyncio.sleep(0.02)
            msgs = mavlink.MAVLink(None).parse_buffer(b"".join(got)) or []
            assert msgs and msgs[0].get_srcSystem() == 1
        finally:
            link.close()
            task.cancel()

    try:
        asyncio.run(main())
    finally:
        os.close(master_fd)
        os.close(slave_fd)


def test_tcpin_serves_one_autopilot_at_a_time_and_the_next_after_it_leaves() -> None:
    """tcpin: the companion listens; an autopilot (or router) connects, goes away, and the
    next connection is served, all on real loopback sockets."""

    port = free_tcp_port()
    got: list[bytes] = []

    async def main() -> None:
        link = Transport(parse_mavlink_url(f"tcpin:127.0.0.1:{port}"), got.append)
        task = asyncio.create_task(link.run())
        try:
            for payload in (b"first", b"second"):
                for _ in range(100):
                    try:
                        reader, writer = await asyncio.open_connection("127.0.0.1", port)
                        break
                    except OSError:
                        await asyncio.sleep(0.02)
                writer.write(payload)
                await writer.drain()
                for _ in range(250):
                    if b"".join(got).endswith(payload):
                        break
                    await asyncio.sleep(0.02)
                assert link.connected and link.write(b"reply")
                assert await asyncio.wait_for(reader.read(5), 5) == b"reply"
                writer.close()
                await writer.wait_closed()
                for _ in range(250):
                    if not link.connected:
                        break
                    await asyncio.sleep(0.02)
            assert b"".join(got) == b"firstsecond" and link.counts["opens"] == 2
        finally:
            link.close()
            task.cancel()

    asyncio.run(main())
