"""`cap-replay serve RUN_DIR [--speed X] [--foxglove [HOST:]PORT] [--once]`: a finished run
played into the same Foxglove WebSocket server the live swarm uses.

It plays the run's merged file (RUN_DIR/run.mcap, made by `merge` first if missing): every
JSON topic (positions, decisions, hellos, pheromone grids, the simulator's truth, links,
coverage, metrics) at X times the vehicle clock, in log_time order, again and again until
stopped (`--once`: one pass). Raw MAVLink is not served.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from .adapters.foxglove_live import LiveView


def _merged(run_dir: Path) -> Path:
    path = run_dir / "run.mcap"
    if not path.exists():
        from .merge import merge_run

        merge_run(run_dir, path)
    return path


def run_channels(run_dir: Path) -> list[tuple[str, str, dict[str, Any] | None]]:
    """Every JSON topic of the run's merged file (made if need be), (topic, schema name,
    schema): for the LiveView to advertise before its server starts, so a client sees the
    whole run's topics at once and subscribes before playback reaches them (and none is
    made while it is connected: adapters/foxglove_live.py)."""
    with open(_merged(run_dir), "rb") as f:
        summary = make_reader(f).get_summary()
    out: list[tuple[str, str, dict[str, Any] | None]] = []
    if summary is not None:
        for ch in summary.channels.values():
            sch = summary.schemas.get(ch.schema_id)
            if ch.message_encoding == "json" and sch is not None:
                out.append((ch.topic, sch.name, json.loads(sch.data) if sch.data else None))
    return out


def serve_run(run_dir: Path, view: LiveView, speed: float, stop: threading.Event,
              once: bool = False) -> dict[str, Any]:
    """Play the run into `view` (made with `run_channels`) until `stop` (or after one pass
    with `once`)."""
    if not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    path = _merged(run_dir)
    passes = sent = 0
    while not stop.is_set():
        with open(path, "rb") as f:
            reader = make_reader(f)
            first: int | None = None
            wall0 = time.monotonic()
            for schema, channel, msg in reader.iter_messages():
                if stop.is_set():
                    break
                if channel.message_encoding != "json" or schema is None:
                    continue
                first = msg.log_time if first is None else first
                due = wall0 + (msg.log_time - first) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
                view.publish(channel.topic, schema.name, msg.data, msg.log_time,
                             json.loads(schema.data) if schema.data else None)
                sent += 1
        passes += 1
        if once:
            break
    return {"passes": passes, "messages": sent, "port": view.port, "file": str(path)}
