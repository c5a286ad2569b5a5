"""The companion against both autopilot flavours of sim-vehicle, on real parts: which
autopilot it flies is read off the HEARTBEAT alone (no flavour configured), and a configured
flavour that disagrees with it is warned about and used. What the companion did is read back
from its MCAP log (both directions of the link, in the order they passed it) and checked
against the simulator's own record of what it received (sim.mcap). Every span is vehicle
time; wall-clock bounds are only there so that a broken run ends."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion.live_config import load_live_config
from sim_vehicle.testing import Sim, wait_for
from tests.test_link_faults import CompanionProc, _config

SPEEDUP = 10.0
SEARCH_S = 60.0  # vehicle seconds of search the PX4 flight lasts
WAIT_S = 120.0  # wall bound of each wait: several times what an idle host needs
COMPANION = 191
ALT_TOL_M = 0.5
# PX4's custom_mode (px4_custom_mode.h): main mode in byte 2, sub mode in byte 3.
PX4_MODES = {(1, 0): "MANUAL", (4, 2): "AUTO.TAKEOFF", (4, 3): "AUTO.LOITER",
             (4, 4): "AUTO.MISSION", (4, 5): "AUTO.RTL"}
ARDUPLANE_MODES = {0: "MANUAL", 11: "RTL", 12: "LOITER", 13: "TAKEOFF", 15: "GUIDED"}
SET_MODE_MSG = 11  # what a COMMAND_ACK to a SET_MODE message names
NAV_TAKEOFF, DO_SET_MODE, DO_CHANGE_SPEED, DO_REPOSITION, ARM = 22, 176, 178, 192, 400
FRAME_GLOBAL_INT = 5
CHANGE_MODE = 1  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
UNSUPPORTED_FRAME = 9  # MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME


def _mode_label(hb) -> str:
    """The autopilot's own name of the mode a HEARTBEAT reports."""
    if hb.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        key = ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF)
        return PX4_MODES.get(key, "PX4 {}.{}".format(*key))
    return ARDUPLANE_MODES.get(hb.custom_mode, f"mode {hb.custom_mode}")


def _command(msg) -> int:
    return SET_MODE_MSG if msg.get_type() == "SET_MODE" else msg.command


@dataclass
class Sent:
    """A message the companion sent, with what it knew when it left."""

    msg: object
    t_s: float  # vehicle time (time_boot_ms of the last position received)
    mode: str  # the autopilot's mode as its last HEARTBEAT said
    phase: str  # the companion's phase
    home_amsl_m: float | None  # GLOBAL_POSITION_INT alt - relative_alt


@dataclass
class Flight:
    """One companion's MCAP log, replayed in the order it was written."""

    sent: list[Sent] = field(default_factory=list)
    acks: list[tuple[int, int]] = field(default_factory=list)  # (command, result)
    home_position_amsl_m: list[float] = field(default_factory=list)
    states: list[tuple[str, dict]] = field(default_factory=list)  # (autopilot mode, record)
    events: list[tuple[str, dict]] = field(default_factory=list)  # (autopilot mode, event)
    commands: list[tuple[str, dict]] = field(default_factory=list)  # (phase, /command)
    outcomes: list[dict] = field(default_factory=list)
    decisions: int = 0

    @property
    def commands_sent(self) -> list[Sent]:
        return [s for s in self.sent
                if s.msg.get_type() in ("COMMAND_LONG", "COMMAND_INT", "SET_MODE")]

    def phases(self) -> list[tuple[str, dict]]:
        return [(mode, ev) for mode, ev in self.events if ev.get("event") == "phase"]

    def param_requests(self) -> set[str]:
        return {s.msg.param_id for s in self.sent if s.msg.get_type() == "PARAM_REQUEST_READ"}


def _flight(path: Path) -> Flight:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    fl = Flight()
    mode, phase, t_s, home = "", "WAIT_VEHICLE", 0.0, None
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, "the companion's log was not finished"
        for _, channel, message in reader.iter_messages(log_time_order=False):
            kind = channel.topic.rsplit("/", 1)[-1]
            if kind == "mavlink":
                for msg in parser.parse_buffer(message.data) or []:
                    mtype = msg.get_type()
                    if msg.get_srcComponent() == COMPANION:
                        fl.sent.append(Sent(msg, t_s, mode, phase, home))
                    elif mtype == "HEARTBEAT":
                        mode = _mode_label(msg)
                    elif mtype == "GLOBAL_POSITION_INT" and msg.lat != 0:
                        t_s = msg.time_boot_ms / 1000.0
                        home = (msg.alt - msg.relative_alt) / 1000.0
                    elif mtype == "HOME_POSITION":
                        fl.home_position_amsl_m.append(msg.altitude / 1000.0)
                    elif mtype == "COMMAND_ACK":
                        fl.acks.append((msg.command, msg.result))
                continue
            rec = json.loads(message.data)
            if kind == "events":
                ev = json.loads(rec["message"])
                fl.events.append((mode, ev))
                if ev.get("event") == "phase":
                    phase = ev["to"]
            elif kind == "state":
                fl.states.append((mode, rec))
            elif kind == "command":
                fl.commands.append((phase, rec))
            elif kind == "command_outcome":
                fl.outcomes.append(rec)
            elif kind == "decision":
                fl.decisions += 1
    return fl


def _sim_log(path: Path, sysid: int) -> tuple[list[dict], list[dict]]:
    """(commands, events) the simulator recorded for vehicle `sysid`, in its own words."""
    commands, events = [], []
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, "sim.mcap was not finished"
        topics = [f"/sim/vehicle{sysid}/commands", f"/sim/vehicle{sysid}/events"]
        for _, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
            rec = json.loads(message.data)
            if channel.topic.endswith("/events"):
                events.append(rec)
            elif rec["kind"] == "command":
                commands.append(rec["data"])
    return commands, events


def _flavour_free(cfg_path: Path) -> None:
    raw = yaml.safe_load(cfg_path.read_text())
    assert "sim" not in raw and "link" not in raw and "flavour" not in cfg_path.read_text()
    assert load_live_config(cfg_path).link.flavour == "auto"


def _fly(sim: Sim, cfg_path: Path, tmp: Path, until) -> str:
    """A companion on the simulator's TCP port until `until(companion)` returns; its
    stderr, once it has exited cleanly."""
    comp = CompanionProc(cfg_path, f"tcp:127.0.0.1:{sim.port()}", tmp)
    try:
        until(comp)
    finally:
        code = comp.stop()
    err = comp.err_path.read_text()
    assert code == 0, err[-3000:]
    return err


@pytest.mark.slow
def test_px4_known_by_its_heartbeat_takes_off_its_way_then_holds_and_searches(tmp_path):
    """PX4 flavour, nothing configured: arm, then NAV_TAKEOFF to home AMSL + takeoff_alt_m;
    no mode change or reposition until PX4 has ended the takeoff in Hold by itself; Hold is
    the companion's GUIDED (never asked for again); every reposition in frame GLOBAL_INT at
    an AMSL altitude, accepted; 60 vehicle seconds of search, flown in the air."""

    def search_for_a_minute(comp: CompanionProc) -> None:
        wait_for(lambda: comp.poll().get("phase") == "SEARCH", WAIT_S, "the search")
        t0 = comp.poll()["t_s"]
        wait_for(lambda: comp.poll()["t_s"] >= t0 + SEARCH_S, WAIT_S,
                 f"{SEARCH_S:.0f} vehicle seconds of search")

    with Sim(count=1, speedup=SPEEDUP,
             args=("--flavour", "px4", "--log", str(tmp_path / "sim"))) as sim:
        cfg_path = _config(tmp_path, sim.instance, mission={"start_s": 50, "duration_s": 2000})
        _flavour_free(cfg_path)
        err = _fly(sim, cfg_path, tmp_path, search_for_a_minute)
    mission = load_live_config(cfg_path).mission
    cruise_alt_m = mission.cruise_alt_for(0)
    assert f"autopilot {sim.sysid()} connected (px4," in err, err[-3000:]
    assert "configured flavour" not in err
    fl = _flight(tmp_path / "run" / "uav0.mcap")
    sim_commands, sim_events = _sim_log(tmp_path / "sim" / "sim.mcap", sim.sysid())
    sent = fl.commands_sent
    kinds = [_command(s.msg) for s in sent]

    # Arm first, then NAV_TAKEOFF (no mode change before it) to home AMSL + takeoff_alt_m.
    assert ARM in kinds and NAV_TAKEOFF in kinds, kinds
    takeoff_at = kinds.index(NAV_TAKEOFF)
    assert kinds.index(ARM) < takeoff_at, kinds[:takeoff_at + 1]
    assert sent[kinds.index(ARM)].msg.param1 == 1
    assert not {DO_SET_MODE, SET_MODE_MSG, DO_REPOSITION} & set(kinds[:takeoff_at]), kinds
    takeoff = sent[takeoff_at]
    assert takeoff.home_amsl_m is not None, "NAV_TAKEOFF sent before any position"
    assert abs(takeoff.msg.param7 - (takeoff.home_amsl_m + mission.takeoff_alt_m)) < ALT_TOL_M, (
        takeoff.msg.param7, takeoff.home_amsl_m)
    assert fl.home_position_amsl_m, "no HOME_POSITION from PX4"
    assert all(abs(h - takeoff.home_amsl_m) < ALT_TOL_M for h in fl.home_position_amsl_m)
    climbs = [e for e in sim_events if e["kind"] == "takeoff"]
    assert climbs and abs(climbs[0]["data"]["alt_m"] - mission.takeoff_alt_m) < ALT_TOL_M, climbs

    # Nothing that changes the mode while PX4 is in AUTO.TAKEOFF: the takeoff completes, and
    # PX4 itself switches to AUTO.LOITER; only then does the companion hold.
    cut_in = [(s.t_s, s.phase, _command(s.msg)) for s in sent if s.mode == "AUTO.TAKEOFF"
              and _command(s.msg) in (DO_SET_MODE, SET_MODE_MSG, DO_REPOSITION)]
    failed = [(e["t_s"], e["text"]) for e in sim_events if e["kind"] == "takeoff_failed"]
    phases = fl.phases()
    told = [(mode, e["t_s"], e["to"], e["why"]) for mode, e in phases]
    assert not cut_in and not failed, (
        f"sent while PX4 was in AUTO.TAKEOFF (vehicle s, phase, MAV_CMD): {cut_in}; "
        f"the simulator: {failed}; phases (PX4 mode, vehicle s, to, why): {told}")
    sim_modes = [(e["data"]["name"], e["data"]["reason"]) for e in sim_events
                 if e["kind"] == "mode"]
    assert sim_modes[:2] == [("TAKEOFF", "takeoff command"), ("LOITER", "takeoff complete")], (
        sim_modes)
    assert any(e["kind"] == "takeoff_complete" for e in sim_events)
    assert [e["to"] for _, e in phases] == ["PREFLIGHT", "TAKEOFF", "HOLD", "SEARCH"], told
    hold_mode, hold = phases[2]
    assert hold_mode == "AUTO.LOITER", (hold_mode, hold)

    # Repositions: COMMAND_INT, frame GLOBAL_INT, AMSL cruise altitude, all accepted.
    repositions = [s for s in sent if _command(s.msg) == DO_REPOSITION]
    assert repositions
    for s in repositions:
        m = s.msg
        assert m.get_type() == "COMMAND_INT" and m.frame == FRAME_GLOBAL_INT, m
        assert abs(m.z - (s.home_amsl_m + cruise_alt_m)) < ALT_TOL_M, (m.z, s.home_amsl_m)
        assert int(m.param2) & CHANGE_MODE, m
    assert [r for c, r in fl.acks if c == DO_REPOSITION] and all(
        r == mavlink.MAV_RESULT_ACCEPTED for c, r in fl.acks if c == DO_REPOSITION), fl.acks
    assert not [a for a in fl.acks if a[1] == UNSUPPORTED_FRAME], fl.acks
    sim_repositions = [c for c in sim_commands if c["command"] == DO_REPOSITION]
    assert len(sim_repositions) >= len(repositions) * 0.9
    assert all(c["frame"] == FRAME_GLOBAL_INT and c["result"] == 0 for c in sim_repositions), (
        [c for c in sim_repositions if c["frame"] != FRAME_GLOBAL_INT or c["result"]])
    assert not [c for c in sim_commands if c["result"] == UNSUPPORTED_FRAME]
    gotos = [o for o in fl.outcomes if o["kind"] == "goto" and o["result"] is not None]
    assert gotos and all(o["result"] == 0 for o in gotos), gotos
    refused = [e for _, e in fl.events if e.get("event") == "command refused or unanswered"]
    assert not refused, refused

    # The search: a minute of vehicle time, decisions, and all of it in the air.
    start = next(e for _, e in fl.events if e.get("event") == "search_start")
    searching = [st for _, st in fl.states if st["phase"] == "SEARCH"]
    assert searching[-1]["t_s"] - start["t_s"] >= SEARCH_S - 1.0, (start, searching[-1])
    assert fl.decisions >= 3, fl.decisions
    low = [(st["t_s"], st["alt_m"]) for st in searching if st["alt_m"] < mission.airborne_alt_m]
    assert not low, f"on the ground while searching: {low[:5]}"

    # PX4's Hold is the companion's GUIDED, so it is never asked for again.
    in_hold = [st for mode, st in fl.states if mode == "AUTO.LOITER"]
    assert len(in_hold) >= 2 * SEARCH_S, len(in_hold)  # 2 Hz positions or more
    assert all(st["mode"] == "GUIDED" for st in in_hold), {st["mode"] for st in in_hold}
    set_modes = [(s.t_s, s.mode, s.msg.param2, s.msg.param3) for s in sent
                 if _command(s.msg) in (DO_SET_MODE, SET_MODE_MSG)]
    assert len(set_modes) <= 2 and not [m for m in set_modes if m[1] == "AUTO.LOITER"], set_modes
    # DO_CHANGE_SPEED: given up after mission.speed_asks asks a phase.
    for phase in ("HOLD", "SEARCH"):
        asks = [c for p, c in fl.commands if p == phase and c["kind"] == "speed"]
        assert len(asks) <= mission.speed_asks, (phase, len(asks))


@pytest.mark.slow
def test_ardupilot_known_by_its_heartbeat_flies_by_arduplane_numbers(tmp_path):
    """ArduPilot flavour, nothing configured: ArduPlane's way (TAKEOFF mode, then arm; mode
    numbers 13 and 15; its parameter names; repositions without CHANGE_MODE) up to the
    search."""

    def search(comp: CompanionProc) -> None:
        wait_for(lambda: comp.poll().get("phase") == "SEARCH" and comp.poll()["decisions"] >= 1,
                 WAIT_S, "a decision in SEARCH")

    with Sim(count=1, speedup=SPEEDUP) as sim:
        cfg_path = _config(tmp_path, sim.instance, mission={"start_s": 40, "duration_s": 2000})
        _flavour_free(cfg_path)
        err = _fly(sim, cfg_path, tmp_path, search)
    assert f"autopilot {sim.sysid()} connected (ardupilot," in err, err[-3000:]
    assert "configured flavour" not in err
    fl = _flight(tmp_path / "run" / "uav0.mcap")
    # The log says which autopilot it found, from the HEARTBEAT.
    named = [e for _, e in fl.events if e.get("event") == "autopilot connected"]
    assert named and {e["flavour"] for e in named} == {"ardupilot"}, named
    assert [e["to"] for _, e in fl.phases()] == ["PREFLIGHT", "TAKEOFF", "HOLD", "SEARCH"]
    sent = fl.commands_sent
    kinds = [_command(s.msg) for s in sent]
    assert NAV_TAKEOFF not in kinds and ARM in kinds, kinds
    arm_at = kinds.index(ARM)
    # TAKEOFF mode (ArduPlane 13), then arm; afterwards GUIDED (15) and nothing else.
    assert arm_at >= 1 and set(kinds[:arm_at]) == {DO_SET_MODE}, kinds
    assert {s.msg.param2 for s in sent[:arm_at]} == {13}, [s.msg for s in sent[:arm_at]]
    guided = {s.msg.param2 for s in sent[arm_at:] if _command(s.msg) == DO_SET_MODE}
    assert guided == {15}, guided
    assert "WP_LOITER_RAD" in fl.param_requests()
    assert not {"NAV_LOITER_RAD", "NAV_ACC_RAD"} & fl.param_requests()
    cruise_alt_m = load_live_config(cfg_path).mission.cruise_alt_for(0)
    repositions = [s for s in sent if _command(s.msg) == DO_REPOSITION]
    assert repositions
    for s in repositions:
        m = s.msg
        assert m.frame == FRAME_GLOBAL_INT and int(m.param2) == 0, m
        assert abs(m.z - (s.home_amsl_m + cruise_alt_m)) < ALT_TOL_M, (m.z, s.home_amsl_m)
    assert all(r == 0 for c, r in fl.acks if c in (DO_SET_MODE, ARM, DO_REPOSITION)), fl.acks
    guided_states = [st for mode, st in fl.states if mode == "GUIDED"]
    assert guided_states and all(st["mode"] == "GUIDED" for st in guided_states)


def test_a_configured_flavour_the_heartbeat_contradicts_is_warned_about_and_used(tmp_path):
    """link.flavour px4 against an ArduPilot HEARTBEAT: a warning naming both, and PX4's
    numbering (arm first, NAV_TAKEOFF at an AMSL altitude, PX4 parameter names)."""
    # Without terrain in use: its terrain, present and unhealthy in SYS_STATUS, keeps PX4's
    # rule (every present and enabled sensor healthy) from ever calling it ready.
    with Sim(count=1, speedup=SPEEDUP, args=("--param", "TERRAIN_ENABLE=0")) as sim:
        cfg_path = _config(tmp_path, sim.instance, link={"flavour": "px4"})
        err = _fly(sim, cfg_path, tmp_path, lambda comp: sim.wait_log("Takeoff to", WAIT_S))
    assert "configured flavour px4 but the HEARTBEAT says ardupilot" in err, err[-3000:]
    assert f"autopilot {sim.sysid()} connected (px4," in err, err[-3000:]
    fl = _flight(tmp_path / "run" / "uav0.mcap")
    # ... and so does the companion's own log.
    assert any("configured flavour px4" in e.get("problem", "") for _, e in fl.events)
    kinds = [_command(s.msg) for s in fl.commands_sent]
    assert NAV_TAKEOFF in kinds and ARM in kinds[:kinds.index(NAV_TAKEOFF)], kinds
    assert DO_SET_MODE not in kinds[:kinds.index(NAV_TAKEOFF)], kinds
    takeoff = fl.commands_sent[kinds.index(NAV_TAKEOFF)]
    alt_m = load_live_config(cfg_path).mission.takeoff_alt_m
    assert abs(takeoff.msg.param7 - (takeoff.home_amsl_m + alt_m)) < ALT_TOL_M, takeoff.msg
    assert "NAV_LOITER_RAD" in fl.param_requests()
    assert "WP_LOITER_RAD" not in fl.param_requests()


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-v"]))
