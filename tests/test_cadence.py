"""The decision cadence on an autopilot with ArduPlane 4.7's default parameters (a real
sim-vehicle process: WP_LOITER_RAD 80, ROLL_LIMIT_DEG 65, AIRSPEED_CRUISE 22): the companion
reads the loiter radius from the autopilot, and at most 10 % of its decision intervals may
end by the timeout (with the old 50 m capture, 56 % did on a real ArduPlane)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from cap_companion.core.mobility import Timing
from sim_vehicle.testing import Sim, wait_for
from tests.test_link_faults import CompanionProc, _config


@pytest.mark.slow
def test_on_arduplane_defaults_at_most_a_tenth_of_decisions_wait_for_the_timeout(tmp_path):
    with Sim(count=1, speedup=20.0, args=("--pace-max-lag-s", "0.5")) as sim:
        comp = CompanionProc(_config(tmp_path, sim.instance), f"tcp:127.0.0.1:{sim.port()}",
                             tmp_path)
        try:
            wait_for(lambda: comp.poll().get("decisions", 0) >= 31, 120, "31 decisions")
        finally:
            assert comp.stop() == 0
    decisions, start = [], None
    with open(tmp_path / "run" / "uav0.mcap", "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/uav0/decision", "/uav0/events"]):
            d = json.loads(m.data)
            if ch.topic.endswith("decision"):
                decisions.append(d)
            elif json.loads(d["message"])["event"] == "search_start":
                start = json.loads(d["message"])
    assert start["loiter_radius_m"] == 80.0 and start["reach_m"] == Timing().reach_m(80.0)
    assert all(d["inputs"]["loiter_radius_m"] == 80.0 for d in decisions)
    intervals = np.diff([d["t_s"] for d in decisions])
    timed_out = intervals >= Timing().timeout_s(20.0) - 0.5
    assert len(intervals) >= 30
    assert timed_out.mean() <= 0.10, (int(timed_out.sum()), len(intervals))
