"""Status over a flight as the recorded ArduPlane 4.7 and PX4 report it: boot (INITIALISING,
the GPS fix, home and GPS time), system_status per phase, the POSITION_TARGET_GLOBAL_INT echo
of a reposition, MISSION_ITEM_REACHED in GUIDED, TIMESYNC requests and the STATUSTEXT of a
speed change. In-process (autopilot, streams and protocol without sockets), simulated time;
tests/test_sim_flight_conformance.py holds a whole flight to the recordings."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, Mode
from sim_vehicle.autopilot.boot import GPS_FIX_FRACTION, INIT_FRACTION, INIT_MAX_S
from tests.recordings import recorded_frames, trace_path
from tests.test_sim_px4 import HOME_AMSL, Rig

BOOT_S = 1.0  # the rig's
INIT_S = INIT_FRACTION * BOOT_S
CALIBRATING, STANDBY, ACTIVE = 2, 3, 4
INITIALISING = 16


def _last(rig: Rig, mtype: str):
    msgs = rig.sink.take(mtype)
    assert msgs, f"no {mtype}"
    return msgs[-1]


def _heartbeat(rig: Rig):
    rig.sink.take("HEARTBEAT")
    rig.run(1.0)
    return _last(rig, "HEARTBEAT")


def test_arduplane_boots_initialising_then_gets_its_gps_fix_then_passes_prearm() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.ap.boot_s = boot_s = 10.0  # phases a few seconds long
    init_s, fix_s = min(INIT_FRACTION * boot_s, INIT_MAX_S), GPS_FIX_FRACTION * boot_s
    rig.run(init_s / 2)
    hb = _last(rig, "HEARTBEAT")
    assert (hb.custom_mode, hb.base_mode, hb.system_status) == (INITIALISING, 17, CALIBRATING)
    # While INITIALISING: no mode change, no arming (a client retries).
    assert rig.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, int(Mode.TAKEOFF)) == \
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 2989) == \
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    rig.run(init_s / 2 + 0.1)
    rig.sink.sent.clear()
    rig.run(fix_s - rig.ap.t_s - 0.1)  # booted, no GPS fix yet
    hb = _last(rig, "HEARTBEAT")
    assert (hb.custom_mode, hb.base_mode, hb.system_status) == (0, 81, STANDBY)
    gps = _last(rig, "GPS_RAW_INT")
    assert gps.fix_type == 1 and gps.lat == gps.lon == 0 and gps.satellites_visible == 0
    pos = _last(rig, "GLOBAL_POSITION_INT")
    assert pos.lat == pos.lon == 0  # no position before the fix, as ArduPlane
    clock = _last(rig, "SYSTEM_TIME")
    assert clock.time_unix_usec == 0 and clock.time_boot_ms > 0
    assert not _last(rig, "SYS_STATUS").onboard_control_sensors_health & 0x20  # GPS
    # No home before the fix: GET_HOME_POSITION fails, REQUEST_MESSAGE is accepted and
    # answers nothing, the stream stays quiet.
    assert not rig.sink.take("HOME_POSITION")
    assert rig.command_long(mavlink.MAV_CMD_GET_HOME_POSITION) == mavlink.MAV_RESULT_FAILED
    assert rig.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE,
                            mavlink.MAVLINK_MSG_ID_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
    assert not rig.sink.take("HOME_POSITION")

    rig.run(1.2)  # the fix
    assert rig.command_long(mavlink.MAV_CMD_GET_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
    assert _last(rig, "HOME_POSITION").altitude == round(HOME_AMSL * 1000)
    assert _last(rig, "SYSTEM_TIME").time_unix_usec > 0
    assert _last(rig, "GPS_RAW_INT").fix_type == 6  # RTK fixed, as ArduPlane SITL reports
    assert _last(rig, "GLOBAL_POSITION_INT").lat != 0
    status = _last(rig, "SYS_STATUS").onboard_control_sensors_health
    assert status & 0x20 and not status & 0x10000000  # GPS healthy, pre-arm not yet
    rig.run(boot_s - rig.ap.t_s + 0.6)
    assert _last(rig, "SYS_STATUS").onboard_control_sensors_health & 0x10000000


def test_arduplane_is_standby_armed_on_the_ground_and_active_once_flying() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(BOOT_S + 0.1)
    assert _heartbeat(rig).system_status == STANDBY
    assert rig.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, int(Mode.TAKEOFF)) == 0
    hb = _heartbeat(rig)
    assert (hb.custom_mode, hb.base_mode, hb.system_status) == (13, 89, STANDBY)
    assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    rig.run(0.05)
    hb = rig.sink.parser.parse_buffer(rig.telemetry.pack("HEARTBEAT", 0))[0]
    assert (hb.base_mode, hb.system_status) == (217, STANDBY)  # armed, still standing
    rig.run(10.0)
    hb = _last(rig, "HEARTBEAT")
    assert (hb.base_mode, hb.system_status) == (217, ACTIVE)
    assert rig.command_long(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == 0
    assert _heartbeat(rig).system_status == ACTIVE


def test_px4_is_active_as_soon_as_it_is_armed() -> None:
    rig = Rig(FLAVOUR_PX4)
    rig.run(INIT_S / 2)
    assert _last(rig, "HEARTBEAT").system_status == mavlink.MAV_STATE_BOOT
    rig.run(BOOT_S + 0.1)
    assert _heartbeat(rig).system_status == STANDBY
    assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    hb = _heartbeat(rig)
    assert hb.base_mode & 128 and hb.system_status == ACTIVE  # on the ground, as recorded


def _fly_guided(rig: Rig) -> None:
    rig.run(BOOT_S + 0.1)
    if rig.ap.flavour == FLAVOUR_PX4:
        rig.takeoff_amsl(HOME_AMSL + 60)
    else:
        assert rig.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, int(Mode.TAKEOFF)) == 0
        assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    rig.run(60.0)
    assert rig.ap.landed[0] == 2  # in the air
    if rig.ap.flavour == FLAVOUR_PX4:
        assert rig.hold() == 0
    else:
        assert rig.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, int(Mode.GUIDED)) == 0


def _reposition(rig: Rig, east_m: float, north_m: float, alt_amsl: float) -> int:
    lat, lon = rig.latlon(east_m, north_m)
    return rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, 5, (-1, 1, 0, 0), lat, lon, alt_amsl)


def test_arduplane_echoes_each_reposition_target_and_says_when_it_is_reached() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.run(BOOT_S + 0.1)
    rig.sink.sent.clear()
    rig.run(5.0)
    assert not rig.sink.take("POSITION_TARGET_GLOBAL_INT")  # not in MANUAL
    _fly_guided(rig)
    lat, lon = rig.latlon(600.0, 800.0)
    assert _reposition(rig, 600.0, 800.0, HOME_AMSL + 100) == 0
    rig.sink.sent.clear()
    rig.run(1.0)
    targets = rig.sink.take("POSITION_TARGET_GLOBAL_INT")
    assert len(targets) == 2  # MAV1_EXT_STAT, 2 Hz by default
    t = targets[-1]
    assert (t.coordinate_frame, t.type_mask) == (0, 0xFDF8)  # as recorded
    assert (t.lat_int, t.lon_int) == (round(lat * 1e7), round(lon * 1e7))
    assert t.alt == pytest.approx(HOME_AMSL + 100, abs=0.01)
    assert not rig.sink.take("MISSION_ITEM_REACHED")  # 1 km away
    for _ in range(120):
        rig.run(1.0)
        reached = rig.sink.take("MISSION_ITEM_REACHED")
        if reached:
            break
    assert [m.seq for m in reached] == [0]  # GUIDED: item 0
    # A reposition to where it already circles is reached again at once, as recorded.
    assert _reposition(rig, 600.0, 800.0, HOME_AMSL + 100) == 0
    rig.run(0.5)
    assert [m.seq for m in rig.sink.take("MISSION_ITEM_REACHED")] == [0]


def test_px4_streams_its_setpoint_and_reaches_no_item_outside_a_mission() -> None:
    rig = Rig(FLAVOUR_PX4)
    rig.run(BOOT_S + 0.1)
    assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    rig.sink.sent.clear()
    rig.run(2.0)
    assert not rig.sink.take("POSITION_TARGET_GLOBAL_INT")  # armed, still on the ground
    assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0
    _fly_guided(rig)
    assert _reposition(rig, 600.0, 800.0, HOME_AMSL + 100) == 0
    rig.sink.sent.clear()
    rig.run(1.0)
    targets = rig.sink.take("POSITION_TARGET_GLOBAL_INT")
    assert len(targets) == 10 and targets[-1].coordinate_frame == 5  # as recorded
    assert targets[-1].type_mask == 0 and math.isnan(targets[-1].vx)
    rig.run(120.0)
    assert not rig.sink.take("MISSION_ITEM_REACHED")


@pytest.mark.parametrize(("flavour", "period_s"), [(FLAVOUR_ARDUPILOT, 10.0),
                                                    (FLAVOUR_PX4, 0.1)])
def test_the_autopilot_sends_timesync_requests(flavour: str, period_s: float) -> None:
    rig = Rig(flavour)
    rig.run(60.0)
    requests = rig.sink.take("TIMESYNC")
    assert len(requests) == pytest.approx(60.0 / period_s, abs=1)
    assert all(m.tc1 == 0 for m in requests)
    assert 0 < requests[-1].ts1 <= rig.ap.t_s * 1e9
    # Not a stream a client configures.
    assert rig.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                            mavlink.MAVLINK_MSG_ID_TIMESYNC, 1e6) == mavlink.MAV_RESULT_DENIED


def test_arduplane_says_each_speed_change_px4_does_not() -> None:
    for flavour, said in ((FLAVOUR_ARDUPILOT, ["Set airspeed 20 m/s"] * 2), (FLAVOUR_PX4, [])):
        rig = Rig(flavour)
        _fly_guided(rig)
        rig.sink.take("STATUSTEXT")
        for _ in range(2):  # the same speed twice: said twice, as recorded
            assert rig.command_long(mavlink.MAV_CMD_DO_CHANGE_SPEED, 0, 20, -1) == 0
            rig.run(0.1)
        assert [m.text for m in rig.sink.take("STATUSTEXT")] == said, flavour


GPS_QUALITY_FIELDS = ("fix_type", "satellites_visible", "eph", "epv", "h_acc", "v_acc",
                      "vel_acc", "hdg_acc")


def _recorded_gps_quality(path) -> set[tuple[int, ...]]:
    """The GPS_RAW_INT quality fields of every fixed report in a recording."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    seen = set()
    for frame in recorded_frames(path):
        if frame.outgoing:
            continue
        for msg in parser.parse_buffer(frame.data) or []:
            if msg.get_type() == "GPS_RAW_INT" and msg.fix_type >= 3:
                seen.add(tuple(getattr(msg, f) for f in GPS_QUALITY_FIELDS))
    return seen


@pytest.mark.parametrize("flavour, recording", [
    (FLAVOUR_ARDUPILOT, ("arduplane-4.7-sitl", "observer-serial1.tlog")),
    (FLAVOUR_PX4, ("px4-sih-airplane", "companion-global-int-frames.mcap")),
])
def test_gps_raw_int_reports_the_fix_quality_the_recorded_autopilot_did(flavour, recording):
    (recorded,) = _recorded_gps_quality(trace_path(*recording))  # one set, all flight
    rig = Rig(flavour)
    rig.run(BOOT_S + 1.0)  # past the fix
    msg = _last(rig, "GPS_RAW_INT")
    assert tuple(getattr(msg, f) for f in GPS_QUALITY_FIELDS) == recorded
