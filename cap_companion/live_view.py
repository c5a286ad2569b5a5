"""`cap-swarm run ... --foxglove [HOST:]PORT`: the flying swarm on a Foxglove WebSocket.

From the companions' status lines (one per wall second each: position, phase, new cells and,
since the launcher starts them with `--live-map`, the core's own pheromone map) the launcher
publishes, about once a wall second, the same topics as a merged run file
(cap_companion/merge.py), so docs/foxglove-layout.json shows both: `/uavK/gps`
(foxglove.LocationFix), `/swarm/uavs` and `/swarm/links` (foxglove.GeoJSON), `/swarm/coverage`
(foxglove.Grid of cell entries), `/swarm/metrics` (coverage, NCC, ANC) and `/uavK/pheromone`
(foxglove.Grid, field `pheromone`, frame `enu`: UAV K's own map, as the companion logs it).
log_time is the run's time anchor + the swarm's vehicle time (a UAV's map: its own).

Every topic is advertised before the server starts (`SwarmPublisher.topics`; a channel made
while a client is connected can lose that client's subscription, adapters/foxglove_live.py),
and every UAV's pheromone topic with them, so a client picks the UAV by the topic it
subscribes to (the 3D panel's topic list); a map is decoded and sent only while some
client subscribes to its topic (the SDK's `has_sinks`), so 20 UAVs cost nothing for nobody.
The status-line map is quantised to 1/255 (status_map.py): a view, not the logged float32.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from swarm_shared import timebase
from swarm_shared.mcap_log import grid_entry, location_fix

from . import status_map
from .adapters.foxglove_live import LiveView
from .companion_core import pheromone_grid
from .core import connectivity
from .merge import GEOJSON_SCHEMA, METRICS_SCHEMA, feature_lines, feature_points


class SwarmPublisher:
    def __init__(self, view: LiveView, cfg: Any, anchor_ns: int) -> None:
        self.view, self.cfg, self.anchor_ns = view, cfg, anchor_ns
        self.origin = cfg.geo.origin()
        self.published = 0
        # Pheromone grids sent, by UAV (only while someone subscribes to the UAV's topic).
        self.maps_sent: dict[int, int] = {}
        self.bad_maps = 0  # status-line maps that could not be decoded
        # topic -> (schema name, schema): one table for the channels and every publish.
        self._schemas = {topic: (name, schema) for topic, name, schema
                         in self.topics(cfg.n_uavs)}
        for topic, (name, schema) in self._schemas.items():
            view.channel(topic, name, schema)

    @classmethod
    def topics(cls, n_uavs: int) -> list[tuple[str, str, dict[str, Any] | None]]:
        """Every topic it publishes, (topic, schema name, schema or None): for LiveView to
        advertise before any client connects (adapters/foxglove_live.py says why). Every
        UAV's pheromone topic is among them: the topic a client picks is the selection."""
        out: list[tuple[str, str, dict[str, Any] | None]] = []
        for k in range(n_uavs):
            out += [(f"/uav{k}/gps", "foxglove.LocationFix", None),
                    (cls.pheromone_topic(k), "foxglove.Grid", None)]
        out += [("/swarm/uavs", "foxglove.GeoJSON", GEOJSON_SCHEMA),
                ("/swarm/links", "foxglove.GeoJSON", GEOJSON_SCHEMA),
                ("/swarm/coverage", "foxglove.Grid", None),
                ("/swarm/metrics", "cap.SwarmMetrics", METRICS_SCHEMA)]
        return out

    @staticmethod
    def pheromone_topic(uav: int) -> str:
        return f"/uav{uav}/pheromone"

    def _send(self, topic: str, message: dict[str, Any], stamp: int) -> None:
        name, schema = self._schemas[topic]
        self.view.publish(topic, name, message, stamp, schema)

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
            self._send(f"/uav{k}/gps", location_fix(
                stamp, float(lat[n]), float(lon[n]), self.origin.alt_amsl_m, f"uav{k}"), stamp)
        searching = [n for n, k in enumerate(have) if latest[k].get("phase") == "SEARCH"]
        links = np.zeros((len(have), len(have)), bool)
        ncc = anc = None
        if searching:
            sub = connectivity.adjacency(pos[searching][None], cfg.swarm.tx_m)[0]
            links[np.ix_(searching, searching)] = sub
            ncc = float(connectivity.n_components(sub[None])[0])
            anc = float(connectivity.mean_degree(sub[None])[0])
        self._send("/swarm/uavs", {"geojson": feature_points(lat, lon, have)}, stamp)
        self._send("/swarm/links", {"geojson": feature_lines(lat, lon, links)}, stamp)
        self._send("/swarm/coverage", grid_entry(
            stamp, counts.astype(np.float32), cfg.swarm.grid.cell_size_m, "enu",
            field="entries"), stamp)
        self._send("/swarm/metrics", {
            "t_s": t_s, "mission_t_s": t_s - cfg.mission.start_s, "coverage": coverage,
            "ncc": ncc, "anc": anc, "flying": len(searching),
            "links": int(np.triu(links, 1).sum()),
            "decisions": int(sum(latest[k].get("decisions", 0) for k in ids))}, stamp)
        self._publish_maps(latest)
        self.published += 1

    def _publish_maps(self, latest: dict[int, dict[str, Any]]) -> None:
        cell_m = self.cfg.swarm.grid.cell_size_m
        for k, line in sorted(latest.items()):
            topic = self.pheromone_topic(k)
            if line.get("map") is None or not self.view.subscribed(topic):
                continue
            try:
                values = status_map.decode_map(line["map"])
            except ValueError:
                self.bad_maps += 1  # a companion of another version; the rest goes on
                continue
            stamp = timebase.log_time_ns(self.anchor_ns, float(line["t_s"]))
            self._send(topic, pheromone_grid(stamp, values, cell_m), stamp)
            self.maps_sent[k] = self.maps_sent.get(k, 0) + 1
