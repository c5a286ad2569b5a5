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

HELLO_CHANNELS = ("radio", "global")
HELLO_PHASES = ("seeded", "synchronous")
FIRST_DECISIONS = ("candidates", "all_headings")
BORDER_RULES = ("none", "all_headings")
FAIRNESS_CELLS = ("all", "interior")


@dataclass(frozen=True)
class HelloParams:
    """Hello exchange: period, pheromone patch size (0 = whole map), neighbour expiry."""

    period_s: float = 2.0
    patch_cells: int = 5
    # Three missed hellos, as OLSR's neighbour hold time: one lost packet keeps the entry.
    neighbor_timeout_s: float = 6.0
    # Who gets a hello's table entry (position, course, speed, next waypoint): "radio", the
    # UAVs in range; "global", every UAV of the swarm (the authors' code: one channel all
    # read). The pheromone patch is merged only by UAVs in range either way.
    channel: str = "radio"
    # When a UAV sends: "seeded", on its own whole second of the period; "synchronous",
    # all on the same second (the authors' code: t % hello_period == 0).
    phase: str = "seeded"
    # Hellos of one second delivered sender by sender in ID order, each composed after the
    # merges before it, so a map can travel along a chain of increasing IDs within one
    # round (the authors' in-place `merge_pheromone_map` loop). False: all composed first.
    chain_merge: bool = False

    def __post_init__(self) -> None:
        if self.channel not in HELLO_CHANNELS:
            raise ValueError(f"hello.channel must be one of {', '.join(HELLO_CHANNELS)}")
        if self.phase not in HELLO_PHASES:
            raise ValueError(f"hello.phase must be one of {', '.join(HELLO_PHASES)}")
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
    # The first decision: "candidates", the model's own rule; "all_headings", the least P'
    # over all 8 headings (the authors' code starts every UAV in that state).
    first_decision: str = "candidates"

    def __post_init__(self) -> None:
        if not self.spread_m >= 0:
            raise ValueError("start.spread_m must be >= 0")
        if self.first_decision not in FIRST_DECISIONS:
            raise ValueError(f"start.first_decision must be one of {', '.join(FIRST_DECISIONS)}")


@dataclass(frozen=True)
class BorderParams:
    """What a UAV about to leave the map does. "none": nothing special (candidates off the
    map are never offered, docs/models.md). "all_headings" (the authors' code): when its
    position predicted `timing.predict_s` ahead is within `buffer_m` of an edge, its next
    decision (next physics step) is the least P' over all 8 headings."""

    rule: str = "none"
    buffer_m: float = 40.0

    def __post_init__(self) -> None:
        if self.rule not in BORDER_RULES:
            raise ValueError(f"border.rule must be one of {', '.join(BORDER_RULES)}")
        if not self.buffer_m >= 0:
            raise ValueError("border.buffer_m must be >= 0")


@dataclass(frozen=True)
class MetricParams:
    """How Tc and F are read. Tc: the exact time of the 90 % entry (default) or the first
    metric sample at or above 90 % (`tc_from_samples`, the authors' code at 1 s samples).
    F: Jain's index over "all" cells, or the "interior" without the outermost ring."""

    tc_from_samples: bool = False
    fairness_cells: str = "all"

    def __post_init__(self) -> None:
        if self.fairness_cells not in FAIRNESS_CELLS:
            raise ValueError(f"metrics.fairness_cells must be one of {', '.join(FAIRNESS_CELLS)}")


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
    candidates_off_map: bool = False
    border: BorderParams = BorderParams()
    metrics: MetricParams = MetricParams()
    # The base station of BS-CAP and of the base-station connectivity metric (ENU metres):
    # mid-bottom of the map, on its edge, as in the authors' code.
    base_station_enu_m: tuple[float, float] = (3000.0, 0.0)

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
            candidates_off_map=self.candidates_off_map,
            base_station_enu_m=self.base_station_enu_m,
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
