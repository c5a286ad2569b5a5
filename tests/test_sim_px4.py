"""PX4 flavour: the rules the recordings of a real PX4 (SIH airplane) show, checked on the
autopilot and on the message handling without sockets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, custom_mode
from sim_vehicle.autopilot import NAV_PARKED, NAV_TAXI, Autopilot, FenceBox, Landed, Mode
from sim_vehicle.params import ParamTable
from sim_vehicle.protocol import Protocol
from sim_vehicle.telemetry import StreamSchedule, TelemetryEncoder
from sim_vehicle.wire import Framer
from swarm_shared.geo import GeoOrigin

HOME_AMSL = 489.4
GEO = GeoOrigin(47.397742, 8.545594, HOME_AMSL)
DT = 0.05
SYSID = 8
GCS = (SYSID, 191)  # the companion: the vehicle's system id, component 191


class FakeSink:
    """Collects what the protocol sends, decoded."""

    def __init__(self) -> None:
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.sent: list = []
        self.notes: list[str] = []
        self.reboots: list[int] = []  # vehicles the protocol asked to restart

    def send(self, link: object, frame: bytes) -> None:
        self.sent.extend(self.parser.parse_buffer(frame) or [])

    def timesync_reply(self, link: object, ts1_ns: int) -> None:
        pass

    def broadcast(self, vehicle: int, frame: bytes) -> None:
        self.send(None, frame)

    def note(self, vehicle: int, level: str, text: str, key: str | None = None) -> None:
        self.notes.append(text)

    def record(self, vehicle: int, kind: str, data: dict) -> None:
        pass

    def reboot(self, vehicle: int) -> None:
        self.reboots.append(vehicle)

    def take(self, mtype: str) -> list:
        out = [m for m in self.sent if m.get_type() == mtype]
        self.sent = [m for m in self.sent if m.get_type() != mtype]
        return out


class Rig:
    """One vehicle: autopilot, streams and protocol, driven by hand."""

    def __init__(self, flavour: str = FLAVOUR_PX4, fence: FenceBox | None = None,
                 own_params: bool = False, **params: float) -> None:
        # own_params: the flavour's parameter set (PX4 names and defaults on PX4); by default
        # every rig flies ArduPlane's defaults, whatever the flavour.
        table = ParamTable(1, {"FENCE_ENABLE": 1 if fence else 0, **params}, sysids=[SYSID],
                           flavour=flavour if own_params else FLAVOUR_ARDUPILOT)
        self.ap = Autopilot(table, GEO, np.zeros((1, 2)), np.array([HOME_AMSL]), 0.0,
                            fence=fence, flavour=flavour, boot_s=1.0)
        self.framers = [Framer(SYSID, 1, None)]
        self.schedule = StreamSchedule(self.ap)
        self.schedule.open("link", 0)  # the one link this rig talks on
        self.telemetry = TelemetryEncoder(self.ap, self.framers, flavour, 0.0)
        self.sink = FakeSink()
        self.protocol = Protocol(self.ap, self.schedule, self.telemetry, self.framers,
                                 self.sink, flavour, [SYSID])
        self._gcs = mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])

    def fly(self, seconds: float) -> None:
        for _ in range(round(seconds / DT)):
            self.ap.step(DT)

    def run(self, seconds: float) -> None:
        """Fly as the server does, minus the sockets: step, publish the events, stream what
        is due on the rig's link into the sink."""
        for _ in range(round(seconds / DT)):
            self.ap.step(DT)
            for event in self.ap.drain_events():
                self.protocol.publish(event)
            due = self.schedule.due(self.ap.t_s)
            for data in self.telemetry.encode_links(due, self.schedule.vehicle).values():
                self.sink.send("link", data)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        decoded = mavlink.MAVLink(None).decode(bytearray(msg.pack(self._gcs)))
        self.protocol.handle(0, "link", decoded, 0.0)

    def command_long(self, command: int, *params: float) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(mavlink.MAVLink_command_long_message(SYSID, 1, command, 0, *p))
        return self.sink.take("COMMAND_ACK")[-1].result

    def command_int(self, command: int, frame: int, params: tuple, lat: float, lon: float,
                    alt: float) -> int:
        p = [*params, *([0.0] * (4 - len(params)))]
        self.send(mavlink.MAVLink_command_int_message(
            SYSID, 1, frame, command, 0, 0, *p, round(lat * 1e7), round(lon * 1e7), alt))
        return self.sink.take("COMMAND_ACK")[-1].result

    def heartbeat(self, sysid: int, component: int = 191, wall_s: float = 0.0,
                  mav_type: int = mavlink.MAV_TYPE_ONBOARD_CONTROLLER) -> None:
        sender = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=component)
        msg = mavlink.MAVLink_heartbeat_message(mav_type, 8, 0, 0, 4, 3)
        decoded = mavlink.MAVLink(None).decode(bytearray(msg.pack(sender)))
        self.protocol.handle(0, "link", decoded, wall_s)

    def param_set(self, name: str, value: float, param_type: int = 9) -> list:
        self.send(mavlink.MAVLink_param_set_message(SYSID, 1, name.encode(), value, param_type))
        return self.sink.take("PARAM_VALUE")

    def param_read(self, name: str) -> list:
        self.send(mavlink.MAVLink_param_request_read_message(SYSID, 1, name.encode(), -1))
        return self.sink.take("PARAM_VALUE")

    def hold(self) -> int:  # DO_SET_MODE AUTO.LOITER, as MAVSDK and the companion send it
        return self.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3)

    def takeoff_amsl(self, alt_amsl: float) -> None:
        self.fly(1.1)
        assert self.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan,
                                 math.nan, math.nan, alt_amsl) == 0
        assert self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0

    def latlon(self, east_m: float, north_m: float) -> tuple[float, float]:
        lat, lon = GEO.to_lat_lon_deg(np.array([east_m, north_m]))
        return float(lat), float(lon)

    @property
    def rel_alt(self) -> float:
        return float(self.ap.state.alt_m[0])


def until(rig: Rig, predicate, limit_s: float) -> float:
    """Fly until predicate(rig) holds; returns the simulated time it took."""
    t0 = rig.ap.t_s
    while not predicate(rig):
        rig.ap.step(DT)
        assert rig.ap.t_s - t0 < limit_s, "condition not reached in time"
    return rig.ap.t_s - t0


def test_px4_takeoff_ends_in_auto_loiter_by_itself_at_the_takeoff_altitude() -> None:
    rig = Rig()
    rig.takeoff_amsl(HOME_AMSL + 50.6)  # the recording: param7 540 AMSL, home 489.4
    assert rig.ap.mode[0] == Mode.TAKEOFF
    until(rig, lambda r: r.rel_alt >= 49.0, 120)
    assert rig.ap.mode[0] == Mode.TAKEOFF  # not done yet a metre and a half below
    until(rig, lambda r: r.ap.mode[0] != Mode.TAKEOFF, 30)
    # Done at the takeoff altitude (within 1 m), and PX4 picks Hold by itself.
    assert rig.rel_alt >= 49.6
    assert rig.ap.mode[0] == Mode.LOITER and rig.ap.landed[0] == Landed.IN_AIR
    assert custom_mode(int(rig.ap.mode[0]), FLAVOUR_PX4) == 0x03040000
    rig.fly(120)
    assert rig.ap.mode[0] == Mode.LOITER and abs(rig.rel_alt - 50.6) < 1.0
    # Circling the takeoff waypoint (where the roll started) at the loiter radius.
    d = float(np.hypot(*rig.ap.state.pos_enu_m[0]))
    assert abs(d - rig.ap.params.value("WP_LOITER_RAD", 0)) < 15


def test_px4_takeoff_cut_short_by_hold_sinks_back_and_never_reaches_the_hold_altitude() -> None:
    rig = Rig()
    rig.takeoff_amsl(HOME_AMSL + 50.6)
    until(rig, lambda r: r.rel_alt >= 20, 60)  # the companion's "airborne" at 20 m
    assert rig.hold() == 0
    # The hold target 100 m up is accepted (as PX4 did, frame 5) but not flown.
    lat, lon = rig.latlon(0, 1000)
    assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_INT,
                           (-1, 1, 0, math.nan), lat, lon, HOME_AMSL + 100) == 0
    assert custom_mode(int(rig.ap.mode[0]), FLAVOUR_PX4) == 0x03040000  # AUTO.LOITER
    alts = []
    took = until(rig, lambda r: alts.append(r.rel_alt) or r.ap.landed[0] == Landed.ON_GROUND,
                 30)
    assert max(alts) < 22 and took < 10  # sank at about 4 m/s, as the real one did
    assert rig.ap.nav[0] == NAV_PARKED and rig.ap.armed[0]
    texts = [e.text for e in rig.ap.drain_events()]
    assert any("Takeoff interrupted" in t for t in texts)
    assert any("Takeoff failed" in t for t in texts)
    rig.fly(60)
    assert rig.rel_alt == 0 and custom_mode(int(rig.ap.mode[0]), FLAVOUR_PX4) == 0x03040000
    # A new NAV_TAKEOFF is the way back up.
    assert rig.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan,
                            math.nan, HOME_AMSL + 50) == 0
    until(rig, lambda r: r.ap.mode[0] == Mode.LOITER and r.rel_alt > 45, 120)


def test_ardupilot_mode_change_during_takeoff_flies_on() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.fly(1.1)
    assert rig.ap.set_mode(0, Mode.TAKEOFF).ok and rig.ap.arm(0).ok
    until(rig, lambda r: r.rel_alt >= 20, 60)
    lat, lon = rig.latlon(0, 1000)
    assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION,
                           mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 1, 0, 0), lat, lon,
                           100) == 0
    until(rig, lambda r: r.rel_alt > 95, 60)


def test_px4_takeoff_below_current_altitude_rolls_on_the_runway_without_climbing() -> None:
    rig = Rig()
    rig.takeoff_amsl(50.0)  # a relative altitude sent as if it were AMSL
    assert rig.ap.mode[0] == Mode.TAKEOFF
    texts = [e.text for e in rig.ap.drain_events()]
    assert "Already higher than takeoff altitude" in texts
    rig.fly(30)
    assert rig.ap.mode[0] == Mode.TAKEOFF and rig.ap.nav[0] == NAV_TAXI
    assert rig.rel_alt == 0 and rig.ap.landed[0] == Landed.ON_GROUND
    north = float(rig.ap.state.pos_enu_m[0, 1])
    assert 200 < north < 260  # along the runway heading at taxi speed (8 m/s)


def test_px4_in_air_takeoff_below_current_altitude_completes_at_once() -> None:
    rig = Rig()
    rig.takeoff_amsl(HOME_AMSL + 60)
    until(rig, lambda r: r.ap.mode[0] == Mode.LOITER, 120)
    assert rig.command_long(mavlink.MAV_CMD_NAV_TAKEOFF, math.nan, 0, 0, math.nan, math.nan,
                            math.nan, HOME_AMSL + 30) == 0
    assert rig.ap.mode[0] == Mode.LOITER and rig.ap.landed[0] == Landed.IN_AIR


def test_px4_reposition_only_in_amsl_frames() -> None:
    """Frame 6 was refused with 9 by the recorded PX4 and frame 5 flown; frame 0 (GLOBAL,
    AMSL too) is what MAVSDK's goto_location sends PX4, so it is taken as well."""
    rig = Rig()
    rig.takeoff_amsl(HOME_AMSL + 60)
    until(rig, lambda r: r.ap.mode[0] == Mode.LOITER, 120)
    center = rig.ap.center_enu_m[0].copy()
    lat, lon = rig.latlon(400, 900)
    for frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                  mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
        assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, frame, (-1, 1, 0, math.nan), lat,
                               lon, 100) == 9  # MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME
        assert np.allclose(rig.ap.center_enu_m[0], center)  # not flown
    assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_INT,
                           (-1, 1, 0, math.nan), lat, lon, HOME_AMSL + 100) == 0
    assert np.allclose(rig.ap.center_enu_m[0], [400, 900], atol=0.5)
    assert rig.ap.alt_target_m[0] == pytest.approx(100)
    lat, lon = rig.latlon(-200, 700)
    assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL,
                           (-1, 1, 0, math.nan), lat, lon, HOME_AMSL + 110) == 0
    assert np.allclose(rig.ap.center_enu_m[0], [-200, 700], atol=0.5)
    assert rig.ap.alt_target_m[0] == pytest.approx(110)
    # COMMAND_LONG has no frame field; PX4 reads it as AMSL and takes it.
    lat, lon = rig.latlon(-300, 600)
    assert rig.command_long(mavlink.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon,
                            HOME_AMSL + 90) == 0
    assert np.allclose(rig.ap.center_enu_m[0], [-300, 600], atol=0.5)


def test_ardupilot_reposition_still_takes_relative_frames() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    rig.fly(1.1)
    assert rig.ap.set_mode(0, Mode.TAKEOFF).ok and rig.ap.arm(0).ok
    rig.fly(40)
    lat, lon = rig.latlon(400, 900)
    assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION,
                           mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, (-1, 1, 0, 0), lat, lon,
                           100) == 0


def test_set_message_interval_px4_refuses_mission_current_and_fence_status() -> None:
    rig = Rig()
    for msg_id, result in ((mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, 4),
                           (mavlink.MAVLINK_MSG_ID_FENCE_STATUS, 4),
                           (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0),
                           (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0),
                           (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 0)):
        assert rig.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1) == result


def test_set_message_interval_ardupilot_accepts_any_message() -> None:
    rig = Rig(FLAVOUR_ARDUPILOT)
    for msg_id in (mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, mavlink.MAVLINK_MSG_ID_FENCE_STATUS,
                   mavlink.MAVLINK_MSG_ID_HOME_POSITION, mavlink.MAVLINK_MSG_ID_RC_CHANNELS,
                   mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT):
        assert rig.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6) == 0
    # ... but not one it has no ap_message for.
    assert rig.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                            mavlink.MAVLINK_MSG_ID_STATUSTEXT, 1e6) == 2
    assert any("No ap_message for mavlink id (253)" in m.text
               for m in rig.sink.take("STATUSTEXT"))


def _stream_counts(flavour: str, seconds: float = 20.0) -> dict[str, int]:
    fence = FenceBox(-1000.0, -1000.0, 1000.0, 1000.0)
    rig = Rig(flavour, fence=fence)
    rig.fly(1.0)  # booted (a GPS fix: HOME_POSITION from here on)
    counts: dict[str, int] = {}
    t = 0.0
    while t < seconds - 1e-9:
        rig.ap.step(DT)
        t += DT
        due = rig.schedule.due(rig.ap.t_s)
        for data in rig.telemetry.encode_due(due, np.ones(1, dtype=bool)).values():
            for m in rig.sink.parser.parse_buffer(data) or []:
                counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_px4_streams_home_position_at_half_a_hertz_and_no_fence_status() -> None:
    px4 = _stream_counts(FLAVOUR_PX4)
    assert px4["HOME_POSITION"] == 10
    assert "FENCE_STATUS" not in px4
    ardupilot = _stream_counts(FLAVOUR_ARDUPILOT)
    assert ardupilot["HOME_POSITION"] == 20  # SR0_EXTRA3 = 1 Hz
    assert ardupilot["FENCE_STATUS"] == 40


def test_px4_rtl_stays_armed_loitering_over_home() -> None:
    rig = Rig()
    rig.takeoff_amsl(HOME_AMSL + 60)
    until(rig, lambda r: r.ap.mode[0] == Mode.LOITER, 120)
    lat, lon = rig.latlon(800, 800)
    assert rig.command_int(mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_INT,
                           (-1, 1, 0, math.nan), lat, lon, HOME_AMSL + 100) == 0
    rig.fly(90)
    assert rig.command_long(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 5) == 0  # AUTO.RTL
    rig.fly(240)
    assert rig.ap.mode[0] == Mode.RTL and rig.ap.armed[0]
    assert rig.ap.landed[0] == Landed.IN_AIR
    d = float(np.hypot(*rig.ap.state.pos_enu_m[0]))
    radius = rig.ap.params.value("WP_LOITER_RAD", 0)
    assert abs(d - radius) < 15 and abs(rig.rel_alt - 100) < 2  # recorded: r 80, ~100 m


@pytest.mark.parametrize("flavour", [FLAVOUR_ARDUPILOT, FLAVOUR_PX4])
def test_arduplane_tells_a_new_home_on_a_link_that_does_not_stream_it(flavour):
    # The recorded ArduPlane sent GPS_GLOBAL_ORIGIN and HOME_POSITION at arming on the
    # companion's link, where the companion had turned HOME_POSITION off; the sim does the
    # same for DO_SET_HOME and arming. PX4 is not recorded doing so, and the sim does not.
    rig = Rig(flavour)
    rig.run(3.0)
    assert rig.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                            mavlink.MAVLINK_MSG_ID_HOME_POSITION, -1) == 0
    first_home = rig.telemetry.pack("HOME_POSITION", 0)
    rig.run(2.0)
    rig.sink.sent.clear()
    lat, lon = GEO.to_lat_lon_deg(np.array([[300.0, 200.0]]))
    assert rig.command_int(mavlink.MAV_CMD_DO_SET_HOME, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                           (0,), float(lat[0]), float(lon[0]), 12.0) == 0
    rig.run(0.5)
    origin, home = rig.sink.take("GPS_GLOBAL_ORIGIN"), rig.sink.take("HOME_POSITION")
    if flavour == FLAVOUR_PX4:
        assert origin == home == []
        return
    assert len(origin) == len(home) == 1
    assert home[0].altitude == round((HOME_AMSL + 12.0) * 1000)
    assert abs(home[0].latitude - round(lat[0] * 1e7)) <= 1
    # The EKF origin stays where the first home was.
    was = mavlink.MAVLink(None).decode(bytearray(first_home))
    assert (origin[0].latitude, origin[0].longitude, origin[0].altitude) == \
        (was.latitude, was.longitude, was.altitude)
    rig.sink.sent.clear()
    assert rig.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    rig.run(0.5)
    assert len(rig.sink.take("HOME_POSITION")) == 1  # arming sets home again
    assert len(rig.sink.take("GPS_GLOBAL_ORIGIN")) == 1


@pytest.mark.parametrize("flavour", [FLAVOUR_ARDUPILOT, FLAVOUR_PX4])
def test_get_message_interval_answers_before_its_ack(flavour):
    # Both autopilots send MESSAGE_INTERVAL from within the command handler, whose result
    # the ACK then carries: a client may read the ACK and stop listening.
    rig = Rig(flavour)
    rig.run(2.0)
    rig.sink.sent.clear()
    rig.send(mavlink.MAVLink_command_long_message(
        SYSID, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0, 0, 0, 0, 0, 0))
    replies = [m for m in rig.sink.sent if m.get_type() in ("MESSAGE_INTERVAL", "COMMAND_ACK")]
    assert [m.get_type() for m in replies] == ["MESSAGE_INTERVAL", "COMMAND_ACK"]
    assert replies[0].message_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert replies[0].interval_us > 0 and replies[1].result == 0


@pytest.mark.parametrize(("flavour", "msg_id", "interval_us", "result"), [
    # ArduPilot: a message it can schedule but is not sending is disabled (-1) ...
    (FLAVOUR_ARDUPILOT, mavlink.MAVLINK_MSG_ID_RAW_IMU, -1, mavlink.MAV_RESULT_ACCEPTED),
    # ... one it cannot schedule is not available (0) and the command FAILED.
    (FLAVOUR_ARDUPILOT, mavlink.MAVLINK_MSG_ID_HIL_STATE, 0, mavlink.MAV_RESULT_FAILED),
    (FLAVOUR_ARDUPILOT, 70_000, 0, mavlink.MAV_RESULT_FAILED),
    # PX4: 0 for any stream it does not have, ACCEPTED.
    (FLAVOUR_PX4, mavlink.MAVLINK_MSG_ID_RAW_IMU, 0, mavlink.MAV_RESULT_ACCEPTED),
    (FLAVOUR_PX4, mavlink.MAVLINK_MSG_ID_HIL_STATE, 0, mavlink.MAV_RESULT_ACCEPTED),
])
def test_get_message_interval_of_what_is_not_streamed(flavour, msg_id, interval_us, result):
    rig = Rig(flavour)
    rig.run(2.0)
    rig.sink.sent.clear()
    rig.send(mavlink.MAVLink_command_long_message(
        SYSID, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, msg_id, 0, 0, 0, 0, 0, 0))
    reply, ack = (m for m in rig.sink.sent if m.get_type() in ("MESSAGE_INTERVAL", "COMMAND_ACK"))
    assert (reply.message_id, reply.interval_us, ack.result) == (msg_id & 0xFFFF, interval_us,
                                                                 result)


def test_arduplane_sends_its_ekf_origin_on_request_once_it_has_one():
    rig = Rig(FLAVOUR_ARDUPILOT)
    origin_id = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
    assert rig.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, origin_id) == 0
    assert rig.sink.take("GPS_GLOBAL_ORIGIN") == []  # no GPS fix yet: nothing to send
    rig.run(3.0)
    home = mavlink.MAVLink(None).decode(bytearray(rig.telemetry.pack("HOME_POSITION", 0)))
    rig.sink.sent.clear()
    assert rig.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, origin_id) == 0
    (origin,) = rig.sink.take("GPS_GLOBAL_ORIGIN")
    assert (origin.latitude, origin.longitude, origin.altitude) == \
        (home.latitude, home.longitude, home.altitude)
    assert Rig(FLAVOUR_PX4).command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, origin_id) != 0
