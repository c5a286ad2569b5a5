"""tests.recordings reads the real-autopilot recordings as they are."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.recordings import (
    TRACES_ENV,
    RecordedFrame,
    mavlink_header,
    recorded_frames,
    trace_path,
)

HEARTBEAT = 0


def decode(frame: RecordedFrame) -> Any:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = [m for m in parser.parse_buffer(frame.data) or [] if m.get_type() != "BAD_DATA"]
    assert len(msgs) == 1, frame.data.hex()
    return msgs[0]


def heartbeats(frames: list[RecordedFrame], outgoing: bool) -> list[Any]:
    return [decode(f) for f in frames
            if f.outgoing == outgoing and mavlink_header(f.data)[2] == HEARTBEAT]


def test_arduplane_companion_log_has_both_directions() -> None:
    frames = list(recorded_frames(trace_path("arduplane-4.7-sitl", "companion-serial0.mcap")))
    assert all(mavlink_header(f.data) is not None for f in frames)
    times = [f.log_time_ns for f in frames]
    assert times == sorted(times)
    incoming = heartbeats(frames, outgoing=False)
    assert incoming and {(m.autopilot, m.type) for m in incoming} == {
        (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, mavlink.MAV_TYPE_FIXED_WING)}
    assert incoming[0].custom_mode == 16  # ArduPlane INITIALISING at boot
    outgoing = [decode(f) for f in frames if f.outgoing]
    kinds = Counter(m.get_type() for m in outgoing)
    assert kinds["HEARTBEAT"] > 0 and kinds["COMMAND_INT"] > 0
    assert all(m.get_srcComponent() == 191 for m in outgoing)


def test_arduplane_observer_tlog() -> None:
    frames = list(recorded_frames(trace_path("arduplane-4.7-sitl", "observer-serial1.tlog")))
    assert len(frames) > 1000 and not any(f.outgoing for f in frames)
    times = [f.log_time_ns for f in frames]
    assert times == sorted(times) and times[0] > 1.7e18  # Unix time, in ns
    first = decode(frames[0])
    assert first.get_type() == "HEARTBEAT" and first.autopilot == 3


def test_px4_heartbeats_are_px4_fixed_wing() -> None:
    path = trace_path("px4-sih-airplane", "companion-global-int-frames.mcap")
    frames = list(recorded_frames(path))
    incoming = heartbeats(frames, outgoing=False)
    assert {(m.get_srcSystem(), m.autopilot, m.type) for m in incoming} == {
        (8, mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_TYPE_FIXED_WING)}
    assert heartbeats(frames, outgoing=True)


def test_missing_recordings_skip(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(TRACES_ENV, str(tmp_path))
    with pytest.raises(pytest.skip.Exception, match=TRACES_ENV):
        trace_path("nowhere.mcap")
    (tmp_path / "here.tlog").write_bytes(b"")
    assert trace_path("here.tlog") == tmp_path / "here.tlog"
    assert list(recorded_frames(tmp_path / "here.tlog")) == []
