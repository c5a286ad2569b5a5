"""`cap-swarm run ... --foxglove [HOST:]PORT`: the flying swarm on a Foxglove WebSocket.

From the companions' status lines (one per wall second each: position, phase, new cells)
the launcher publishes, about once a wall second, the same swarm topics as a merged run file
(cap_companion/merge.py), so docs/foxglove-layout.json shows both: `/uavK/gps`
(foxglove.LocationFix), `/swarm/uavs` and `/swarm/links` (foxglove.GeoJSON), `/swarm/coverage`
(foxglove.Grid of cell entries) and `/swarm/metrics` (coverage, NCC, ANC). log_time is the
run's time anchor + the swarm's vehicle time. A UAV's own pheromone map is not in the status
lines: the live view does not have it (the merged file and `cap-replay serve` do).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarm_shared import timebase
from swarm_shared.mcap_log import grid_entry, location_fix

from .adapters.foxglove_live import LiveView
from .core import connectivity
from .merge import GEOJSON_SCHEMA, METRICS_SCHEMA, feature_lines, feature_points


class SwarmPublisher:
    def __init__(self, view: LiveView, cfg: Any, anchor_ns: int) -> None:
        self.view, self.cfg, self.anchor_ns = view, cfg, anchor_ns
        self.origin = cfg.geo.origin()
        self.published = 0

    def publish(self, latest: dict[int, dict[str, Any]], counts: np.ndarray,
                coverage: float) -> None:
        """One frame from the latest status line of each companion."""
        cfg = self.cfg
        ids = sorted(latest)
        have = [k for k in ids if latest[k].get("pos")]
        if not have:
            return
        t_s = min(float(latest[k]["t_s"]) for k in have)
        stamp = timebase.log_time_ns(self.anchor_ns, t_s)
        pos = np.array([latest[k]["pos"] for k in have], np.float64)
        lat, lon = self.origin.to_lat_lon_deg(pos)
        for n, k in enumerate(have):
            self.view.publish(f"/uav{k}/gps", "foxglove.LocationFix", location_fix(
                stamp, float(lat[n]), float(lon[n]), self.origin.alt_amsl_m, f"uav{k}"), stamp)
        searching = [n for n, k in enumerate(have) if latest[k].get("phase") == "SEARCH"]
        links = np.zeros((len(have), len(have)), bool)
        ncc = anc = None
        if searching:
            sub = connectivity.adjacency(pos[searching][None], cfg.swarm.tx_m)[0]
            links[np.ix_(searching, searching)] = sub
            ncc = float(connectivity.n_components(sub[None])[0])
            anc = float(connectivity.mean_degree(sub[None])[0])
        self.view.publish("/swarm/uavs", "foxglove.GeoJSON",
                          {"geojson": feature_points(lat, lon, have)}, stamp, GEOJSON_SCHEMA)
        self.view.publish("/swarm/links", "foxglove.GeoJSON",
                          {"geojson": feature_lines(lat, lon, links)}, stamp, GEOJSON_SCHEMA)
        self.view.publish("/swarm/coverage", "foxglove.Grid", grid_entry(
            stamp, counts.astype(np.float32), cfg.swarm.grid.cell_size_m, "enu",
            field="entries"), stamp)
        self.view.publish("/swarm/metrics", "cap.SwarmMetrics", {
            "t_s": t_s, "mission_t_s": t_s - cfg.mission.start_s, "coverage": coverage,
            "ncc": ncc, "anc": anc, "flying": len(searching),
            "links": int(np.triu(links, 1).sum()),
            "decisions": int(sum(latest[k].get("decisions", 0) for k in ids))},
            stamp, METRICS_SCHEMA)
        self.published += 1
