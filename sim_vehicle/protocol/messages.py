"""The other messages: HEARTBEAT (the GCS failsafe), TIMESYNC, REQUEST_DATA_STREAM,
SET_POSITION_TARGET_GLOBAL_INT and MAVFTP (refused)."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mavlink_vocab.modes import FLAVOUR_PX4, Mode

from ..autopilot import Event
from ..telemetry import DATA_STREAM_GROUPS
from .base import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    ProtocolBase,
)

FTP_OPCODE_ACK = 128
FTP_OPCODE_NAK = 129
FTP_ERR_INVALID_SESSION = 4
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10
_FTP_PATH_OPS = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14})
_FTP_SESSION_OPS = frozenset({5, 7, 15})


class MessagesMixin(ProtocolBase):
    """Handlers of the messages that are neither commands, parameters nor missions, and
    what the autopilot's events say on the wire."""

    def publish(self, event: Event) -> None:
        """An autopilot event to every link of its vehicle: STATUSTEXT if it is worth one,
        MISSION_ITEM_REACHED for a mission item (or, on ArduPlane, a GUIDED target), home
        and origin when ArduPlane's home is set."""
        i = event.vehicle
        if event.statustext:
            self.statustext(i, int(event.severity), event.text)
        seq = event.data["seq"] if event.kind == "mission_item_reached" else \
            event.data.get("mission_item_reached")
        if seq is not None:
            self.sink.broadcast(i, self.framers[i].message(
                mavlink.MAVLink_mission_item_reached_message(seq)))
        if event.kind in ("home", "armed") and self.flavour != FLAVOUR_PX4:
            frames = self.telemetry.home_changed(i)  # home and EKF origin, every link
            if frames:
                self.sink.broadcast(i, frames)
        if event.kind == "stats" and self.flavour != FLAVOUR_PX4:
            # As ArduPilot saving a parameter: its new value to every link, unasked.
            for name in ("STAT_FLTTIME", "STAT_RUNTIME"):
                self.sink.broadcast(i, self.framers[i].message(self._param_value(i, name)))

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
        if msg.tc1 == 0:  # a request: answer with the vehicle's boot clock in ns
            self._reply(i, link, mavlink.MAVLink_timesync_message(
                self.ap.boot_ns(i), msg.ts1))
        else:  # an answer to one of ours: how far behind this client is (pacing)
            self.sink.timesync_reply(link, msg.ts1)
    def _request_data_stream(self, i: int, link: object, msg: mavlink.MAVLink_message,
                             wall_s: float) -> None:
        groups = DATA_STREAM_GROUPS.get(msg.req_stream_id)
        if groups is None:
            return  # RAW_SENSORS, RC_CHANNELS, ...: nothing of that kind is simulated
        rate = float(min(max(msg.req_message_rate, 0), 50)) if msg.start_stop else 0.0
        for group in groups:  # this link only, as ArduPilot sets this channel's rates
            self.schedule.set_group_rate(link, i, group, rate)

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
