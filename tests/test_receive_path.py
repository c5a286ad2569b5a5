"""The companion's whole hello receive path under hostile input: CompanionRuntime._datagram
(peek, range screening, decoding, authentication, the hello gate, the radio model, the
neighbour table and its map merge at the next step, and every MCAP record about it) fed
mutated datagrams; afterwards the MCAP file must validate."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import random
import struct

import numpy as np
import pytest
from mcap.reader import make_reader

from cap_companion import hello as wire
from cap_companion.companion import Telemetry, VehicleStatus
from cap_companion.live_config import load_live_config, write_hello_keys
from cap_companion.runtime import CompanionRuntime
from sim_vehicle.testing import free_udp_port, multicast_group
from tests.fake_vehicle import FakeVehicle

# Values that broke something once, or sit on a boundary: 1.8e10 s is 1.8e19 ns, past u64.
NASTY_F64 = (1.8e10, 2e10, 1e10, 1e300, -1e300, float("inf"), float("-inf"), float("nan"),
             -0.0, 5e-324, 1e6 + 1, -1.0, 4e9)
NASTY_INT = (0, 1, 0x7FFF, 0x8000, 0xFFFF, 0xFFFF_FFFF, 0x8000_0000)


def runtime_in_search(tmp_path, *, signed: bool = False,
                      **cfg_over) -> tuple[CompanionRuntime, Telemetry]:
    """A runtime of UAV 0 whose companion is in SEARCH at t = 100 s (no sockets opened: the
    datagrams are handed to the receive path directly). With `signed`, the swarm has per-UAV
    Ed25519 keys (tmp_path/keys) and `rt.peer_keys[k]` signs as UAV k."""
    data = {"n_uavs": 4, "mission": {"start_s": 10, "duration_s": 1000},
            "hello_transport": {"mode": "multicast", "port": free_udp_port()},
            **cfg_over}
    cfg = load_live_config(data)
    if signed:
        cfg = write_hello_keys(cfg, tmp_path / "keys")
    rt = CompanionRuntime(cfg, 0, "fake", tmp_path, "run",
                          vehicle=lambda f, o, e: FakeVehicle(f, o, e))
    rt.peer_keys = [cfg.hello_keys(k) for k in range(cfg.n_uavs)] if signed else None
    tel = Telemetry(100.0, (3000.0, 3000.0), 100.0, (0.0, 20.0))
    rt.companion.phase = "SEARCH"
    rt.t_s, rt._last_tel = tel.t_s, tel
    rt.core.last_tel = tel
    rt._clock_now_known(tel.t_s)  # log records are written at once from here on
    return rt, tel


def peer_hello(rt: CompanionRuntime, h: wire.Hello, session: int = 5) -> bytes:
    """The datagram UAV h.uav_id of `rt`'s swarm would send for `h`."""
    h = dataclasses.replace(h, epoch=rt.core.epoch, session=session)
    keys = rt.peer_keys[h.uav_id] if rt.peer_keys else None
    return wire.encode(h, swarm_id=rt.cfg.swarm_id, key=rt.core.key, keys=keys)


def seed_datagrams(rt: CompanionRuntime, t_s: float, seq: int = 7) -> list[bytes]:
    """Genuine hellos of UAVs 1..3, near this UAV and beyond Tx, as this swarm sends them."""
    out = []
    for uav, pos in ((1, (3100.0, 3000.0)), (2, (5900.0, 100.0)), (3, (2900.0, 3050.0))):
        cx, cy = int(pos[0] // 100), int(pos[1] // 100)
        patch = np.full((5, 5), 0.25, np.float32)
        h = wire.Hello(uav_id=uav, seq=seq, t_s=t_s, pos_enu_m=pos, alt_m=0.0, heading_deg=90.0,
                       speed_m_s=20.0, next_wp_enu_m=(pos[0] + 100, pos[1]),
                       patch_center=(cx, cy), patch=patch)
        out.append(peer_hello(rt, h))
    return out


def mutate(rng: random.Random, data: bytes) -> bytes:
    buf = bytearray(data)
    kind = rng.randrange(6)
    if kind == 0:  # flip random bytes
        for _ in range(rng.randint(1, 8)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
    elif kind == 1:  # a nasty float in a random 8-byte slot of the header
        off = rng.randrange(0, min(len(buf), 120) - 8)
        struct.pack_into("<d", buf, off, rng.choice(NASTY_F64))
    elif kind == 2:  # a nasty integer in a random slot
        off = rng.randrange(0, min(len(buf), 120) - 4)
        struct.pack_into("<I", buf, off, rng.choice(NASTY_INT))
    elif kind == 3:  # truncate or extend
        buf = buf[: rng.randrange(len(buf))] if rng.random() < 0.5 else (
            buf + bytes(rng.randrange(256) for _ in range(rng.randint(1, 40))))
    elif kind == 4:  # a nasty float in the time field itself (offset from the codec)
        struct.pack_into("<d", buf, wire.field_offset(bytes(buf), "t_s"),
                         rng.choice(NASTY_F64))
    else:  # random bytes of a random length
        buf = bytearray(rng.randbytes(rng.randrange(0, 300)))
    return bytes(buf)


def fuzz(rt: CompanionRuntime, tel: Telemetry, n: int, rng: random.Random) -> dict[str, int]:
    """Feed `n` mutations of genuine hellos to the receive path, stepping (and sending the
    peers' next hellos) every 500; the exception kinds raised and how often (commands of a
    step go to the fake vehicle, hence an event loop)."""
    status = VehicleStatus(connected=True, mode="GUIDED", armed=True, prearm_ok=True)
    raised: dict[str, int] = {}

    async def body() -> None:
        t_s = tel.t_s
        seeds = seed_datagrams(rt, t_s)
        for i in range(n):
            data = mutate(rng, rng.choice(seeds)) if rng.random() < 0.98 else rng.choice(seeds)
            try:
                rt._datagram(data, ("127.0.0.1", 14650))
            except Exception as exc:
                raised[type(exc).__name__] = raised.get(type(exc).__name__, 0) + 1
            if i % 500 == 499:  # apply what was queued: the neighbour table, the map merge
                t_s += 0.5
                now = Telemetry(t_s, tel.pos_enu_m, tel.alt_m, tel.vel_enu_m_s)
                rt.t_s, rt._last_tel = t_s, now
                rt._apply(rt.core.telemetry(now, status))
                seeds = seed_datagrams(rt, t_s, seq=8 + i // 500)

    asyncio.run(body())
    return raised


@pytest.mark.parametrize(("n", "signed"), [(100_000, False), (20_000, True)])
def test_mutated_datagrams_through_the_whole_receive_path_raise_nothing(tmp_path, n, signed):
    rt, tel = runtime_in_search(tmp_path, signed=signed)
    raised = fuzz(rt, tel, n, random.Random(20261215))
    rt.mcap.close()
    assert raised == {}
    maps = rt.companion.agents.maps
    assert np.isfinite(maps).all() and maps.min() >= 0 and maps.max() <= 1
    with open(rt.log_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        count = sum(1 for _ in reader.iter_messages())
    assert count == summary.statistics.message_count == rt.mcap.messages_written
    assert count > 100  # refusals are logged (rate-limited per reason), genuine hellos too
    assert rt.core.security.total + rt.companion.counts["hello_dropped_range"] > n // 2
    assert rt.companion.counts["hello_rx"] > 0  # genuine hellos still got through
    print(n, "signed" if signed else "plain", rt.core.security.counts, rt.companion.counts)


def test_a_far_future_time_on_the_range_path_costs_nothing(tmp_path):
    """The datagram that once corrupted a whole file: a hello from beyond Tx (dropped on its
    unauthenticated header) with t_s = 1.8e10, whose nanoseconds do not fit a u64."""
    rt, tel = runtime_in_search(tmp_path)
    far = seed_datagrams(rt, tel.t_s)[1]  # UAV 2, beyond Tx
    bad = bytearray(far)
    struct.pack_into("<d", bad, wire.field_offset(far, "t_s"), 1.8e10)
    rt._datagram(bytes(bad), ("127.0.0.1", 14650))
    rt._datagram(far, ("127.0.0.1", 14650))
    rt.mcap.close()
    with open(rt.log_path, "rb") as f:
        msgs = [(ch.topic, m) for _, ch, m in make_reader(f).iter_messages()]
    assert any(t == "/uav0/hello_rx" for t, _ in msgs)  # the genuine one, range-dropped
    assert all(m.publish_time < 2**63 for _, m in msgs)


def test_mcap_refuses_a_record_that_does_not_fit_and_keeps_the_file(tmp_path):
    from swarm_shared.mcap_log import McapLog

    path = tmp_path / "x.mcap"
    with McapLog(path) as log:
        log.json_channel("/t", "t")
        assert log.write("/t", 1, {"a": 1})
        assert not log.write("/t", 2**64, {"a": 2})
        assert not log.write("/t", 3, {"a": 3}, publish_time_ns=int(1.8e19) + 10**18)
        assert not log.write("/t", 4, {"a": object()})
        assert log.write("/t", 5, {"a": 5})
        assert log.records_refused == 3 and "JSON" in log.last_refusal
    with open(path, "rb") as f:
        data = [m.data for _, _, m in make_reader(f).iter_messages()]
    assert data == [b'{"a":1}', b'{"a":5}']


def test_kernel_drops_are_logged_and_reported(tmp_path, capsys):
    """A socket buffer too small for a burst: the companion learns from the kernel how many
    datagrams it lost (SO_RXQ_OVFL), logs it once and reports it in its status line."""
    import socket
    import sys

    from cap_companion.adapters.udp_hello import HelloTransport

    if not sys.platform.startswith("linux"):
        pytest.skip("SO_RXQ_OVFL is Linux's")
    group, port = multicast_group(), free_udp_port()
    rt, _tel = runtime_in_search(tmp_path, hello_transport={
        "mode": "multicast", "group": group, "port": port, "recv_buffer_bytes": 4096})

    async def main() -> None:
        rt.transport = await HelloTransport.open(rt._transport_config(), rt._datagram,
                                                 wake=False)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        try:
            for _ in range(3):  # bursts, each read after it: one report per event period
                for i in range(2000):
                    tx.sendto(b"flood" + i.to_bytes(4, "little"), (group, port))
                await asyncio.sleep(0.1)
                rt._receive_hellos()
                tx.sendto(b"last", (group, port))
                await asyncio.sleep(0.05)
                rt._receive_hellos()
            rt._progress(force=True)
        finally:
            tx.close()
            await rt.transport.close()

    asyncio.run(main())
    rt.mcap.close()
    drops = rt.transport.stats.kernel_drops
    assert drops > 0 and rt.core.security.counts["bad_magic"] + drops == 3 * 2001
    status = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert status["kernel_drops"] == drops
    with open(rt.log_path, "rb") as f:
        events = [json.loads(json.loads(m.data)["message"])
                  for _, _, m in make_reader(f).iter_messages(topics=["/uav0/events"])]
    reports = [e for e in events if e["event"] == "hello datagrams dropped by the kernel"]
    assert len(reports) == 1 and 0 < reports[0]["total"] <= drops  # rate-limited
