"""An operator who takes the aircraft during its takeoff, on real parts: a real sim-vehicle
(PX4 flavour: it climbs in its own takeoff past the companion's airborne altitude and ends
it in Hold by itself, and beats at 1 Hz, never at once on a change), a real cap-companion
process that launched it, and a ground station on the same port that switches the climbing
aircraft to Return, or disarms it as soon as it is armed. The companion must leave it so:
no Hold, no reposition, no second arming, for as long as the operator keeps it."""

from __future__ import annotations

import json
import time

import pytest
from mcap.reader import make_reader

from sim_vehicle.testing import Sim, command, connect, drain, recv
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


MAV_CMD_COMPONENT_ARM_DISARM = 400


@pytest.mark.slow
def test_a_px4_disarmed_before_any_heartbeat_showed_it_armed_is_never_armed_again(tmp_path):
    """The ground station disarms the vehicle every 10 ms of wall time, so the companion's
    arming is undone within a few simulated ticks and (nearly always) before PX4's next
    HEARTBEAT: the companion never sees its vehicle armed. It knows its arm command took
    from the ACK and, two heartbeats later disarmed, stands aside. Before, it asked to arm
    again every 10 s of vehicle time."""
    with Sim(count=1, speedup=5.0, args=("--flavour", "px4")) as sim:
        cfg = _config(tmp_path, sim.instance, mission={"start_s": 300, "duration_s": 2000})
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        gcs = connect(sim.port())
        try:
            aside_at_ms, now_ms = None, 0
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                gcs.mav.command_long_send(sim.sysid(), 1, MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                          0, 0, 0, 0, 0, 0, 0)
                while (msg := gcs.recv_match(blocking=False)) is not None:
                    if msg.get_type() == "GLOBAL_POSITION_INT":
                        now_ms = msg.time_boot_ms
                if aside_at_ms is None and comp.poll().get("phase") in ("OVERRIDE", "DONE"):
                    aside_at_ms = now_ms
                # 30 s of vehicle time after that: three retry intervals of the companion.
                if aside_at_ms is not None and now_ms - aside_at_ms > 30_000:
                    break
                time.sleep(0.01)
            assert aside_at_ms is not None, comp.poll()
            drain(gcs)
        finally:
            assert comp.stop() == 0
            gcs.close()
    with open(tmp_path / "run" / "uav0.mcap", "rb") as f:
        outcomes = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(
            topics=["/uav0/command_outcome"])]
    arms = [o for o in outcomes if o["kind"] == "arm"]
    assert len(arms) == 1 and arms[0]["result"] == 0, arms  # accepted, and only once
    assert not any(o["kind"] == "set_mode" for o in outcomes), outcomes  # no takeoff asked
    phases = [e for e in _events(tmp_path / "run" / "uav0.mcap") if e["event"] == "phase"]
    assert [e["to"] for e in phases][-2:] == ["OVERRIDE", "DONE"], phases
    assert "takeoff stopped by the autopilot or its operator" in phases[-2]["why"], phases
