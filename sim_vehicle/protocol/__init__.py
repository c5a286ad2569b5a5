"""What each incoming MAVLink message does to a simulated vehicle, and what it answers.

Transport-free: `Protocol.handle` gets a decoded pymavlink message and the link it came on and
replies through a `Sink` (the server). Every COMMAND_LONG / COMMAND_INT / SET_MODE gets a
COMMAND_ACK; commands the simulator does not implement get MAV_RESULT_UNSUPPORTED; refused
ones get the result ArduPlane gives (DENIED for bad arguments or targets outside the fence,
FAILED for "not now") plus a STATUSTEXT saying why.

One class, `Protocol`, assembled from one module per concern sharing `base.ProtocolBase`:
`commands` (COMMAND_LONG / COMMAND_INT / SET_MODE), `parameters`, `mission_transfer` (with
`fence_transfer` for MISSION_TYPE_FENCE),
`messages` (heartbeats, time, stream requests, MAVFTP).
"""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import Mode

from ..autopilot import Autopilot, Outcome
from ..telemetry import StreamSchedule, TelemetryEncoder
from ..wire import Framer
from .base import Command, ProtocolBase, Sink, command_name, float_bytes_to_int, int_to_float_bytes
from .commands import CommandsMixin
from .messages import MessagesMixin
from .mission_transfer import MissionTransferMixin
from .parameters import ParametersMixin


class Protocol(CommandsMixin, ParametersMixin, MissionTransferMixin, MessagesMixin, ProtocolBase):
    """Message handling for all vehicles of a simulator process."""

    def __init__(self, autopilot: Autopilot, schedule: StreamSchedule,
                 telemetry: TelemetryEncoder, framers: list[Framer], sink: Sink,
                 flavour: str, sysids: list[int]) -> None:
        super().__init__(autopilot, schedule, telemetry, framers, sink, flavour, sysids)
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
            mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: self._cmd_reboot,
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


__all__ = ["Command", "Protocol", "Sink", "command_name", "float_bytes_to_int",
           "int_to_float_bytes"]
