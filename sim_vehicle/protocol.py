"""What each incoming MAVLink message does to a simulated vehicle, and what it answers.

Transport-free: `Protocol.handle` gets a decoded pymavlink message and the link it came on and
replies through a `Sink` (the server). Every COMMAND_LONG / COMMAND_INT / SET_MODE gets a
COMMAND_ACK; commands the simulator does not implement get MAV_RESULT_UNSUPPORTED; refused
ones get the result ArduPlane gives (DENIED for bad arguments or targets outside the fence,
FAILED for "not now") plus a STATUSTEXT saying why.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol as TypingProtocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cap_companion.core.grid import GeoOrigin
from mavlink_vocab.modes import (
    FLAG_CUSTOM_MODE_ENABLED,
    FLAVOUR_PX4,
    Mode,
    decode_ardupilot,
    decode_px4,
    decode_px4_custom,
)

from . import missions
from .autopilot import ACCEPTED, Autopilot, Outcome, Result, Severity
from .params import (
    ALIASES,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamError,
    ParamTable,
)
from .telemetry import (
    DATA_STREAM_GROUPS,
    STREAM_INDEX,
    STREAMS,
    StreamSchedule,
    TelemetryEncoder,
)
from .wire import Framer, statustext_chunks

FORCE_ARM_MAGIC = 2989
FORCE_DISARM_MAGIC = 21196
INT32_MAX = 2**31 - 1
MAV_DO_REPOSITION_FLAGS_CHANGE_MODE = 1

# MAV_FRAME numbering
FRAME_GLOBAL = 0
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
FRAME_LOCAL_OFFSET_NED = 7

# Messages PX4 streams (or not) but refuses SET_MESSAGE_INTERVAL for (FAILED, as recorded).
PX4_FIXED_INTERVAL_MESSAGES = frozenset({mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
                                         mavlink.MAVLINK_MSG_ID_FENCE_STATUS})

# Messages ArduPilot can schedule (GCS_MAVLINK::mavlink_id_to_ap_message_id): it accepts
# SET_MESSAGE_INTERVAL for any of these, streamed by the simulator or not, and answers any
# other id with DENIED and "No ap_message for mavlink id (N)".
ARDUPILOT_SCHEDULABLE = frozenset(
    getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in (
        "HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT",
        "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "SYS_STATUS", "POWER_STATUS", "MCU_STATUS",
        "MEMINFO", "NAV_CONTROLLER_OUTPUT", "MISSION_CURRENT", "VFR_HUD", "SERVO_OUTPUT_RAW",
        "RC_CHANNELS", "RC_CHANNELS_RAW", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2",
        "SCALED_IMU3", "SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3",
        "GPS_RAW_INT", "GPS_RTK", "GPS2_RAW", "GPS2_RTK", "SYSTEM_TIME", "RC_CHANNELS_SCALED",
        "PARAM_VALUE", "FENCE_STATUS", "AHRS", "SIMSTATE", "SIM_STATE", "AHRS2", "HWSTATUS",
        "WIND", "RANGEFINDER", "DISTANCE_SENSOR", "TERRAIN_REQUEST", "BATTERY2",
        "CAMERA_FEEDBACK", "GIMBAL_DEVICE_ATTITUDE_STATUS",
        "AUTOPILOT_STATE_FOR_GIMBAL_DEVICE", "OPTICAL_FLOW", "MAG_CAL_PROGRESS",
        "MAG_CAL_REPORT", "EKF_STATUS_REPORT", "LOCAL_POSITION_NED", "PID_TUNING",
        "VIBRATION", "RPM", "MISSION_ITEM_REACHED", "ATTITUDE_TARGET",
        "POSITION_TARGET_GLOBAL_INT", "POSITION_TARGET_LOCAL_NED", "ADSB_VEHICLE",
        "BATTERY_STATUS", "AOA_SSA", "DEEPSTALL", "EXTENDED_SYS_STATE", "AUTOPILOT_VERSION",
        "EFI_STATUS", "GENERATOR_STATUS", "WINCH_STATUS", "ESC_TELEMETRY_1_TO_4",
        "HIGH_LATENCY2", "AIS_VESSEL", "UAVIONIX_ADSB_OUT_STATUS")
    if hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"))

FTP_OPCODE_ACK = 128
FTP_OPCODE_NAK = 129
FTP_ERR_INVALID_SESSION = 4
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10
_FTP_PATH_OPS = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14})
_FTP_SESSION_OPS = frozenset({5, 7, 15})


class Sink(TypingProtocol):
    """What the protocol needs from the transport."""

    def send(self, link: object, frame: bytes) -> None: ...
    def broadcast(self, vehicle: int, frame: bytes) -> None: ...
    def note(self, vehicle: int, level: str, text: str, key: str | None = None) -> None: ...
    def record(self, vehicle: int, kind: str, data: dict) -> None: ...


@dataclass(frozen=True)
class Command:
    """COMMAND_LONG and COMMAND_INT in one shape; lat/lon in degrees (None = unused)."""

    command: int
    params: tuple[float, float, float, float]
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float
    frame: int
    source: tuple[int, int]
    msg_type: str


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry else f"CMD_{command}"


def _text(value: object) -> str:
    if isinstance(value, bytes | bytearray):
        value = value.decode("ascii", "replace")
    return str(value).split("\x00", 1)[0].strip()


def int_to_float_bytes(value: int) -> float:
    """An int32's bytes read as a float32: PX4's byte-wise parameter encoding."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


def float_bytes_to_int(value: float) -> int:
    """The int32 whose bytes a byte-wise encoded float carries."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class Protocol:
    """Message handling for all vehicles of a simulator process."""

    def __init__(self, autopilot: Autopilot, schedule: StreamSchedule,
                 telemetry: TelemetryEncoder, framers: list[Framer], sink: Sink,
                 flavour: str, sysids: list[int]) -> None:
        self.ap = autopilot
        self.params: ParamTable = autopilot.params
        self.geo: GeoOrigin = autopilot.geo
        self.schedule = schedule
        self.telemetry = telemetry
        self.framers = framers
        self.sink = sink
        self.flavour = flavour
        self.sysids = sysids
        self.uploads: dict[int, missions.Upload] = {}
        self._statustext_id = 0
        self._after_ack: list[Callable[[], bytes]] = []
        self._messages: dict[str, Callable] = {
            "HEARTBEAT": self._heartbeat,
            "COMMAND_LONG": self._command_long,
            "COMMAND_INT": self._command_int,
            "SET_MODE": self._set_mode_msg,
            "PARAM_REQUEST_LIST": self._param_request_list,
            "PARAM_REQUEST_READ": self._param_request_read,
            "PARAM_SET": self._param_set,
            "REQUEST_DATA_STREAM": self._request_data_stream,
            "MISSION_COUNT": self._mission_count,
            "MISSION_ITEM_INT": self._mission_item,
            "MISSION_ITEM": self._mission_item,
            "MISSION_REQUEST_LIST": self._mission_request_list,
            "MISSION_REQUEST_INT": self._mission_request,
            "MISSION_REQUEST": self._mission_request,
            "MISSION_CLEAR_ALL": self._mission_clear_all,
            "MISSION_SET_CURRENT": self._mission_set_current,
            "MISSION_ACK": self._ignore,
            "TIMESYNC": self._timesync,
            "FILE_TRANSFER_PROTOCOL": self._ftp,
            "SET_POSITION_TARGET_GLOBAL_INT": self._position_target_global,
        }
        self._commands: dict[int, Callable[[int, object, Command], Outcome]] = {
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda i, link, c: self.ap.set_mode(
                i, Mode.RTL),
            mavlink.MAV_CMD_NAV_LOITER_UNLIM: lambda i, link, c: self.ap.set_mode(
                i, Mode.LOITER),
            mavlink.MAV_CMD_MISSION_START: self._cmd_mission_start,
            mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: lambda i, link, c: self._set_current(
                i, c.params[0]),
            mavlink.MAV_CMD_DO_CHANGE_SPEED: lambda i, link, c: self.ap.change_speed(
                i, c.params[1]),
            mavlink.MAV_CMD_DO_CHANGE_ALTITUDE: self._cmd_change_altitude,
            mavlink.MAV_CMD_DO_SET_HOME: self._cmd_set_home,
            mavlink.MAV_CMD_DO_FENCE_ENABLE: self._cmd_fence_enable,
        }

    # --- entry point ------------------------------------------------------------------------

    def handle(self, i: int, link: object, msg: mavlink.MAVLink_message, wall_s: float) -> None:
        """Act on one message from `link` for vehicle i (already checked to be addressed to
        it)."""
        handler = self._messages.get(msg.get_type())
        if handler is not None:
            handler(i, link, msg, wall_s)

    def _ignore(self, *_args: object) -> None:
        return None

    # --- helpers --------------------------------------------------------------------------

    def statustext(self, i: int, severity: int, text: str, link: object | None = None) -> None:
        """STATUSTEXT to one link, or to every link of the vehicle."""
        chunks = statustext_chunks(text)
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 65535 + 1
        text_id = self._statustext_id if len(chunks) > 1 else 0
        for k, chunk in enumerate(chunks):
            frame = self.framers[i].message(
                mavlink.MAVLink_statustext_message(int(severity), chunk, text_id, k))
            if link is None:
                self.sink.broadcast(i, frame)
            else:
                self.sink.send(link, frame)

    def _reply(self, i: int, link: object, msg: mavlink.MAVLink_message) -> None:
        self.sink.send(link, self.framers[i].message(msg))

    def _target(self, i: int, cmd: Command) -> tuple[np.ndarray, float] | Outcome:
        """ENU position and altitude above home of a location command; NaN / INT32_MAX
        lat/lon keep the current target, NaN altitude keeps the current altitude."""
        ap = self.ap
        relative = cmd.frame in (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT)
        if not relative and cmd.frame not in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            return Outcome(Result.DENIED, f"frame {cmd.frame} not supported (use 0, 3, 5 or 6)")
        if cmd.lat_deg is None or cmd.lon_deg is None:
            pos = ap.current_target_enu_m(i)
        else:
            lat, lon = cmd.lat_deg, cmd.lon_deg
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return Outcome(Result.DENIED, f"lat/lon {lat:g}, {lon:g} out of range")
            pos = np.asarray(self.geo.to_enu_m(lat, lon), dtype=np.float64)
        alt = cmd.alt_m
        if math.isnan(alt):
            return pos, math.nan
        if not math.isfinite(alt):
            return Outcome(Result.DENIED, "altitude is not finite")
        return pos, alt if relative else alt - float(ap.home_alt_amsl_m[i])

    # --- heartbeats, time ------------------------------------------------------------------

    def _heartbeat(self, i: int, link: object, msg: mavlink.MAVLink_message,
                   wall_s: float) -> None:
        # As ArduPlane: only the ground station's system id (MAV_GCS_SYSID, per vehicle)
        # feeds the GCS failsafe, whatever component or type the heartbeat comes from. A
        # companion that should keep it alive sets MAV_GCS_SYSID to its own system id.
        # PX4 has no such id: any ground station's HEARTBEAT (type GCS) keeps its data link
        # alive, an onboard computer's does not.
        if self.flavour == FLAVOUR_PX4:
            if msg.type == mavlink.MAV_TYPE_GCS:
                self.ap.heartbeat(i, wall_s)
        elif msg.get_srcSystem() == int(self.params.value("MAV_GCS_SYSID", i)):
            self.ap.heartbeat(i, wall_s)

    def _timesync(self, i: int, link: object, msg: mavlink.MAVLink_message,
                  wall_s: float) -> None:
        if msg.tc1 == 0:  # a request: answer with our (simulated) clock in ns
            self._reply(i, link, mavlink.MAVLink_timesync_message(
                int(self.ap.t_s * 1e9), msg.ts1))

    # --- commands ---------------------------------------------------------------------------

    def _command_long(self, i: int, link: object, msg: mavlink.MAVLink_message,
                      wall_s: float) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        lat = msg.param5 if math.isfinite(msg.param5) else None
        lon = msg.param6 if math.isfinite(msg.param6) else None
        # ArduPilot reads COMMAND_LONG locations as MAV_FRAME_GLOBAL (altitude AMSL).
        cmd = Command(msg.command, p, lat, lon, msg.param7, FRAME_GLOBAL,
                      (msg.get_srcSystem(), msg.get_srcComponent()), "COMMAND_LONG")
        self._run_command(i, link, cmd)

    def _command_int(self, i: int, link: object, msg: mavlink.MAVLink_message,
                     wall_s: float) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        lat = None if msg.x == INT32_MAX else msg.x * 1e-7
        lon = None if msg.y == INT32_MAX else msg.y * 1e-7
        cmd = Command(msg.command, p, lat, lon, msg.z, msg.frame,
                      (msg.get_srcSystem(), msg.get_srcComponent()), "COMMAND_INT")
        self._run_command(i, link, cmd)

    def _later(self, make_frame: Callable[[], bytes]) -> None:
        """A reply that must follow the COMMAND_ACK (REQUEST_MESSAGE: ACK, then message).
        It is framed after the ACK too: signed frames must carry increasing timestamps in
        the order they are sent, or the receiver rejects the later one as a replay."""
        self._after_ack.append(make_frame)

    def _run_command(self, i: int, link: object, cmd: Command) -> None:
        self._after_ack = []
        handler = self._commands.get(cmd.command)
        if handler is None:
            outcome = Outcome(Result.UNSUPPORTED, f"{command_name(cmd.command)} not supported")
        else:
            try:
                outcome = handler(i, link, cmd)
            except (ValueError, OverflowError) as exc:  # e.g. int(NaN) in a parameter
                outcome = Outcome(Result.DENIED, f"{command_name(cmd.command)}: {exc}")
        self._ack(i, link, cmd.command, outcome, cmd.source)
        for make_frame in self._after_ack:
            self.sink.send(link, make_frame())
        self._after_ack = []
        self.sink.record(i, "command", {
            "msg": cmd.msg_type, "command": cmd.command, "name": command_name(cmd.command),
            "params": [*cmd.params, cmd.lat_deg, cmd.lon_deg, cmd.alt_m], "frame": cmd.frame,
            "from": list(cmd.source), "result": int(outcome.result),
            "result_name": outcome.result.name, "reason": outcome.reason})

    def _ack(self, i: int, link: object, command: int, outcome: Outcome,
             source: tuple[int, int]) -> None:
        self._reply(i, link, mavlink.MAVLink_command_ack_message(
            command, int(outcome.result), 0, 0, source[0], source[1]))
        if not outcome.ok:
            name = command_name(command) if command != 11 else "SET_MODE"
            self.sink.note(i, "warning", f"{name} -> {outcome.result.name}: {outcome.reason}")
            if outcome.reason and outcome.result != Result.UNSUPPORTED:
                self.statustext(i, Severity.WARNING, outcome.reason)

    def _mode_from(self, custom: float, sub: float) -> tuple[Mode | None, str]:
        if self.flavour == FLAVOUR_PX4:
            return decode_px4(int(custom), int(sub))
        return decode_ardupilot(int(custom))

    def _cmd_set_mode(self, i: int, link: object, cmd: Command) -> Outcome:
        base, custom, sub = cmd.params[:3]
        if not _finite(base, custom):
            return Outcome(Result.DENIED, "DO_SET_MODE parameters are not finite")
        if not int(base) & FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(Result.UNSUPPORTED, "DO_SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE")
        mode, why = self._mode_from(custom, sub if math.isfinite(sub) else 0)
        if mode is None:
            return Outcome(Result.FAILED, why)
        return self.ap.set_mode(i, mode)

    def _set_mode_msg(self, i: int, link: object, msg: mavlink.MAVLink_message,
                      wall_s: float) -> None:
        if not msg.base_mode & FLAG_CUSTOM_MODE_ENABLED:
            outcome = Outcome(Result.UNSUPPORTED, "SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE")
        else:
            if self.flavour == FLAVOUR_PX4:
                mode, why = decode_px4_custom(msg.custom_mode)
            else:
                mode, why = decode_ardupilot(msg.custom_mode)
            outcome = Outcome(Result.FAILED, why) if mode is None else self.ap.set_mode(i, mode)
        # ArduPilot acknowledges SET_MODE with COMMAND_ACK carrying the message id (11).
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        self._ack(i, link, mavlink.MAVLINK_MSG_ID_SET_MODE, outcome, source)
        self.sink.record(i, "command", {"msg": "SET_MODE", "command": 11, "name": "SET_MODE",
                                        "params": [msg.base_mode, msg.custom_mode],
                                        "from": list(source), "result": int(outcome.result),
                                        "result_name": outcome.result.name,
                                        "reason": outcome.reason})

    def _cmd_arm(self, i: int, link: object, cmd: Command) -> Outcome:
        action, magic = cmd.params[:2]
        if action == 1:
            return self.ap.arm(i, force=magic == FORCE_ARM_MAGIC)
        if action == 0:
            return self.ap.disarm(i, force=magic == FORCE_DISARM_MAGIC)
        return Outcome(Result.DENIED, f"ARM_DISARM param1 must be 0 or 1, not {action:g}")

    def _cmd_get_home(self, i: int, link: object, cmd: Command) -> Outcome:
        self._later(lambda: self.telemetry.pack("HOME_POSITION", i))
        return ACCEPTED

    def _cmd_request_message(self, i: int, link: object, cmd: Command) -> Outcome:
        msg_id = cmd.params[0]
        if not math.isfinite(msg_id):
            return Outcome(Result.DENIED, "REQUEST_MESSAGE id is not finite")
        msg_id = int(msg_id)
        k = STREAM_INDEX.get(msg_id)
        if k is not None:
            self._later(lambda: self.telemetry.pack(STREAMS[k].name, i))
        elif msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._later(lambda: self.telemetry.autopilot_version(i))
        else:
            return Outcome(Result.FAILED, f"message {msg_id} is not available")
        return ACCEPTED

    def _cmd_set_interval(self, i: int, link: object, cmd: Command) -> Outcome:
        msg_id, interval_us = cmd.params[:2]
        if not _finite(msg_id, interval_us) or interval_us < -1:
            return Outcome(Result.DENIED, f"bad message interval {interval_us:g} us")
        if interval_us == -1:
            interval = math.inf
        elif interval_us == 0:
            interval = None
        else:
            interval = interval_us * 1e-6
        msg_id = int(msg_id)
        if self.flavour == FLAVOUR_PX4 and msg_id in PX4_FIXED_INTERVAL_MESSAGES:
            return Outcome(Result.FAILED, f"PX4 has no configurable stream for {msg_id}")
        if not self.schedule.set_interval(link, i, msg_id, interval):
            if self.flavour == FLAVOUR_PX4:
                return Outcome(Result.FAILED, f"message {msg_id} is not streamed")
            if msg_id not in ARDUPILOT_SCHEDULABLE:
                return Outcome(Result.DENIED, f"No ap_message for mavlink id ({msg_id})")
            # ArduPilot would send it at that rate; the simulator has nothing to send.
            self.sink.note(i, "info", f"SET_MESSAGE_INTERVAL for message {msg_id}: accepted, "
                           "but the simulator does not send it", key=f"interval-{i}-{msg_id}")
        return ACCEPTED

    def _cmd_get_interval(self, i: int, link: object, cmd: Command) -> Outcome:
        msg_id = int(cmd.params[0]) if math.isfinite(cmd.params[0]) else -1
        interval = self.schedule.interval_of(link, i, msg_id, self.ap.t_s)
        # 0 = not available, -1 = disabled
        us = 0 if interval is None else -1 if math.isinf(interval) else round(interval * 1e6)
        reply = mavlink.MAVLink_message_interval_message(max(msg_id, 0), us)
        self._later(lambda: self.framers[i].message(reply))
        return ACCEPTED

    def _cmd_capabilities(self, i: int, link: object, cmd: Command) -> Outcome:
        self._later(lambda: self.telemetry.autopilot_version(i))
        return ACCEPTED

    def _cmd_reposition(self, i: int, link: object, cmd: Command) -> Outcome:
        if (self.flavour == FLAVOUR_PX4 and cmd.msg_type == "COMMAND_INT"
                and cmd.frame != FRAME_GLOBAL_INT):
            # PX4 takes a reposition only in MAV_FRAME_GLOBAL_INT (altitude AMSL); the real
            # one answered frame 6 (relative altitude) with result 9 and did not move.
            return Outcome(Result.UNSUPPORTED_MAV_FRAME,
                           f"DO_REPOSITION frame {cmd.frame} unsupported: PX4 takes only "
                           f"{FRAME_GLOBAL_INT} (GLOBAL_INT, altitude AMSL)")
        target = self._target(i, cmd)
        if isinstance(target, Outcome):
            return target
        pos, alt = target
        _speed, flags, radius, yaw = cmd.params
        change_mode = bool(int(flags) & MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) \
            if math.isfinite(flags) else False
        # ArduPlane: param3 > 0 is the loiter radius, a non-zero param4 loiters
        # counter-clockwise. PX4 reads param4 as a yaw, which a plane ignores.
        ccw = self.flavour != FLAVOUR_PX4 and math.isfinite(yaw) and yaw != 0
        return self.ap.reposition(i, pos, alt, radius if math.isfinite(radius) else math.nan,
                                  ccw=ccw, change_mode=change_mode)

    def _cmd_takeoff(self, i: int, link: object, cmd: Command) -> Outcome:
        alt = cmd.alt_m
        if not math.isfinite(alt):
            return self.ap.takeoff(i, math.nan)
        home = float(self.ap.home_alt_amsl_m[i])
        here = float(self.ap.state.alt_m[i])
        if cmd.msg_type == "COMMAND_INT":
            if cmd.frame in (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT):
                alt_rel = alt
            elif cmd.frame == FRAME_LOCAL_OFFSET_NED:
                alt_rel = here - alt
            else:
                alt_rel = alt - home
        elif self.flavour == FLAVOUR_PX4:
            alt_rel = alt - home  # PX4 reads param7 as AMSL
        else:
            alt_rel = here + alt  # ArduPilot: metres above the current position
        return self.ap.takeoff(i, alt_rel)

    def _cmd_mission_start(self, i: int, link: object, cmd: Command) -> Outcome:
        first, last = cmd.params[:2]
        if self.flavour != FLAVOUR_PX4:
            if first != 0 or last != 0:
                return Outcome(Result.DENIED, "MISSION_START first/last items not supported")
            return self.ap.start_mission(i)
        outcome = self.ap.start_mission(i)
        if outcome.ok and math.isfinite(first) and first > 0:
            return self.ap.set_mission_current(i, int(first))
        return outcome

    def _set_current(self, i: int, seq: float) -> Outcome:
        if not math.isfinite(seq):
            return Outcome(Result.DENIED, "mission item number is not finite")
        return self.ap.set_mission_current(i, int(seq))

    def _cmd_change_altitude(self, i: int, link: object, cmd: Command) -> Outcome:
        alt, frame = cmd.params[:2]
        if not _finite(alt, frame):
            return Outcome(Result.DENIED, "DO_CHANGE_ALTITUDE parameters are not finite")
        frame = int(frame)
        if frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            alt -= float(self.ap.home_alt_amsl_m[i])
        elif frame not in (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT):
            return Outcome(Result.DENIED, f"frame {frame} not supported")
        return self.ap.change_altitude(i, alt)

    def _cmd_set_home(self, i: int, link: object, cmd: Command) -> Outcome:
        if cmd.params[0] == 1:
            return self.ap.set_home(i)
        target = self._target(i, cmd)
        if isinstance(target, Outcome):
            return target
        pos, alt_rel = target
        alt_amsl = None if math.isnan(alt_rel) else alt_rel + float(self.ap.home_alt_amsl_m[i])
        return self.ap.set_home(i, pos, alt_amsl)

    def _cmd_fence_enable(self, i: int, link: object, cmd: Command) -> Outcome:
        value = cmd.params[0]
        if value == 2:
            return ACCEPTED  # "disable the floor only": there is no floor fence here
        if value not in (0, 1):
            return Outcome(Result.DENIED, f"DO_FENCE_ENABLE param1 {value:g} not 0/1/2")
        return self._set_param(i, link, "FENCE_ENABLE", value, reply=False)

    # --- parameters -------------------------------------------------------------------------

    def _param_value(self, i: int, name: str) -> mavlink.MAVLink_param_value_message:
        """PARAM_VALUE under `name`; an alias (an old name) is answered under that name with
        index 65535, as ArduPilot marks values that are not entries of its list."""
        p = self.params
        name = name.upper()
        index = 65535 if name in ALIASES else p.index_of(name)
        spec, value = p.spec(name), p.value(name, i)
        mav_type = spec.mav_type
        if self.flavour == FLAVOUR_PX4 and spec.integer:
            # PX4: every integer is an INT32 whose bytes fill the float field.
            mav_type, value = MAV_PARAM_TYPE_INT32, int_to_float_bytes(int(value))
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii"), value, mav_type, p.count, index)

    def _param_request_list(self, i: int, link: object, msg: mavlink.MAVLink_message,
                            wall_s: float) -> None:
        for name in self.params.names:
            self._reply(i, link, self._param_value(i, name))

    def _param_request_read(self, i: int, link: object, msg: mavlink.MAVLink_message,
                            wall_s: float) -> None:
        if msg.param_index >= 0:
            name = self.params.name_at(msg.param_index)
            what = f"index {msg.param_index}"
        else:
            name = _text(msg.param_id)
            what = repr(name)
            name = name if self.params.index_of(name) is not None else None
        if name is None:
            text = f"PARAM_REQUEST_READ: no parameter {what}"
            self.sink.note(i, "warning", text)
            self.statustext(i, Severity.WARNING, text, link)
            return
        self._reply(i, link, self._param_value(i, name))

    def _param_set(self, i: int, link: object, msg: mavlink.MAVLink_message,
                   wall_s: float) -> None:
        name, value = _text(msg.param_id), msg.param_value
        if self.flavour == FLAVOUR_PX4 and self.params.offers(name):
            spec = self.params.spec(name)
            wanted = MAV_PARAM_TYPE_INT32 if spec.integer else MAV_PARAM_TYPE_REAL32
            if msg.param_type != wanted:
                # As PX4: a PARAM_SET whose type is not the parameter's is ignored, no reply.
                self.sink.note(i, "warning", f"PARAM_SET {spec.name}: type {msg.param_type} "
                               f"is not the parameter's {wanted}, ignored (as PX4)")
                self.sink.record(i, "param", {"name": spec.name, "value": value, "ok": False,
                                              "reason": "param type mismatch"})
                return
            if spec.integer:
                value = float(float_bytes_to_int(value))  # byte-wise, as PX4 reads it
        self._set_param(i, link, name, value, reply=True)

    def _set_param(self, i: int, link: object, name: str, value: float,
                   reply: bool) -> Outcome:
        try:
            # From the wire only this flavour's names; the simulator's own calls (reply
            # False, e.g. DO_FENCE_ENABLE) may set a column the flavour does not list.
            spec = self.params.wire_spec(name) if reply else self.params.spec(name)
            self.params.set(i, spec.name, value)
        except ParamError as exc:
            self.sink.note(i, "warning", f"PARAM_SET {exc}")
            if reply:  # else the command's ACK carries the reason
                if self.params.index_of(name) is not None:
                    # The unchanged value tells the client that the set failed ...
                    self._reply(i, link, self._param_value(i, name))
                self.statustext(i, Severity.WARNING, str(exc), link)  # ... and this why
            self.sink.record(i, "param", {"name": name, "value": value, "ok": False,
                                          "reason": str(exc)})
            return Outcome(Result.DENIED, str(exc))
        vehicles = range(self.ap.n) if spec.scope == "sim" else (i,)
        for v in vehicles if self.params.offers(spec.name) else ():
            self.sink.broadcast(v, self.framers[v].message(self._param_value(v, spec.name)))
        if reply and name.upper() in ALIASES:  # the asker waits for the name it used
            self._reply(i, link, self._param_value(i, name))
        self.sink.record(i, "param", {"name": spec.name, "value": self.params.value(
            spec.name, i), "ok": True})
        return ACCEPTED

    def _request_data_stream(self, i: int, link: object, msg: mavlink.MAVLink_message,
                             wall_s: float) -> None:
        groups = DATA_STREAM_GROUPS.get(msg.req_stream_id)
        if groups is None:
            return  # RAW_SENSORS, RC_CHANNELS, ...: nothing of that kind is simulated
        rate = float(min(max(msg.req_message_rate, 0), 50)) if msg.start_stop else 0.0
        for group in groups:  # this link only, as ArduPilot sets this channel's rates
            self.schedule.set_group_rate(link, i, group, rate)

    # --- missions ---------------------------------------------------------------------------

    def _mission_ack(self, i: int, link: object, peer: tuple[int, int], result: int,
                     mission_type: int = 0) -> None:
        self._reply(i, link, mavlink.MAVLink_mission_ack_message(
            peer[0], peer[1], result, mission_type))

    def _mission_count(self, i: int, link: object, msg: mavlink.MAVLink_message,
                       wall_s: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type != 0:
            self.sink.note(i, "warning", f"mission type {mission_type} (fence/rally) upload "
                           "not supported")
            self._mission_ack(i, link, peer, missions.MISSION_UNSUPPORTED, mission_type)
            return
        upload = self.uploads.get(i)
        if upload is not None and upload.link is not link:
            self._mission_ack(i, link, peer, missions.MISSION_DENIED)
            self.sink.note(i, "warning", "mission upload refused: another upload is running")
            return
        if msg.count > missions.MAX_ITEMS:
            self._mission_ack(i, link, peer, missions.MISSION_NO_SPACE)
            self.sink.note(i, "warning", f"mission of {msg.count} items refused: at most "
                           f"{missions.MAX_ITEMS}")
            return
        if msg.count == 0:
            self.uploads.pop(i, None)
            self.ap.set_mission(i, [])
            self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED)
            return
        self.uploads[i] = missions.Upload(link, peer, msg.count, wall_s)
        self._request_item(i, self.uploads[i])

    def _request_item(self, i: int, upload: missions.Upload) -> None:
        self._reply(i, upload.link, mavlink.MAVLink_mission_request_int_message(
            upload.peer[0], upload.peer[1], upload.next_seq, 0))

    def _mission_item(self, i: int, link: object, msg: mavlink.MAVLink_message,
                      wall_s: float) -> None:
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.current in (2, 3):
            self._guided_item(i, link, msg, is_int, peer)
            return
        upload = self.uploads.get(i)
        if upload is None or upload.link is not link:
            self.sink.note(i, "warning", f"mission item {msg.seq} without an upload in "
                           "progress ignored", key=f"stray-item-{i}")
            return
        if msg.seq != upload.next_seq:
            self._request_item(i, upload)  # duplicate or out of order: ask again
            return
        check = missions.parse_item(
            msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue,
            (msg.param1, msg.param2, msg.param3, msg.param4), msg.x, msg.y, msg.z, is_int,
            self.geo, float(self.ap.home_alt_amsl_m[i]), upload.count)
        if check.item is None:
            del self.uploads[i]
            self._mission_ack(i, link, peer, check.result)
            self.sink.note(i, "warning", f"mission upload rejected: {check.reason}")
            self.statustext(i, Severity.WARNING, f"Mission: {check.reason}", link)
            return
        upload.items.append(check.item)
        upload.last_wall_s = wall_s
        upload.retries = 0
        if upload.next_seq < upload.count:
            self._request_item(i, upload)
            return
        del self.uploads[i]
        self.ap.set_mission(i, upload.items)
        self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED)
        self.sink.record(i, "mission", {"count": upload.count})

    def _guided_item(self, i: int, link: object, msg: mavlink.MAVLink_message, is_int: bool,
                     peer: tuple[int, int]) -> None:
        lat, lon = (msg.x * 1e-7, msg.y * 1e-7) if is_int else (msg.x, msg.y)
        cmd = Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4), lat, lon,
                      msg.z, msg.frame, peer, msg.get_type())
        target = self._target(i, cmd)
        if isinstance(target, Outcome):
            outcome = target
        elif msg.current == 3:  # ArduPilot: altitude change only
            outcome = self.ap.change_altitude(i, target[1])
        else:
            outcome = self.ap.guided_goto(i, *target)
        result = {Result.ACCEPTED: missions.MISSION_ACCEPTED,
                  Result.DENIED: missions.MISSION_DENIED}.get(outcome.result,
                                                             missions.MISSION_ERROR)
        self._mission_ack(i, link, peer, result)
        if not outcome.ok:
            self.sink.note(i, "warning", f"guided goto refused: {outcome.reason}")
            self.statustext(i, Severity.WARNING, outcome.reason, link)
        self.sink.record(i, "command", {"msg": msg.get_type(), "command": msg.command,
                                        "name": "GUIDED_GOTO", "params": [lat, lon, msg.z],
                                        "frame": msg.frame, "from": list(peer),
                                        "result": int(outcome.result),
                                        "result_name": outcome.result.name,
                                        "reason": outcome.reason})

    def _mission_request_list(self, i: int, link: object, msg: mavlink.MAVLink_message,
                              wall_s: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        count = len(self.ap.mission_for_download(i)) if mission_type == 0 else 0
        self._reply(i, link, mavlink.MAVLink_mission_count_message(
            peer[0], peer[1], count, mission_type))

    def _mission_request(self, i: int, link: object, msg: mavlink.MAVLink_message,
                         wall_s: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        items = self.ap.mission_for_download(i) if getattr(msg, "mission_type", 0) == 0 else []
        if not 0 <= msg.seq < len(items):
            self._mission_ack(i, link, peer, missions.MISSION_INVALID_SEQUENCE,
                              getattr(msg, "mission_type", 0))
            self.sink.note(i, "warning", f"request for mission item {msg.seq} of "
                           f"{len(items)}")
            return
        it = items[msg.seq]
        current = 1 if (msg.seq == self.ap.mission_seq[i]) else 0
        if msg.get_type() == "MISSION_REQUEST_INT":
            reply = mavlink.MAVLink_mission_item_int_message(
                peer[0], peer[1], it.seq, it.frame, it.command, current, it.autocontinue,
                it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, 0)
        else:
            reply = mavlink.MAVLink_mission_item_message(
                peer[0], peer[1], it.seq, it.frame, it.command, current, it.autocontinue,
                it.param1, it.param2, it.param3, it.param4, it.x * 1e-7, it.y * 1e-7, it.z, 0)
        self._reply(i, link, reply)

    def _mission_clear_all(self, i: int, link: object, msg: mavlink.MAVLink_message,
                           wall_s: float) -> None:
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if mission_type == 0:
            self.uploads.pop(i, None)
            self.ap.set_mission(i, [])
        self._mission_ack(i, link, peer, missions.MISSION_ACCEPTED, mission_type)

    def _mission_set_current(self, i: int, link: object, msg: mavlink.MAVLink_message,
                             wall_s: float) -> None:
        outcome = self.ap.set_mission_current(i, msg.seq)
        if not outcome.ok:
            self.sink.note(i, "warning", f"MISSION_SET_CURRENT: {outcome.reason}")
            self.statustext(i, Severity.WARNING, outcome.reason, link)
        self.sink.send(link, self.telemetry.pack("MISSION_CURRENT", i))

    def poll_uploads(self, wall_s: float) -> None:
        """Re-request items a client has not sent yet; give up after a few tries."""
        for i, upload in list(self.uploads.items()):
            if wall_s - upload.last_wall_s < missions.UPLOAD_RETRY_WALL_S:
                continue
            if upload.retries >= missions.UPLOAD_MAX_RETRIES:
                del self.uploads[i]
                self.sink.note(i, "warning", f"mission upload timed out waiting for item "
                               f"{upload.next_seq} of {upload.count}")
                continue
            upload.retries += 1
            upload.last_wall_s = wall_s
            self._request_item(i, upload)

    def drop_link(self, link: object) -> None:
        for i, upload in list(self.uploads.items()):
            if upload.link is link:
                del self.uploads[i]

    # --- other messages ---------------------------------------------------------------------

    def _position_target_global(self, i: int, link: object, msg: mavlink.MAVLink_message,
                                wall_s: float) -> None:
        # ArduPlane in GUIDED takes only the altitude of this message.
        if self.ap.mode[i] != Mode.GUIDED or msg.type_mask & 0x4:
            return
        frame = msg.coordinate_frame
        if frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            alt = msg.alt - float(self.ap.home_alt_amsl_m[i])
        elif frame in (FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = msg.alt
        else:
            return
        outcome = self.ap.change_altitude(i, alt)
        if not outcome.ok:
            self.sink.note(i, "warning", f"SET_POSITION_TARGET_GLOBAL_INT: {outcome.reason}")

    def _ftp(self, i: int, link: object, msg: mavlink.MAVLink_message, wall_s: float) -> None:
        """Refuse MAVFTP at once, so MAVProxy / QGC fall back to the parameter protocol."""
        payload = list(msg.payload)
        seq = payload[0] | (payload[1] << 8)
        session, opcode = payload[2], payload[3]
        reply = [0] * 251
        reply_seq = (seq + 1) & 0xFFFF
        reply[0], reply[1], reply[2] = reply_seq & 0xFF, reply_seq >> 8, session
        reply[5] = opcode
        if opcode in (1, 2):  # TerminateSession / ResetSessions: nothing open, so fine
            reply[3] = FTP_OPCODE_ACK
        else:
            reply[3], reply[4] = FTP_OPCODE_NAK, 1
            reply[12] = (FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_PATH_OPS
                         else FTP_ERR_INVALID_SESSION if opcode in _FTP_SESSION_OPS
                         else FTP_ERR_UNKNOWN_COMMAND)
        self._reply(i, link, mavlink.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), reply))
        self.sink.note(i, "info", "MAVFTP is not supported: refused", key=f"ftp-{id(link)}")
