"""`cap-replay tlog RUN_DIR --uav K`: a UAV's MAVLink traffic as a telemetry log (.tlog),
the format ground stations (MAVProxy, Mission Planner, QGroundControl) record and
pymavlink's tools (mavlogdump, mavflighttime, mavtogpx, MAVExplorer) read.

A tlog is a sequence of (8-byte big-endian UTC microseconds, one MAVLink frame). The frames
are `/uavK/mavlink` as the companion logged them, both directions, in the order it saw
them (from a restarted companion's files too, in turn); each is stamped with its log_time
on the UTC time base (swarm_shared/timebase.py; older files by their recorded start).
"""

from __future__ import annotations

import struct
from pathlib import Path

from . import replay

_STAMP = struct.Struct(">Q")


def export_tlog(run_dir: Path, uav_id: int, out_path: Path) -> dict[str, int | str]:
    """Write UAV `uav_id`'s frames to `out_path`; returns counts and the time span."""
    files = replay.uav_files(run_dir)
    if uav_id not in files:
        raise FileNotFoundError(f"{run_dir}: no log of UAV {uav_id} "
                                f"(UAVs logged: {', '.join(map(str, sorted(files)))})")
    topic = f"/uav{uav_id}/mavlink"
    frames = 0
    first_us = last_us = None
    with open(out_path, "wb") as out:
        for path in files[uav_id]:
            utc = replay.utc_of(path)
            for t, log_time, data in replay._messages(path, log_time_order=False):
                if t != topic:
                    continue
                us = utc(log_time) // 1000
                out.write(_STAMP.pack(us))
                out.write(data)
                frames += 1
                first_us = us if first_us is None else first_us
                last_us = us
    if frames == 0:
        raise FileNotFoundError(f"{run_dir}: UAV {uav_id}'s log has no {topic} frames")
    return {"frames": frames, "path": str(out_path), "first_utc_us": first_us or 0,
            "last_utc_us": last_us or 0}
