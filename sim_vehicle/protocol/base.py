"""What every part of the message handling shares: the `Sink` it answers through, one
shape for COMMAND_LONG and COMMAND_INT, MAV_FRAME numbers, and replying, STATUSTEXT and
location decoding."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol as TypingProtocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from swarm_shared.geo import GeoOrigin

from .. import missions
from ..autopilot import Autopilot, Outcome, Result
from ..missions import (
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
)
from ..params import ParamTable
from ..telemetry import StreamSchedule, TelemetryEncoder
from ..wire import Framer, statustext_chunks

INT32_MAX = 2**31 - 1

# MAV_FRAME numbering: the global frames are missions.py's, one definition for the package.
FRAME_LOCAL_OFFSET_NED = 7


class Sink(TypingProtocol):
    """What the protocol needs from the transport."""

    def send(self, link: object, frame: bytes) -> None: ...
    def broadcast(self, vehicle: int, frame: bytes) -> None: ...
    def note(self, vehicle: int, level: str, text: str, key: str | None = None) -> None: ...
    def record(self, vehicle: int, kind: str, data: dict) -> None: ...
    def timesync_reply(self, link: object, ts1_ns: int) -> None: ...
    def reboot(self, vehicle: int) -> None: ...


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


def text_of(value: object) -> str:
    if isinstance(value, bytes | bytearray):
        value = value.decode("ascii", "replace")
    return str(value).split("\x00", 1)[0].strip()


def int_to_float_bytes(value: int) -> float:
    """An int32's bytes read as a float32: PX4's byte-wise parameter encoding."""
    return struct.unpack("<f", struct.pack("<i", value))[0]


def float_bytes_to_int(value: float) -> int:
    """The int32 whose bytes a byte-wise encoded float carries."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class ProtocolBase:
    """The state and helpers the message handlers share."""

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
        self.fence_uploads: dict[int, missions.Upload] = {}  # MISSION_TYPE_FENCE
        self._statustext_id = 0
        self._after_ack: list[Callable[[], bytes]] = []
        self._reboot_after = False  # set by a reboot command: the sink restarts the vehicle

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
