"""Recordings of real autopilots for tests: where they are, and their MAVLink frames.

The traces directory is `$CAP_TRACES_DIR`, else `<repo root>/../shared/traces`; a test that
asks for a recording that is not there is skipped, not failed. Frames come one per item, in
the order they were recorded: from a companion's MCAP log (topics `/uav*/mavlink`, one raw
frame per message, outgoing when the source component is the companion's, 191) or from a
pymavlink telemetry log (.tlog: an 8-byte big-endian microsecond Unix timestamp before each
frame, all of them incoming).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path

import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
TRACES_ENV = "CAP_TRACES_DIR"
COMPANION_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
MAVLINK_TOPICS = "/uav*/mavlink"

_V1, _V2 = 0xFE, 0xFD
_SIGNED = 0x01  # MAVLink 2 incompat flag: a 13-byte signature follows the checksum


def traces_dir() -> Path:
    env = os.environ.get(TRACES_ENV)
    return Path(env) if env else ROOT.parent / "shared" / "traces"


def trace_path(*parts: str) -> Path:
    """A file or directory under the traces directory; skips the test when it is absent."""
    path = traces_dir().joinpath(*parts)
    if not path.exists():
        pytest.skip(f"recording {path} is not here (set {TRACES_ENV} to the traces directory)")
    return path


@dataclass(frozen=True)
class RecordedFrame:
    log_time_ns: int
    data: bytes
    outgoing: bool


def mavlink_header(data: bytes) -> tuple[int, int, int] | None:
    """(system id, component id, message id) of a raw MAVLink 1 or 2 frame, None if not one."""
    if len(data) >= 10 and data[0] == _V2:
        return data[5], data[6], data[7] | data[8] << 8 | data[9] << 16
    if len(data) >= 6 and data[0] == _V1:
        return data[3], data[4], data[5]
    return None


def _frame_length(buf: bytes, at: int) -> int:
    if buf[at] == _V2:
        return 12 + buf[at + 1] + (13 if buf[at + 2] & _SIGNED else 0)
    if buf[at] == _V1:
        return 8 + buf[at + 1]
    raise ValueError(f"no MAVLink frame at byte {at}")


def _tlog_frames(path: Path) -> Iterator[RecordedFrame]:
    buf = path.read_bytes()
    at = 0
    while at + 8 < len(buf):
        (t_us,) = struct.unpack_from(">Q", buf, at)
        n = _frame_length(buf, at + 8)
        if at + 8 + n > len(buf):
            return  # a frame cut short by the end of the recording
        yield RecordedFrame(t_us * 1000, buf[at + 8:at + 8 + n], False)
        at += 8 + n


def _mcap_frames(path: Path) -> Iterator[RecordedFrame]:
    with path.open("rb") as f:
        # File order is the order the companion read and wrote the frames; many share a log time.
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if not fnmatchcase(channel.topic, MAVLINK_TOPICS):
                continue
            head = mavlink_header(message.data)
            yield RecordedFrame(message.log_time, bytes(message.data),
                                head is not None and head[1] == COMPANION_COMPONENT)


def recorded_frames(path: Path) -> Iterator[RecordedFrame]:
    """The MAVLink frames of a .mcap or .tlog recording, in recorded order."""
    path = Path(path)
    if path.suffix == ".mcap":
        return _mcap_frames(path)
    if path.suffix == ".tlog":
        return _tlog_frames(path)
    raise ValueError(f"{path}: not a .mcap or .tlog recording")
