"""COMMAND_LONG, COMMAND_INT and SET_MODE: each command, its COMMAND_ACK and why a refusal
was refused."""

from __future__ import annotations

import math
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import (
    FLAG_CUSTOM_MODE_ENABLED,
    FLAVOUR_PX4,
    Mode,
    decode_ardupilot,
    decode_px4,
    decode_px4_custom,
)

from ..autopilot import ACCEPTED, Outcome, Result, Severity
from ..telemetry import STREAM_INDEX, STREAMS
from .base import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    FRAME_LOCAL_OFFSET_NED,
    INT32_MAX,
    Command,
    ProtocolBase,
    command_name,
    finite,
)

FORCE_ARM_MAGIC = 2989
FORCE_DISARM_MAGIC = 21196
MAV_DO_REPOSITION_FLAGS_CHANGE_MODE = 1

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


class CommandsMixin(ProtocolBase):
    """The command handlers (`Protocol._commands`)."""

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
        self._reboot_after = False
        before = self._mode_and_arming(i)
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
        self._heartbeat_if_changed(i, before)
        self.sink.record(i, "command", {
            "msg": cmd.msg_type, "command": cmd.command, "name": command_name(cmd.command),
            "params": [*cmd.params, cmd.lat_deg, cmd.lon_deg, cmd.alt_m], "frame": cmd.frame,
            "from": list(cmd.source), "result": int(outcome.result),
            "result_name": outcome.result.name, "reason": outcome.reason})
        if self._reboot_after:  # last: the ACK and the record go first
            self.sink.reboot(i)

    def _cmd_reboot(self, i: int, link: object, cmd: Command) -> Outcome:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN for the autopilot (param1). ArduPilot
        (GCS_MAVLINK::handle_preflight_reboot): FAILED while armed, UNSUPPORTED but for 1
        (reboot) and 3 (reboot into the bootloader), else ACCEPTED and a restart. PX4
        (Commander): 0 is ACCEPTED and does nothing, 1 and 3 restart it when disarmed,
        anything else is DENIED (shutdown, 2, needs power control a simulator has not).
        3 restarts as 1 does, as SITL does: a board would wait in its bootloader."""
        action = cmd.params[0]
        armed = bool(self.ap.armed[i])
        if self.flavour == FLAVOUR_PX4:
            action = int(action)  # PX4 takes param1 as an int (NaN raises: DENIED)
            if action == 0:
                return ACCEPTED
            if action not in (1, 3) or armed:
                return Outcome(Result.DENIED, "reboot: vehicle is armed" if armed
                               else f"reboot: param1 {action:g} is not supported")
        else:
            if armed:
                return Outcome(Result.FAILED, "reboot refused: vehicle is armed")
            if action not in (1, 3):
                return Outcome(Result.UNSUPPORTED, f"reboot: param1 {action:g}")
        self._reboot_after = True
        return ACCEPTED

    def _mode_and_arming(self, i: int) -> tuple[int, bool]:
        return int(self.ap.mode[i]), bool(self.ap.armed[i])

    def _heartbeat_if_changed(self, i: int, before: tuple[int, bool]) -> None:
        """ArduPilot sends a HEARTBEAT on every link at once when a command changes the mode
        or arms (recorded: right after the ACK, off the 1 Hz beat); PX4 waits for its beat."""
        if self.flavour != FLAVOUR_PX4 and self._mode_and_arming(i) != before:
            self.sink.broadcast(i, self.telemetry.pack("HEARTBEAT", i))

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
        if not finite(base, custom):
            return Outcome(Result.DENIED, "DO_SET_MODE parameters are not finite")
        if not int(base) & FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(Result.UNSUPPORTED, "DO_SET_MODE needs MAV_MODE_FLAG_CUSTOM_MODE")
        mode, why = self._mode_from(custom, sub if math.isfinite(sub) else 0)
        if mode is None:
            return Outcome(Result.FAILED, why)
        return self.ap.set_mode(i, mode)

    def _set_mode_msg(self, i: int, link: object, msg: mavlink.MAVLink_message,
                      wall_s: float) -> None:
        before = self._mode_and_arming(i)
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
        self._heartbeat_if_changed(i, before)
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
        if not self.telemetry.available("HOME_POSITION", i):
            return Outcome(Result.FAILED, "home is not set yet (no GPS fix)")  # as ArduPilot
        self._later(lambda: self.telemetry.pack("HOME_POSITION", i))
        return ACCEPTED

    def _cmd_request_message(self, i: int, link: object, cmd: Command) -> Outcome:
        msg_id = cmd.params[0]
        if not math.isfinite(msg_id):
            return Outcome(Result.DENIED, "REQUEST_MESSAGE id is not finite")
        msg_id = int(msg_id)
        k = STREAM_INDEX.get(msg_id)
        if k is not None and STREAMS[k].requestable:
            # As ArduPilot: accepted, and sent only if there is something to say (no
            # HOME_POSITION before the GPS fix).
            if self.telemetry.available(STREAMS[k].name, i):
                self._later(lambda: self.telemetry.pack(STREAMS[k].name, i))
        elif msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._later(lambda: self.telemetry.autopilot_version(i))
        elif msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN and self.flavour != FLAVOUR_PX4:
            # ArduPilot queues it like any message it knows: sent once the origin exists.
            frame = self.telemetry.gps_global_origin(i)
            if frame:
                self._later(lambda: frame)
        else:
            return Outcome(Result.FAILED, f"message {msg_id} is not available")
        return ACCEPTED

    def _cmd_set_interval(self, i: int, link: object, cmd: Command) -> Outcome:
        msg_id, interval_us = cmd.params[:2]
        if not finite(msg_id, interval_us) or interval_us < -1:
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
        if self.flavour != FLAVOUR_PX4 and msg_id not in ARDUPILOT_SCHEDULABLE:
            return Outcome(Result.DENIED, f"No ap_message for mavlink id ({msg_id})")
        k = STREAM_INDEX.get(msg_id)
        if k is not None and not STREAMS[k].configurable:
            return Outcome(Result.DENIED, f"{STREAMS[k].name} has a fixed rate here")
        if not self.schedule.set_interval(link, i, msg_id, interval):
            if self.flavour == FLAVOUR_PX4:
                return Outcome(Result.FAILED, f"message {msg_id} is not streamed")
            # ArduPilot would send it at that rate; the simulator has nothing to send.
            self.sink.note(i, "info", f"SET_MESSAGE_INTERVAL for message {msg_id}: accepted, "
                           "but the simulator does not send it", key=f"interval-{i}-{msg_id}")
        return ACCEPTED

    def _cmd_get_interval(self, i: int, link: object, cmd: Command) -> Outcome:
        msg_id = int(cmd.params[0]) if math.isfinite(cmd.params[0]) else -1
        if not 0 <= msg_id < 2**24:  # MAVLink 2 message ids are 24 bits
            return Outcome(Result.DENIED, f"message id {cmd.params[0]:g} does not exist")
        interval = self.schedule.interval_of(link, i, msg_id, self.ap.t_s)
        # 0 = not available, -1 = disabled. ArduPilot (handle_command_get_message_interval):
        # an id it cannot schedule is not available and FAILED; one it can schedule but is
        # not sending (here: none the simulator sends) is disabled. PX4: 0 for any stream it
        # does not have, ACCEPTED.
        result = ACCEPTED
        if interval is None and self.flavour != FLAVOUR_PX4:
            if msg_id in ARDUPILOT_SCHEDULABLE:
                interval = math.inf
            else:
                result = Outcome(Result.FAILED, f"no ap_message for mavlink id ({msg_id})")
        us = 0 if interval is None else -1 if math.isinf(interval) else round(interval * 1e6)
        # Sent from within the handler, so before the ACK, as ArduPilot's
        # handle_command_get_message_interval and PX4's get_message_interval do; the field
        # is 16 bits, which both autopilots' C cuts an id to.
        self._reply(i, link, mavlink.MAVLink_message_interval_message(msg_id & 0xFFFF, us))
        return result

    def _cmd_capabilities(self, i: int, link: object, cmd: Command) -> Outcome:
        self._later(lambda: self.telemetry.autopilot_version(i))
        return ACCEPTED

    def _cmd_reposition(self, i: int, link: object, cmd: Command) -> Outcome:
        if (self.flavour == FLAVOUR_PX4 and cmd.msg_type == "COMMAND_INT"
                and cmd.frame not in (FRAME_GLOBAL, FRAME_GLOBAL_INT)):
            # PX4 takes a reposition only with its altitude AMSL: the real one answered
            # frame 6 (relative altitude) with result 9 and did not move, and flew frame 5;
            # frame 0 (GLOBAL) is what MAVSDK's goto_location sends it.
            return Outcome(Result.UNSUPPORTED_MAV_FRAME,
                           f"DO_REPOSITION frame {cmd.frame} unsupported: PX4 takes only "
                           f"{FRAME_GLOBAL} or {FRAME_GLOBAL_INT} (altitude AMSL)")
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
            # ArduPlane: MISSION_START is a switch to AUTO, so in AUTO it changes nothing and
            # a mission part-flown resumes (MAVSDK's start_mission sends it after the mode).
            return self.ap.set_mode(i, Mode.AUTO, "mission start")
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
        if not finite(alt, frame):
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
        stored = self.params.value("FENCE_ENABLE", i)
        outcome = self._set_param(i, link, "FENCE_ENABLE", value, reply=False)
        if outcome.ok:  # for this boot only: a reboot brings back the stored value
            self.ap.unsaved[i].setdefault("FENCE_ENABLE", stored)
        return outcome
