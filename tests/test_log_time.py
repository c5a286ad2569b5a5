"""The time base of a companion's log (cap_companion/timebase.py), on the real runtime against
a fake vehicle: log_time = the run's anchor + vehicle time, every position on /uavK/gps, and
nothing stamped before the vehicle clock is known."""

from __future__ import annotations

import json
import time

from mcap.reader import make_reader

from cap_companion.live_config import load_live_config
from cap_companion.runtime import CompanionRuntime
from sim_vehicle.testing import free_udp_port
from swarm_shared import timebase
from tests.fake_vehicle import FakeVehicle, fly_runtime_to_end


def _fly(tmp_path, anchor_ns, start_t_s):
    cfg = load_live_config({
        "n_uavs": 1, "mission": {"start_s": start_t_s + 20, "duration_s": 40},
        "hello_transport": {"mode": "multicast", "port": free_udp_port()}})
    fakes: list[FakeVehicle] = []

    def fake(on_frame, on_outcome, on_event):
        # Positions at 6 Hz, three times the rate the companion steps at.
        fakes.append(FakeVehicle(on_frame, on_outcome, on_event, speedup=30.0, rate_hz=6.0))
        fakes[-1].t_s = start_t_s  # a vehicle clock that started long before the companion
        return fakes[-1]

    assert fly_runtime_to_end(lambda: CompanionRuntime(
        cfg, 0, "fake", tmp_path, "run", vehicle=fake, time_anchor_ns=anchor_ns)) == 0
    with open(tmp_path / "run" / "uav0.mcap", "rb") as f:
        reader = make_reader(f)
        (meta,) = [m.metadata for m in reader.iter_metadata() if m.name == "run"]
        msgs = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages()]
    return fakes[0], meta, msgs


def test_log_time_is_the_anchor_plus_vehicle_time_and_never_before_the_clock(tmp_path):
    anchor = 1_800_000_000 * 10**9  # 2027-01-15 08:00 UTC
    start = 222.0
    vehicle, meta, msgs = _fly(tmp_path, anchor, start)
    assert int(meta[timebase.ANCHOR_KEY]) == anchor
    first_t = min(t for _, t, _ in msgs)
    assert first_t >= anchor + round(start * 1e9)  # nothing at 0, nothing before the clock
    states = [(t, json.loads(d)) for topic, t, d in msgs if topic == "/uav0/state"]
    assert states and all(t == timebase.log_time_ns(anchor, s["t_s"]) for t, s in states)
    # The first records (companion start, before any position) carry the first position's
    # time, not 0.
    events = [(t, json.loads(json.loads(d)["message"])) for topic, t, d in msgs
              if topic == "/uav0/events"]
    assert events[0][1]["event"] == "companion start" and events[0][0] == first_t
    # Every position report is on /uav0/gps, and the foxglove stamp inside is the log_time.
    gps = [(t, json.loads(d)) for topic, t, d in msgs if topic == "/uav0/gps"]
    produced = round((vehicle.t_s - start) * 6.0)
    assert len(gps) >= 0.95 * produced and len(gps) > 2.5 * len(states)
    assert all(g["timestamp"]["sec"] * 10**9 + g["timestamp"]["nsec"] == t for t, g in gps)


def test_a_companion_on_its_own_takes_the_vehicle_clock_as_utc(tmp_path):
    start = 100.0
    before = time.time_ns()
    _vehicle, meta, msgs = _fly(tmp_path, None, start)
    anchor = int(meta[timebase.ANCHOR_KEY])
    # anchor = the wall clock at the first position minus its vehicle time
    assert before - start * 1e9 - 1e9 < anchor < time.time_ns() - start * 1e9
    assert min(t for _, t, _ in msgs) >= anchor + start * 1e9
