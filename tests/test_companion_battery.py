"""A battery failsafe under a flying companion, on real parts: a real sim-vehicle whose
battery monitor, as ArduPlane's, runs BATT_FS_LOW_ACT (RTL) when less than BATT_LOW_MAH is
left, and a real cap-companion process searching with it. The companion must tell what the
autopilot said, leave the vehicle to its RTL (no more repositions, no GUIDED) and log it."""

from __future__ import annotations

import pytest

from sim_vehicle.testing import Sim, connect, recv, wait_for
from tests.test_companion_loss import _events
from tests.test_link_faults import CompanionProc, _config

RTL = 11


@pytest.mark.slow
def test_a_low_battery_rtl_is_left_alone_and_logged_by_the_companion(tmp_path):
    # 300 mAh into the flight: the climb to the search and about a minute of it.
    params = ("--param", "BATT_FS_LOW_ACT=1", "--param", "BATT_LOW_MAH=3000")
    with Sim(count=1, speedup=10.0, args=params) as sim:
        cfg = _config(tmp_path, sim.instance, mission={"start_s": 40, "duration_s": 2000})
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        obs = connect(sim.port())
        try:
            wait_for(lambda: comp.poll().get("phase") == "SEARCH", 90, "the search")
            text = recv(obs, "STATUSTEXT", 120, lambda m: m.text.startswith("Battery 1")).text
            recv(obs, "HEARTBEAT", 15, lambda m: m.get_srcComponent() == 1
                 and m.custom_mode == RTL)
            wait_for(lambda: comp.poll().get("phase") == "OVERRIDE", 30, "the companion "
                     "standing aside")
            decisions = comp.poll().get("decisions")
            # Thirty seconds of vehicle time later the vehicle still flies its RTL.
            t0 = recv(obs, "GLOBAL_POSITION_INT").time_boot_ms
            modes = set()
            while True:
                msg = recv(obs, ["HEARTBEAT", "GLOBAL_POSITION_INT"], 30)
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    modes.add(msg.custom_mode)
                elif msg.get_type() == "GLOBAL_POSITION_INT" \
                        and msg.time_boot_ms - t0 > 30_000:
                    break
            status = comp.poll()
        finally:
            assert comp.stop() == 0
            obs.close()
    assert text.startswith("Battery 1 is low ")
    assert modes == {RTL}, modes
    assert status["phase"] == "OVERRIDE" and status["decisions"] == decisions
    said = [e for e in _events(tmp_path / "run" / "uav0.mcap") if e["event"] == "autopilot says"]
    battery = [e for e in said if e["text"].startswith("Battery")]
    assert [(e["text"], e["severity"]) for e in battery] == [(text, 4)], said


PX4_RTL = 0x05040000  # AUTO.RTL


@pytest.mark.slow
def test_a_px4_battery_failsafe_is_not_taken_back_by_the_companion(tmp_path):
    # PX4 holds for COM_FAIL_ACT_T (5 s) in AUTO.LOITER, the very mode the companion's
    # repositions fly and which a reposition would take over: the companion must see the
    # failsafe in the HEARTBEAT (CRITICAL) and send nothing, so that PX4 returns. A 0.35 Ah
    # pack reaches PX4's critical level (7 % left) about a minute into the search.
    params = ("--flavour", "px4", "--param", "COM_LOW_BAT_ACT=3",
              "--param", "SIM_BATT_CAP_AH=0.35")
    with Sim(count=1, speedup=10.0, args=params) as sim:
        cfg = _config(tmp_path, sim.instance, mission={"start_s": 40, "duration_s": 2000})
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        obs = connect(sim.port())
        try:
            wait_for(lambda: comp.poll().get("phase") == "SEARCH", 120, "the search")
            hold = recv(obs, "STATUSTEXT", 180, lambda m: m.text.startswith("Failsafe"))
            recv(obs, "HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1
                 and m.custom_mode == PX4_RTL)
            wait_for(lambda: comp.poll().get("phase") == "OVERRIDE", 30, "the companion "
                     "standing aside")
            decisions = comp.poll().get("decisions")
            t0 = recv(obs, "GLOBAL_POSITION_INT").time_boot_ms
            modes = set()
            while True:
                msg = recv(obs, ["HEARTBEAT", "GLOBAL_POSITION_INT"], 30)
                if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    modes.add((msg.custom_mode, msg.system_status))
                elif msg.get_type() == "GLOBAL_POSITION_INT" \
                        and msg.time_boot_ms - t0 > 30_000:
                    break
            status = comp.poll()
        finally:
            assert comp.stop() == 0
            obs.close()
    assert hold.text == "Failsafe activated: entering Hold for 5 seconds\t"
    assert modes == {(PX4_RTL, 5)}, modes  # Return, CRITICAL: nobody took it back
    assert status["phase"] == "OVERRIDE" and status["decisions"] == decisions
    events = _events(tmp_path / "run" / "uav0.mcap")
    said = [e["text"] for e in events if e["event"] == "autopilot says"]
    assert any(t.startswith("Failsafe activated: entering Hold") for t in said), said
    assert any("reports a failsafe" in str(e.get("why", e)) for e in events
               if e["event"] == "phase"), [e for e in events if e["event"] == "phase"]
