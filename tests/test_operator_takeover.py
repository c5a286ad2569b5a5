"""An operator who takes the aircraft during its takeoff, on real parts: a real sim-vehicle
(PX4 flavour: it climbs in its own takeoff past the companion's airborne altitude and ends
it in Hold by itself), a real cap-companion process that launched it, and a ground station
on the same port that switches the climbing aircraft to Return. The companion must leave it
there: no Hold, no reposition, for as long as the operator keeps it."""

from __future__ import annotations

import pytest

from sim_vehicle.testing import Sim, command, connect, recv
from tests.test_companion_battery import _standing_aside
from tests.test_companion_loss import _events
from tests.test_link_faults import CompanionProc, _config

PX4_TAKEOFF = 0x02040000  # AUTO.TAKEOFF
PX4_RTL = 0x05040000  # AUTO.RTL
MAV_CMD_DO_SET_MODE = 176


@pytest.mark.slow
def test_a_px4_switched_to_return_in_its_climb_out_stays_in_return(tmp_path):
    with Sim(count=1, speedup=5.0, args=("--flavour", "px4")) as sim:
        # A high takeoff altitude: the climb from the airborne altitude (20 m) to it lasts
        # long enough for the ground station to act in it on a loaded host.
        cfg = _config(tmp_path, sim.instance, mission={"start_s": 300, "duration_s": 2000,
                                                       "takeoff_alt_m": 200})
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        gcs = connect(sim.port())
        try:
            recv(gcs, "GLOBAL_POSITION_INT", 120, lambda m: m.relative_alt > 40_000)
            # Still in PX4's own takeoff, where the companion waits for it to end.
            recv(gcs, "HEARTBEAT", 10, lambda m: m.get_srcComponent() == 1)
            assert recv(gcs, "HEARTBEAT", 10,
                        lambda m: m.get_srcComponent() == 1).custom_mode == PX4_TAKEOFF
            assert comp.poll().get("phase") == "TAKEOFF"
            assert command(gcs, MAV_CMD_DO_SET_MODE, 1, 4, 5) == 0  # AUTO.RTL
            decisions, heartbeats, status = _standing_aside(comp, gcs)
        finally:
            assert comp.stop() == 0
            gcs.close()
    assert {mode for mode, _ in heartbeats} == {PX4_RTL}, heartbeats
    assert status["phase"] == "OVERRIDE" and decisions == status["decisions"] == 0
    phases = [e for e in _events(tmp_path / "run" / "uav0.mcap") if e["event"] == "phase"]
    assert [e["to"] for e in phases][-1] == "OVERRIDE", phases
    assert "takeoff stopped by the autopilot or its operator (RTL" in phases[-1]["why"], phases
