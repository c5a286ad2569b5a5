"""A battery failsafe under a flying companion, on real parts: a real sim-vehicle whose
battery monitor, as ArduPlane's, runs BATT_FS_LOW_ACT (RTL) when less than BATT_LOW_MAH is
left, and a real cap-companion process searching with it. The companion must tell what the
autopilot said, leave the vehicle to its RTL (no more repositions, no GUIDED) and log it."""

from __future__ import annotations

import contextlib

import pytest

from sim_vehicle.testing import Sim, connect, drain, recv, wait_for
from tests.test_companion_loss import _events
from tests.test_link_faults import CompanionProc, _config

RTL = 11


@contextlib.contextmanager
def _searching(tmp_path, sim_args: tuple[str, ...]):
    """A real sim-vehicle and a real companion searching with it, and an observer on the
    same port; the companion is stopped (and must exit cleanly) at the end."""
    with Sim(count=1, speedup=10.0, args=sim_args) as sim:
        cfg = _config(tmp_path, sim.instance, mission={"start_s": 40, "duration_s": 2000})
        comp = CompanionProc(cfg, f"tcp:127.0.0.1:{sim.port()}", tmp_path)
        obs = connect(sim.port())
        try:
            wait_for(lambda: comp.poll().get("phase") == "SEARCH", 120, "the search")
            yield comp, obs
        finally:
            assert comp.stop() == 0
            obs.close()


def _standing_aside(comp: CompanionProc, obs) -> tuple[int, set[tuple[int, int]], dict]:
    """Once the companion is in OVERRIDE: its decisions then, the (custom_mode,
    system_status) of every autopilot HEARTBEAT over the next 30 s of vehicle time, and its
    status at the end."""
    wait_for(lambda: comp.poll().get("phase") == "OVERRIDE", 30, "the companion standing "
             "aside")
    decisions = comp.poll().get("decisions")
    drain(obs)  # the 30 s count from now, not from a position buffered before
    t0 = recv(obs, "GLOBAL_POSITION_INT").time_boot_ms
    heartbeats = set()
    while True:
        msg = recv(obs, ["HEARTBEAT", "GLOBAL_POSITION_INT"], 30)
        if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
            heartbeats.add((msg.custom_mode, msg.system_status))
        elif msg.get_type() == "GLOBAL_POSITION_INT" and msg.time_boot_ms - t0 > 30_000:
            return decisions, heartbeats, comp.poll()


@pytest.mark.slow
def test_a_low_battery_rtl_is_left_alone_and_logged_by_the_companion(tmp_path):
    # 300 mAh into the flight: the climb to the search and about a minute of it.
    params = ("--param", "BATT_FS_LOW_ACT=1", "--param", "BATT_LOW_MAH=3000")
    with _searching(tmp_path, params) as (comp, obs):
        text = recv(obs, "STATUSTEXT", 120, lambda m: m.text.startswith("Battery 1")).text
        recv(obs, "HEARTBEAT", 15, lambda m: m.get_srcComponent() == 1
             and m.custom_mode == RTL)
        decisions, heartbeats, status = _standing_aside(comp, obs)
    assert text.startswith("Battery 1 is low ")
    # RTL, CRITICAL (Plane::any_failsafe_triggered) for the 30 s: nobody took it back.
    assert heartbeats == {(RTL, 5)}, heartbeats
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
    with _searching(tmp_path, params) as (comp, obs):
        hold = recv(obs, "STATUSTEXT", 180, lambda m: m.text.startswith("Failsafe"))
        recv(obs, "HEARTBEAT", 30, lambda m: m.get_srcComponent() == 1
             and m.custom_mode == PX4_RTL)
        decisions, modes, status = _standing_aside(comp, obs)
    assert hold.text == "Failsafe activated: entering Hold for 5 seconds\t"
    assert modes == {(PX4_RTL, 5)}, modes  # Return, CRITICAL: nobody took it back
    assert status["phase"] == "OVERRIDE" and status["decisions"] == decisions
    events = _events(tmp_path / "run" / "uav0.mcap")
    said = [e["text"] for e in events if e["event"] == "autopilot says"]
    assert any(t.startswith("Failsafe activated: entering Hold") for t in said), said
    assert any("reports a failsafe" in str(e.get("why", e)) for e in events
               if e["event"] == "phase"), [e for e in events if e["event"] == "phase"]
