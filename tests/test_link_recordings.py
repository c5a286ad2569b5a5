"""The companion's link decoding fed the autopilot side of recordings of REAL autopilots (a
real ArduPlane 4.7 SITL and a real PX4 SIH airplane, ../shared/traces): what it concludes
about flavour, modes, readiness, clock, home and streams must be what they really did."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion.adapters.mavlink_link import VehicleLink
from swarm_shared.geo import (
    PX4_EARTH_RADIUS_M,
    GeoOrigin,
    ardupilot_north_east_m,
    px4_north_east_m,
)
from tests.recordings import recorded_frames, trace_path

_PARSER = mavlink.MAVLink(None)
_PARSER.robust_parsing = True


def _replay(path, target_system: int, origin: GeoOrigin, utc_epoch_s: float | None = None):
    """Feed every autopilot frame of a recording to a VehicleLink (no socket: the link's
    own receive()), recording what it concluded after each message."""
    link = VehicleLink("udpout:127.0.0.1:9", target_system, origin, utc_epoch_s=utc_epoch_s)
    seen = {"modes": [], "labels": [], "t_s": [], "prearm_at": None, "armed_at": None,
            "types": Counter()}
    for frame in recorded_frames(path):
        if frame.outgoing:
            continue
        link.receive(frame.data)
        st, tel = link.view.status, link.view.telemetry
        if st.connected and (not seen["modes"] or seen["modes"][-1] != st.mode):
            seen["modes"].append(st.mode)
            seen["labels"].append(link.view.mode_label)
        if tel is not None and (not seen["t_s"] or seen["t_s"][-1] != tel.t_s):
            seen["t_s"].append(tel.t_s)
        if st.prearm_ok and seen["prearm_at"] is None and tel is not None:
            seen["prearm_at"] = tel.t_s
        if st.armed and seen["armed_at"] is None and tel is not None:
            seen["armed_at"] = tel.t_s
    return link, seen


def test_a_real_arduplane_is_read_as_the_recording_shows_it():
    origin = GeoOrigin(-35.36596598790788, 149.15423382920963, 584.0)
    link, seen = _replay(trace_path("arduplane-4.7-sitl", "companion-serial0.mcap"), 1, origin)
    view = link.view
    assert view.flavour == "ardupilot" and view.status.fixed_wing_autopilot
    # Boot in INITIALISING, then MANUAL, the companion's TAKEOFF, GUIDED, and RTL at the end.
    assert seen["modes"][:2] == ["INITIALISING", "MANUAL"]
    assert [m for m in seen["modes"] if m in ("TAKEOFF", "GUIDED", "RTL")] == [
        "TAKEOFF", "GUIDED", "RTL"]
    # Ready only once its own pre-arm checks pass (health bit set between 22 and 23.5 s),
    # and never before it has a position: GLOBAL_POSITION_INT is near 0 N 0 E until about 9.5 s.
    assert 22.0 <= seen["prearm_at"] <= 23.6
    assert min(seen["t_s"]) >= 9.0 and view.counts.no_position > 0
    assert seen["t_s"] == sorted(seen["t_s"]) and view.counts.position_out_of_order == 0
    assert view.home_amsl_m == pytest.approx(584.14, abs=0.02)
    # It asks for a TIMESYNC every 10 s, and the link answers each (here: would, no socket).
    assert link.counts["timesync_requests"] >= 70
    # Its unsolicited PARAM_VALUEs are taken, but it never names its loiter radius unasked.
    assert "STAT_FLTTIME" in view.params and view.param("loiter_radius_m") is None
    # Position at 2 Hz and status at 1 Hz of vehicle time: nothing to ask for.
    assert link.streams_short() == []
    assert link.counts["ignored_other_system"] == 0


def test_a_real_px4_is_read_as_the_recording_shows_it():
    origin = GeoOrigin(47.39504363761842, 8.532347843503684, 488.0)
    path = trace_path("px4-sih-airplane", "companion-global-int-frames.mcap")
    link, seen = _replay(path, 8, origin)
    view = link.view
    # PX4 from the HEARTBEAT alone (no flavour configured).
    assert view.flavour == "px4" and view.status.fixed_wing_autopilot
    assert view.status.arm_before_takeoff and view.status.takeoff_ends_itself
    # Hold is AUTO.LOITER, which is where a reposition flies: the companion's GUIDED.
    assert seen["labels"][0] == "AUTO.LOITER" and seen["modes"][0] == "GUIDED"
    assert "TAKEOFF" in seen["modes"] and seen["modes"][-1] == "RTL"
    assert "MODE0" not in seen["modes"]
    # PX4 never marks the pre-arm bit present; readiness comes from its sensors, GPS fix
    # and STANDBY, and it was armable at its first heartbeat (its ARM was accepted).
    assert view.prearm_bit[0] is False
    assert seen["prearm_at"] is not None and seen["prearm_at"] <= seen["armed_at"]
    # Other messages' time_boot_ms run backwards across types; the clock never does.
    assert seen["t_s"] == sorted(seen["t_s"])
    assert math.isclose(view.home_amsl_m, 489.5, abs_tol=0.5)  # HOME_POSITION: 489.4-490.0
    # 10 Hz TIMESYNC requests, about 260 messages per vehicle second in all.
    assert link.counts["timesync_requests"] > 5000
    span = seen["t_s"][-1] - seen["t_s"][0]
    assert 200 < link.counts["rx"] / span < 320
    # The companion that was recorded had switched GPS_RAW_INT off, which PX4's readiness
    # needs (the fix): this one asks for it back, and for nothing else.
    assert link.streams_short() == [mavlink.MAVLINK_MSG_ID_GPS_RAW_INT]


def test_px4_result_9_is_named():
    from cap_companion.adapters.mavlink_commands import RESULT_NAMES

    assert RESULT_NAMES[9] == "MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME"
    assert RESULT_NAMES[mavlink.MAV_RESULT_ACCEPTED] == "MAV_RESULT_ACCEPTED"


@pytest.mark.parametrize(("parts", "system"), [
    (("arduplane-4.7-sitl", "companion-serial0.mcap"), 1),
    (("px4-sih-airplane", "companion-global-int-frames.mcap"), 8),
])
def test_the_reach_rule_holds_on_the_real_autopilots_guidance(parts, system):
    """The decision rule against the real guidance: every reposition a real ArduPlane
    (WP_LOITER_RAD 80, circled at ~95 m) or PX4 (NAV_LOITER_RAD 80) flew, it came within the
    reach radius for a loiter radius of 80 m long before the decision timeout, where with
    the old fixed 50 m capture most ended by the timeout."""
    from cap_companion.core.mobility import Timing

    timing = Timing()
    reach_m, timeout_s = timing.reach_m(80.0), timing.timeout_s(20.0)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    targets, track = [], []  # (vehicle t_s, lat, lon)
    t_s = 0.0
    for frame in recorded_frames(trace_path(*parts)):
        for msg in parser.parse_buffer(frame.data) or []:
            kind = msg.get_type()
            if kind == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == system:
                t_s = msg.time_boot_ms / 1e3
                track.append((t_s, msg.lat / 1e7, msg.lon / 1e7))
            elif (kind == "COMMAND_INT" and frame.outgoing
                  and msg.command == mavlink.MAV_CMD_DO_REPOSITION):
                targets.append((t_s, msg.x / 1e7, msg.y / 1e7))

    def within_s(target, radius_m=reach_m):
        t0, lat, lon = target
        for t, la, lo in track:
            if t < t0:
                continue
            north = (la - lat) * 111_195.0
            east = (lo - lon) * 111_195.0 * math.cos(math.radians(lat))
            if math.hypot(north, east) <= radius_m:
                return t - t0
        return math.inf

    # The search's repositions (the first ones hold the plane at its start point).
    times = [within_s(tg) for tg in targets if tg[0] >= 150.0]
    assert len(times) >= 40
    late = sum(t >= timeout_s for t in times)
    assert late <= 0.1 * len(times), (late, len(times))
    assert max(times) < 0.8 * timeout_s, max(times)
    # ... while the old rule's 50 m was reached in time for fewer than half of them.
    capture_m = Timing(reach_rule="capture").reach_m(80.0)
    old = [within_s(tg, capture_m) for tg in targets if tg[0] >= 150.0]
    assert sum(t < timeout_s for t in old) < 0.5 * len(old)


def test_what_a_real_arduplane_says_at_warning_or_worse_becomes_an_event():
    events = []
    link = VehicleLink("udpout:127.0.0.1:9", 1, GeoOrigin(-35.36, 149.15, 584.0),
                       on_event=lambda level, message, **f: events.append((level, message, f)))
    for frame in recorded_frames(trace_path("arduplane-4.7-sitl", "companion-serial0.mcap")):
        if not frame.outgoing:
            link.receive(frame.data)
    # Its only one in the flight (its boot texts are INFO, which stay in the frame log).
    said = [(lvl, f) for lvl, msg, f in events if msg == "autopilot says"]
    assert said == [("warning", {"text": "Throttle failsafe off", "severity": 4})]



ARDUPLANE_ORIGIN = GeoOrigin(-35.36596598790788, 149.15423382920963, 584.0)
# The recorded ArduPlane SITL's UTC at its boot: SYSTEM_TIME's time_unix_usec less its
# time_boot_ms, the same to 0.1 ms from the GPS fix to the end (SITL runs UTC on its clock).
ARDUPLANE_UTC_AT_BOOT_S = 1797312519.9725


def test_the_utc_mission_clock_of_a_real_arduplane_is_its_boot_clock_shifted_by_its_utc():
    path = trace_path("arduplane-4.7-sitl", "companion-serial0.mcap")
    _, boot = _replay(path, 1, ARDUPLANE_ORIGIN)
    epoch_s = ARDUPLANE_UTC_AT_BOOT_S + 30.0  # the mission's time zero: 30 s after its boot
    link, utc = _replay(path, 1, ARDUPLANE_ORIGIN, utc_epoch_s=epoch_s)
    view = link.view
    assert view.clock_offset_s == pytest.approx(-30.0, abs=0.002)
    # No position without the autopilot's UTC: SYSTEM_TIME says 0 until its GPS has time.
    assert view.counts.no_utc_time > 0 and view.counts.utc_disagreed == 0
    shifted = [t - 30.0 for t in boot["t_s"] if t >= 30.0]
    assert utc["t_s"][-len(shifted):] == pytest.approx(shifted, abs=0.002)
    assert utc["t_s"][0] >= 0.0 and view.counts.before_epoch > 0
    # SYSTEM_TIME is a stream the companion now needs; ArduPlane sends it at 1 Hz.
    assert mavlink.MAVLINK_MSG_ID_SYSTEM_TIME in link._needed()
    assert link.streams_short() == []


def test_a_px4_sitl_whose_utc_runs_at_wall_rate_keeps_the_offset_it_took():
    """PX4 SITL at speed factor 4 advances UTC at the host's rate and its boot clock four
    times faster: the mission clock follows the boot clock from the first UTC on, and the
    disagreement is reported, not followed (the mission clock never jumps)."""
    origin = GeoOrigin(47.39504363761842, 8.532347843503684, 488.0)
    path = trace_path("px4-sih-airplane", "companion-global-int-frames.mcap")
    _, boot = _replay(path, 8, origin)
    link, utc = _replay(path, 8, origin, utc_epoch_s=1797314700.0)
    view = link.view
    offset = view.clock_offset_s
    assert offset is not None and 70.0 < offset < 80.0
    assert view.counts.utc_disagreed > 100 and view.counts.position_out_of_order == 0
    assert utc["t_s"] == sorted(utc["t_s"])
    assert utc["t_s"][-1] == pytest.approx(boot["t_s"][-1] + offset, abs=1e-6)


def test_px4s_local_frame_is_its_azimuthal_equidistant_projection():
    """The recorded PX4's LOCAL_POSITION_NED against its GLOBAL_POSITION_INT of the same
    time_boot_ms: the projection sim-vehicle's PX4 flavour sends (swarm_shared.geo), to the
    centimetre over 700 m, with the origin that fits best; ArduPilot's flat earth does not."""
    local: dict[int, tuple[float, float]] = {}
    pairs = []
    for frame in recorded_frames(trace_path("px4-sih-airplane",
                                            "companion-global-int-frames.mcap")):
        if frame.outgoing:
            continue
        for msg in _PARSER.parse_buffer(frame.data) or []:
            if msg.get_type() == "LOCAL_POSITION_NED":
                local[msg.time_boot_ms] = (msg.x, msg.y)
            elif msg.get_type() == "GLOBAL_POSITION_INT" and msg.time_boot_ms in local:
                pairs.append((msg.lat / 1e7, msg.lon / 1e7, *local[msg.time_boot_ms]))
    lat, lon, north, east = np.array(pairs).T
    assert len(pairs) > 500 and np.hypot(north, east).max() > 700.0
    for project, within_m in ((px4_north_east_m, 0.01), (ardupilot_north_east_m, None)):
        # The origin (PX4 sends none): the first position, moved by the median misfit.
        lat0, lon0 = lat[0], lon[0]
        for _ in range(3):
            n, e = project(lat, lon, lat0, lon0)
            lat0 += math.degrees(np.median(n - north) / PX4_EARTH_RADIUS_M)
            lon0 += math.degrees(np.median(e - east) / PX4_EARTH_RADIUS_M
                                 / math.cos(math.radians(lat0)))
        n, e = project(lat, lon, lat0, lon0)
        misfit = np.percentile(np.hypot(n - north, e - east), 95)
        if within_m is None:
            assert misfit > 0.2, misfit
        else:
            assert misfit < within_m, misfit


@pytest.mark.parametrize(("parts", "system"), [
    (("arduplane-4.7-sitl", "companion-serial0.mcap"), 1),
    (("px4-sih-airplane", "companion-global-int-frames.mcap"), 8),
])
def test_the_real_autopilots_show_an_accepted_command_before_its_second_heartbeat(parts,
                                                                                 system):
    """The companion takes a vehicle still disarmed, or not in the mode asked for, two
    HEARTBEATs after the autopilot accepted its arm or mode command for someone else's doing
    (companion.BEATS_TO_SHOW_A_COMMAND). On the real autopilots nobody else acted: at the
    second HEARTBEAT after every accepted ACK of their flights (here, at the first as well)
    the vehicle was armed, or in the mode asked for, so the rule never took the companion's
    own command for a takeover. The companion's commands are read from the recording's
    outgoing frames; each ACK is counted as VehicleLink counts it, before what follows."""
    from cap_companion.adapters.autopilot_view import mode_names
    from cap_companion.companion import BEATS_TO_SHOW_A_COMMAND

    link = VehicleLink("udpout:127.0.0.1:9", system, GeoOrigin(0.0, 0.0, 0.0))
    asked: dict[int, tuple[str, str]] = {}  # MAV_CMD -> (kind, mode) of the last one sent
    shown: list[tuple[str, str]] = []  # (asked, shown) at each beat counted up to
    for frame in recorded_frames(trace_path(*parts)):
        if frame.outgoing:
            for m in _PARSER.parse_buffer(frame.data) or []:
                if m.get_type() != "COMMAND_LONG":
                    continue
                if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1:
                    asked[m.command] = ("arm", "")
                elif m.command == mavlink.MAV_CMD_DO_SET_MODE:
                    custom = (int(m.param2) if link.view.flavour != "px4"
                              else int(m.param2) << 16 | int(m.param3) << 24)
                    asked[m.command] = ("set_mode", mode_names(custom, link.view.flavour)[0])
                elif m.command == mavlink.MAV_CMD_NAV_TAKEOFF:  # PX4's takeoff
                    asked[m.command] = ("set_mode", "TAKEOFF")
            continue
        for m in link.mav.parse_buffer(frame.data) or []:
            before = link.view.status
            link._handle(m)  # message by message (receive() takes a whole frame)
            if (m.get_type() == "COMMAND_ACK" and m.command in asked
                    and m.result == mavlink.MAV_RESULT_ACCEPTED):
                link.view.accepted(*asked.pop(m.command))
            st = link.view.status
            for beats in (1, BEATS_TO_SHOW_A_COMMAND):
                if st.arms_accepted and st.beats_since_arm == beats != before.beats_since_arm:
                    shown.append(("armed", "armed" if st.armed else "disarmed"))
                if (st.modes_accepted and st.beats_since_mode == beats
                        != before.beats_since_mode):
                    shown.append((st.mode_accepted, st.mode))
    assert ("armed", "armed") in shown and ("GUIDED", "GUIDED") in shown
    assert {"TAKEOFF", "RTL"} <= {asked_mode for asked_mode, _ in shown}
    assert all(asked_ == got for asked_, got in shown), [s for s in shown if s[0] != s[1]]
