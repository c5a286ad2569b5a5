"""`cap-replay merge RUN_DIR -o run.mcap`: one file per run, for Foxglove.

Copies every message of every UAV's files and of the simulator's `sim.mcap` (topics and
schemas as they were; log_time on the UTC time base, older files converted by their
recorded start), and adds swarm-level topics computed from the companions' logged
positions, every `swarm.metric_period_s` of mission time:

  /swarm/links     foxglove.GeoJSON    a line between every two UAVs within Tx
  /swarm/uavs      foxglove.GeoJSON    every UAV's position, labelled
  /swarm/coverage  foxglove.Grid       cell entry counts of the whole swarm (union), ENU
  /swarm/metrics   cap.SwarmMetrics    coverage, NCC, ANC, decisions so far

The ENU grids (`/uavK/pheromone`, `/swarm/coverage`) are in frame `enu`, whose origin is
the map's south-west corner (`geo.origin`). docs/foxglove-layout.json shows the map with
every UAV and the links, the swarm's coverage and a UAV's pheromone grid, and the metrics.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from swarm_shared import timebase
from swarm_shared.mcap_log import McapLog, grid_entry

from . import replay
from .core import connectivity, metrics
from .live_config import resolved_yaml

GEOJSON_SCHEMA = {"title": "foxglove.GeoJSON", "type": "object",
                  "description": "GeoJSON data for annotating maps",
                  "properties": {"geojson": {"type": "string",
                                             "description": "GeoJSON data encoded as a UTF-8 "
                                             "string"}}}
METRICS_SCHEMA = {"title": "cap.SwarmMetrics", "type": "object", "properties": {
    "t_s": {"type": "number"}, "mission_t_s": {"type": "number"},
    "coverage": {"type": "number"}, "ncc": {"type": ["number", "null"]},
    "anc": {"type": ["number", "null"]}, "flying": {"type": "integer"},
    "links": {"type": "integer"}, "decisions": {"type": "integer"}}}


def _copy(out: McapLog, path: Path, known: set[str]) -> int:
    """Every message of `path` into `out`, log_time on the UTC base. Returns the count."""
    utc = replay.utc_of(path)
    n = 0
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            items = reader.iter_messages(log_time_order=False)
            for schema, channel, msg in items:
                topic = channel.topic
                if topic not in known:
                    known.add(topic)
                    if channel.message_encoding == "json" and schema is not None:
                        out.json_channel(topic, schema.name, json.loads(schema.data or b"{}"))
                    else:
                        out.raw_channel(topic, channel.message_encoding, channel.metadata)
                if channel.message_encoding == "json":
                    out.write_json_bytes(topic, utc(msg.log_time), msg.data,
                                         publish_time_ns=utc(msg.publish_time))
                else:
                    out.write_raw(topic, utc(msg.log_time), msg.data,
                                  publish_time_ns=utc(msg.publish_time))
                n += 1
        except Exception as exc:  # a cut file: what was complete is copied
            if n == 0:
                raise ValueError(f"{path}: cannot be read ({exc}); mcap-salvage it first") \
                    from None
    return n


def feature_lines(lat: np.ndarray, lon: np.ndarray, links: np.ndarray) -> str:
    i, j = np.nonzero(np.triu(links, 1))
    features = [{"type": "Feature", "properties": {"from": int(a), "to": int(b)},
                 "geometry": {"type": "LineString",
                              "coordinates": [[float(lon[a]), float(lat[a])],
                                              [float(lon[b]), float(lat[b])]]}}
                for a, b in zip(i, j, strict=True)]
    return json.dumps({"type": "FeatureCollection", "features": features})


def feature_points(lat: np.ndarray, lon: np.ndarray, ids: list[int]) -> str:
    features = [{"type": "Feature", "properties": {"name": f"uav{k}"},
                 "geometry": {"type": "Point", "coordinates": [float(lon[n]), float(lat[n])]}}
                for n, k in enumerate(ids) if np.isfinite(lat[n])]
    return json.dumps({"type": "FeatureCollection", "features": features})


def merge_run(run_dir: Path, out_path: Path) -> dict[str, Any]:
    """Write the merged file; returns message counts."""
    cfg, logs = replay.read_run(run_dir)
    files = replay.uav_files(run_dir)
    sim = run_dir / "sim.mcap"
    sources = [p for k in sorted(files) for p in files[k]] + ([sim] if sim.exists() else [])
    # The run's anchor: the first file that has one (all of a run share it).
    meta = next((m for p in sources if (m := replay.read_metadata(p).get("run"))), {})
    anchor = timebase.utc_anchor_ns(meta)
    counts: dict[str, Any] = {}
    known: set[str] = set()
    with McapLog(out_path) as out:
        out.attach("config.yaml", resolved_yaml(cfg))
        out.metadata("run", {"run_id": run_dir.name, "n_uavs": cfg.n_uavs,
                             "model": cfg.model.name, "param": cfg.model.param,
                             "merged_from": ",".join(p.name for p in sources),
                             timebase.ANCHOR_KEY: anchor,
                             "time_base": timebase.TIME_BASE_TEXT})
        for p in sources:
            counts[p.name] = _copy(out, p, known)
        counts["swarm"] = _swarm_topics(out, cfg, logs, anchor)
    counts["path"] = str(out_path)
    return counts


def _swarm_topics(out: McapLog, cfg: Any, logs: list[replay.UavLog], anchor: int) -> int:
    out.json_channel("/swarm/links", "foxglove.GeoJSON", GEOJSON_SCHEMA)
    out.json_channel("/swarm/uavs", "foxglove.GeoJSON", GEOJSON_SCHEMA)
    out.json_channel("/swarm/coverage", "foxglove.Grid")
    out.json_channel("/swarm/metrics", "cap.SwarmMetrics", METRICS_SCHEMA)
    grid = cfg.swarm.grid
    origin = cfg.geo.origin()
    start = cfg.mission.start_s
    last = max((float(lg.t_s[-1]) for lg in logs if lg.t_s.size), default=start)
    samples = np.arange(start, max(start, last) + 1e-9, cfg.swarm.metric_period_s)
    pos = np.stack([replay.positions_at(lg, samples) for lg in logs], axis=1)  # (T, N, 2)
    entries = sorted((t, x, y) for lg in logs for (t, x, y) in lg.cells)
    decisions = np.sort(np.array([d["t_s"] for lg in logs for d in lg.decisions]))
    cover = metrics.CoverageCounter(1, grid.n_cells_y, grid.n_cells_x)
    ids = [lg.uav_id for lg in logs]
    nxt = written = 0
    run0 = np.zeros(1, np.int64)
    for k, t in enumerate(samples):
        while nxt < len(entries) and entries[nxt][0] <= t:
            _, x, y = entries[nxt]
            cover.enter(run0, np.array([[x, y]]), entries[nxt][0])
            nxt += 1
        stamp = timebase.log_time_ns(anchor, float(t))
        here = pos[k]
        flying = ~np.isnan(here).any(axis=1)
        lat = np.full(len(ids), np.nan)
        lon = np.full(len(ids), np.nan)
        if flying.any():
            la, lo = origin.to_lat_lon_deg(here[flying])
            lat[flying], lon[flying] = la, lo
        links = np.zeros((len(ids), len(ids)), bool)
        ncc = anc = None
        if flying.any():
            sub = connectivity.adjacency(here[flying][None], cfg.swarm.tx_m)[0]
            idx = np.nonzero(flying)[0]
            links[np.ix_(idx, idx)] = sub
            ncc = float(connectivity.n_components(sub[None])[0])
            anc = float(connectivity.mean_degree(sub[None])[0])
        out.write("/swarm/links", stamp, {"geojson": feature_lines(lat, lon, links)})
        out.write("/swarm/uavs", stamp, {"geojson": feature_points(lat, lon, ids)})
        out.write("/swarm/coverage", stamp, grid_entry(
            stamp, cover.counts[0].astype(np.float32), grid.cell_size_m, "enu",
            field="entries"))
        out.write("/swarm/metrics", stamp, {
            "t_s": float(t), "mission_t_s": float(t - start),
            "coverage": float(cover.coverage[0]), "ncc": ncc, "anc": anc,
            "flying": int(flying.sum()), "links": int(np.triu(links, 1).sum()),
            "decisions": int(np.searchsorted(decisions, t, side="right"))})
        written += 4
    return written
