"""Links of a real sim-vehicle process: SERIAL0..2 TCP ports with their own stream rates,
`--out` URL forms and PX4 SITL's UDP layout."""

from __future__ import annotations

import contextlib
import socket
import time

from pymavlink import mavutil

from mavlink_vocab.ports import px4_onboard_ports, serial_tcp_port, serial_tcp_ports, tcp_port
from sim_vehicle.testing import (
    Sim,
    command,
    connect,
    drain,
    free_udp_port,
    message_interval_us,
    recv,
    sim_span,
)

mav = mavutil.mavlink
HOME_ARGS = ("--home", "-35.3632621,149.1652374,584")


def _rate_hz(msgs: list) -> float:
    span_s = (msgs[-1].time_boot_ms - msgs[0].time_boot_ms) / 1000.0
    return (len(msgs) - 1) / span_s


def test_port_layout_is_ardupilot_sitls() -> None:
    assert serial_tcp_ports(0) == (5760, 5762, 5763)
    assert serial_tcp_ports(2, 1) == (5790, 5792, 5793)
    assert serial_tcp_port(0, 0, 0) == tcp_port(0) == 5760
    assert px4_onboard_ports(7) == (14587, 14547)  # the recorded PX4 instance 7


def test_stream_rates_are_per_link() -> None:
    """A companion on SERIAL0 silences GLOBAL_POSITION_INT and asks for ATTITUDE at 10 Hz; a
    ground station on SERIAL1 of the same vehicle keeps the default rates (4 Hz both), as
    ArduPilot keeps rates per channel. Rates are measured in simulated time."""
    with Sim(speedup=10, args=HOME_ARGS) as sim:
        companion = connect(sim.port(0, serial=0), source_system=sim.sysid())
        gcs = connect(sim.port(0, serial=1))
        assert command(companion, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1) == mav.MAV_RESULT_ACCEPTED
        assert command(companion, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_ATTITUDE, 100_000) == mav.MAV_RESULT_ACCEPTED
        # The companion: ATTITUDE at 10 Hz, no GLOBAL_POSITION_INT over 10 simulated s.
        attitude = sim_span(companion, 10.0, "ATTITUDE")
        assert 9.0 < _rate_hz(attitude) < 11.0
        seen = []
        t_end = attitude[-1].time_boot_ms + 5000
        while True:
            msg = recv(companion, ["ATTITUDE", "GLOBAL_POSITION_INT"])
            seen.append(msg.get_type())
            if msg.get_type() == "ATTITUDE" and msg.time_boot_ms > t_end:
                break
        assert "GLOBAL_POSITION_INT" not in seen
        # The ground station: both still at the MAV1_* defaults.
        assert 3.5 < _rate_hz(sim_span(gcs, 10.0, "GLOBAL_POSITION_INT")) < 4.5
        assert 3.5 < _rate_hz(sim_span(gcs, 10.0, "ATTITUDE")) < 4.5
        # GET_MESSAGE_INTERVAL answers for the asking link.
        assert message_interval_us(gcs, mav.MAVLINK_MSG_ID_ATTITUDE) == 250_000
        # REQUEST_DATA_STREAM on the ground station's link leaves the companion alone.
        gcs.mav.request_data_stream_send(sim.sysid(), 1, mav.MAV_DATA_STREAM_EXTRA1, 1, 1)
        # In effect once the next reply is in (not after a wall-clock pause).
        assert message_interval_us(gcs, mav.MAVLINK_MSG_ID_ATTITUDE) == 1_000_000
        assert 0.7 < _rate_hz(sim_span(gcs, 10.0, "ATTITUDE")) < 1.3
        assert 9.0 < _rate_hz(sim_span(companion, 5.0, "ATTITUDE")) < 11.0
        # A new client on SERIAL2 starts from the defaults.
        observer = connect(sim.port(0, serial=2))
        assert 3.5 < _rate_hz(sim_span(observer, 10.0, "GLOBAL_POSITION_INT")) < 4.5
        assert sim.alive()


def _udp_socket(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.5)
    return s


def _udp_messages(sock: socket.socket, want: str, timeout_s: float = 10.0) -> tuple:
    """The first `want` message on a UDP socket and the address it came from."""
    parser = mav.MAVLink(None, 255, 190)
    parser.robust_parsing = True
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(TimeoutError):
            data, addr = sock.recvfrom(65536)
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == want:
                    return msg, addr
    raise AssertionError(f"no {want} on UDP port {sock.getsockname()[1]}")


def test_out_url_forms_udpout_and_udpin() -> None:
    target = _udp_socket()
    listen_port = free_udp_port()
    args = (*HOME_ARGS, "--out", f"udpout:127.0.0.1:{target.getsockname()[1]}",
            "--out", f"udpin:127.0.0.1:{listen_port}")
    with Sim(speedup=10, args=args) as sim:
        hb, _ = _udp_messages(target, "HEARTBEAT")  # udpout: sent to us unasked
        assert hb.get_srcSystem() == sim.sysid()
        client = _udp_socket()
        gcs = mav.MAVLink(None, 255, 190)
        # udpin: silent until a client speaks, then it answers that client.
        client.sendto(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs),
                      ("127.0.0.1", listen_port))
        hb, addr = _udp_messages(client, "HEARTBEAT")
        assert hb.get_srcSystem() == sim.sysid() and addr == ("127.0.0.1", listen_port)
        request = mav.MAVLink_command_long_message(sim.sysid(), 1, mav.MAV_CMD_REQUEST_MESSAGE,
                                                   0, 148, 0, 0, 0, 0, 0, 0)
        client.sendto(request.pack(gcs), addr)
        assert _udp_messages(client, "AUTOPILOT_VERSION")[0].get_srcSystem() == sim.sysid()
        client.close()
    target.close()


def test_px4_udp_layout_onboard_link() -> None:
    """--px4-udp: vehicle n sends from 14580 + n to 14540 + n, as PX4 SITL's onboard link
    (where MAVSDK listens), and answers there."""
    with Sim(speedup=10, args=(*HOME_ARGS, "--flavour", "px4", "--px4-udp")) as sim:
        local, remote = px4_onboard_ports(sim.instance)
        sock = _udp_socket(remote)
        hb, addr = _udp_messages(sock, "HEARTBEAT")
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and addr == ("127.0.0.1", local)
        request = mav.MAVLink_command_long_message(sim.sysid(), 1, mav.MAV_CMD_REQUEST_MESSAGE,
                                                   0, 148, 0, 0, 0, 0, 0, 0)
        sock.sendto(request.pack(mav.MAVLink(None, 255, 190)), addr)
        assert _udp_messages(sock, "AUTOPILOT_VERSION")[0].get_srcSystem() == sim.sysid()
        # TCP SERIAL0 is still there.
        conn = connect(sim.port())
        assert conn.target_system == sim.sysid()
        sock.close()


def test_stream_rates_stay_with_the_port_across_reconnects() -> None:
    """ArduPilot keeps stream rates per serial port: a companion that reconnects to SERIAL0
    finds the rates it set there; a client on SERIAL1 starts from the defaults."""
    with Sim(speedup=10, args=HOME_ARGS) as sim:
        first = connect(sim.port(0, serial=0), source_system=sim.sysid())
        assert command(first, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_ATTITUDE, 100_000) == mav.MAV_RESULT_ACCEPTED
        assert command(first, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_VFR_HUD, -1) == mav.MAV_RESULT_ACCEPTED
        first.close()
        sim.wait_log("client 127.0.0.1")  # connected ...
        deadline = time.monotonic() + 10
        while not any(w in sim.log_text() for w in ("disconnected", "dropped")):  # ... gone
            assert time.monotonic() < deadline, sim.log_text()[-2000:]
            time.sleep(0.05)
        again = connect(sim.port(0, serial=0), source_system=sim.sysid())
        assert 9.0 < _rate_hz(sim_span(again, 10.0, "ATTITUDE")) < 11.0
        # Every message of 5 simulated s (sim_span keeps only the type it counts by).
        drain(again)
        first = recv(again, "GLOBAL_POSITION_INT").time_boot_ms
        seen: set[str] = set()
        while (msg := again.recv_match(blocking=True, timeout=10)) is not None:
            seen.add(msg.get_type())
            if msg.get_type() == "GLOBAL_POSITION_INT" and msg.time_boot_ms - first > 5000:
                break
        assert message_interval_us(again, mav.MAVLINK_MSG_ID_VFR_HUD) == -1  # still off
        assert "ATTITUDE" in seen and "VFR_HUD" not in seen
        other = connect(sim.port(0, serial=1))
        assert 3.5 < _rate_hz(sim_span(other, 10.0, "ATTITUDE")) < 4.5
