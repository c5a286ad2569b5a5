"""Parameters every harness shares: what the swarm is and how it exchanges information.

Defaults are the paper's (Table I) where it gives a value, and otherwise the choices recorded
in docs/models.md. The YAML config maps onto these 1:1 (see cap_companion/config.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import draws
from .collision import CollisionParams
from .grid import GridSpec
from .mobility import DecisionRules, Timing
from .pheromone import PheromoneParams


@dataclass(frozen=True)
class HelloParams:
    """Hello exchange: period, pheromone patch size (0 = whole map), neighbour expiry."""

    period_s: float = 2.0
    patch_cells: int = 5
    # Three missed hellos, as OLSR's neighbour hold time: one lost packet keeps the entry.
    neighbor_timeout_s: float = 6.0

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError("hello.period_s must be > 0")
        if not (isinstance(self.patch_cells, int) and self.patch_cells >= 0
                and (self.patch_cells == 0 or self.patch_cells % 2 == 1)):
            raise ValueError("hello.patch_cells must be 0 (whole map) or a positive odd integer")
        if not self.neighbor_timeout_s > 0:
            raise ValueError("hello.neighbor_timeout_s must be > 0")


@dataclass(frozen=True)
class StartParams:
    """UAVs start uniformly in a square of side spread_m centred at center_enu_m, all on one
    heading. Default: the paper's mid-bottom, laid out as in the authors' code."""

    center_enu_m: tuple[float, float] = (3000.0, 300.0)
    spread_m: float = 400.0
    heading_deg: float = 0.0

    def __post_init__(self) -> None:
        if not self.spread_m >= 0:
            raise ValueError("start.spread_m must be >= 0")


@dataclass(frozen=True)
class SwarmParams:
    grid: GridSpec = GridSpec()
    tx_m: float = 1000.0
    pheromone: PheromoneParams = PheromoneParams()
    timing: Timing = Timing()
    hello: HelloParams = HelloParams()
    collision: CollisionParams = CollisionParams()
    start: StartParams = StartParams()
    metric_period_s: float = 10.0
    outside_pheromone: float = 1.0

    def __post_init__(self) -> None:
        if not self.tx_m > 0:
            raise ValueError("tx_m must be > 0")
        if not self.metric_period_s > 0:
            raise ValueError("metric_period_s must be > 0")

    def rules(self, speed_m_s: float, loiter_radius_m: float | None = None) -> DecisionRules:
        """The decision rules for UAVs at `speed_m_s` whose autopilots circle targets at
        `loiter_radius_m` (None: fly through them); see Timing."""
        return DecisionRules(
            grid=self.grid, tx_m=self.tx_m,
            hop_cells=self.timing.hop(speed_m_s, self.grid.cell_size_m, loiter_radius_m),
            outside_pheromone=self.outside_pheromone,
        )

    def escape_distance_m(self, speed_m_s: float, loiter_radius_m: float | None = None) -> float:
        """How far an escape waypoint lies: one hop, and at least two cells so that it is
        never inside the UAV's own cell."""
        hop = self.timing.hop(speed_m_s, self.grid.cell_size_m, loiter_radius_m)
        return max(hop, 2) * self.grid.cell_size_m


def start_positions_enu_m(start: StartParams, key: np.uint64, uav_ids: np.ndarray) -> np.ndarray:
    """(N, 2) seeded start positions of the given UAVs of a run."""
    ids = np.asarray(uav_ids, dtype=np.int64)
    u = draws.uniform(key, draws.STREAM_START_JITTER, ids[:, None], np.array([0, 1]))
    return np.asarray(start.center_enu_m, dtype=np.float64) + (u - 0.5) * start.spread_m
