"""Next-waypoint decisions of the four mobility models, one `decide()` for all, batched.

Every model looks at the same 5 heading-relative candidate cells (turns of up to 90 deg,
`hop_cells` away from the UAV's current cell) and returns one of them:

- CAP (eqs. 6-10): W_i = alpha_i (1 - P'_i), alpha_i = min(K_i / beta, 1), K_i the
  distance-weighted degree at candidate i against the neighbours' advertised next waypoints;
  argmax W with a seeded uniform tie-break among exact ties.
- Repel pheromone: argmin P' over the same candidates (W_i = 1 - P'_i, same tie-break).
- BS-CAP: CAP's W with its own alpha, restricted to candidates that keep a multi-hop route
  to the base station, or heading back along the route when none does (core/bscap.py).
- CACOC2: CACOC picks left / ahead / right (the 45 deg candidates) by the chaotic number rho_n
  against Kuiper-style probabilities P_d = (tau_tot - tau_d) / (2 tau_tot) of the three cells'
  pheromone tau; F_C is the unit vector toward the picked cell. CACOC2 adds the flocking force
  (eq. 1, with the norm for the paper's squared norm): V = (F_C + f F_flock) / |F_C + f F_flock|,
  F_flock the unit mean of the neighbours' last advertised direction vectors (the paper's
  definition), or of the directions to them ("centroid", Boids cohesion). The UAV flies V
  for one hop: the waypoint is one hop length along V, kept on the map. f = 0 is plain CACOC.

Candidates are relative to the UAV's cell, or the nearest cell on the map when it is off
the map (a fixed-wing turning at the border). If none of the 5 lies on the map (a UAV facing
a corner), the UAV turns back: the candidates are taken around the reverse heading instead.
See docs/models.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from . import bscap, connectivity, pheromone, rossler
from .grid import (
    HEADING_STEPS,
    N_CANDIDATES,
    N_HEADINGS,
    GridSpec,
    bin_of_heading,
    candidate_step,
    cell_center_m,
    cell_index,
    cell_of,
    heading_bin,
    keep_on_map_one,
)

# Candidate slots are ordered by turn: 0 = 90 deg left, 2 = ahead, 4 = 90 deg right.
AHEAD_SLOT = 2
CACOC_SLOTS = np.array([1, 2, 3])  # left, ahead, right: the 45 deg turns of CACOC
_TIE_TOLERANCE = 1e-12


@dataclass(frozen=True)
class CapModel:
    """Connectivity-aware pheromone model with connectivity threshold beta (eq. 10)."""

    beta: float = 2.0
    name: str = field(default="cap", init=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.beta, int | float) and self.beta > 0):
            raise ValueError("model.beta must be a number > 0")

    @property
    def param(self) -> float:
        return float(self.beta)


@dataclass(frozen=True)
class RepelModel:
    """Plain repel-pheromone model: minimum look-ahead pheromone."""

    name: str = field(default="pheromone", init=False)

    @property
    def param(self) -> float:
        return float("nan")


@dataclass(frozen=True)
class BsCapModel:
    """BS-CAP (Devaraju, Ihler, Kumar, IEEE TAES 2024): CAP that keeps a multi-hop route to
    the base station; beta is the connectivity threshold of its alpha (see core/bscap.py)."""

    beta: float = 1.5
    name: str = field(default="bscap", init=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.beta, int | float) and self.beta > 0):
            raise ValueError("model.beta must be a number > 0")

    @property
    def param(self) -> float:
        return float(self.beta)


FLOCK_FORCES = ("heading", "centroid")


@dataclass(frozen=True)
class Cacoc2Model:
    """CACOC2: chaotic ant colony (Rossler rho_n) plus a flocking force with weight f."""

    flock_weight: float = 0.6
    flock_force: str = "heading"
    rossler: rossler.RosslerParams = rossler.RosslerParams()
    name: str = field(default="cacoc2", init=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.flock_weight, int | float) and self.flock_weight >= 0):
            raise ValueError("model.flock_weight (f) must be a number >= 0")
        if self.flock_force not in FLOCK_FORCES:
            raise ValueError(f"model.flock_force must be one of {', '.join(FLOCK_FORCES)}")

    @property
    def param(self) -> float:
        return float(self.flock_weight)


Model = CapModel | RepelModel | Cacoc2Model | BsCapModel


@dataclass(frozen=True)
class DecisionRules:
    """What every model shares: the map, the radio range and the hop length."""

    grid: GridSpec = GridSpec()
    tx_m: float = 1000.0
    hop_cells: int = 1
    # What a cell off the map counts in P' (eq. 6); see pheromone.look_ahead. Above 1 (the
    # authors' code pads with 4) P' is clipped to 1 where W uses it, as their code does.
    outside_pheromone: float = 1.0
    # Off-map cells as candidates (the authors' code offers them; with P' clipped they
    # weigh 0, but win ties among zeros). False: never a candidate.
    candidates_off_map: bool = False
    # The base station BS-CAP routes to (ENU metres); the authors': mid-bottom of the map.
    base_station_enu_m: tuple[float, float] = (3000.0, 0.0)

    def __post_init__(self) -> None:
        if not self.tx_m > 0:
            raise ValueError("tx_m must be > 0")
        if not (math.isfinite(self.outside_pheromone) and self.outside_pheromone >= 0.0):
            raise ValueError("outside_pheromone must be a finite number >= 0")
        if not (isinstance(self.hop_cells, int) and self.hop_cells >= 1):
            raise ValueError("hop_cells must be an integer >= 1")


@dataclass(frozen=True)
class Observation:
    """What B deciding UAVs know. Neighbour arrays have a second axis of table slots M."""

    pos_enu_m: np.ndarray  # (B, 2)
    heading_deg: np.ndarray  # (B,) compass course
    maps: np.ndarray  # (..., H+2, W+2) pheromone maps, indexed by map_index
    map_index: np.ndarray  # (B,) int
    nbr_pos_enu_m: np.ndarray  # (B, M, 2) advertised positions
    nbr_next_wp_enu_m: np.ndarray  # (B, M, 2) advertised next waypoints
    nbr_heading_deg: np.ndarray  # (B, M) advertised courses
    nbr_valid: np.ndarray  # (B, M) bool: fresh hello from a real neighbour
    tie_draw: np.ndarray  # (B,) uniform [0, 1) for tie-breaks
    chaos_index: np.ndarray  # (B,) int: position in the rho_n sequence (CACOC2 only)


@dataclass(frozen=True)
class Decision:
    """A decision and everything it was made from (logged by the companion, checked by replay)."""

    base_cell: np.ndarray  # (B, 2) the cell the candidates are relative to
    heading_bin: np.ndarray  # (B,) heading bin the candidates were taken around
    candidate_cells: np.ndarray  # (B, 5, 2)
    valid: np.ndarray  # (B, 5)
    look_ahead: np.ndarray  # (B, 5) P'
    degree: np.ndarray  # (B, 5) K (NaN where the model does not use it)
    alpha: np.ndarray  # (B, 5)
    weight: np.ndarray  # (B, 5) W for CAP/repel, P_d for CACOC's three slots
    choice: np.ndarray  # (B,) candidate slot 0..4 (CACOC2: the chaotic pick before flocking)
    next_cell: np.ndarray  # (B, 2)
    next_wp_enu_m: np.ndarray  # (B, 2) centre of next_cell (CACOC2: one hop along V)
    chaos_index: np.ndarray  # (B,) advanced by one for CACOC2 deciders
    rho: np.ndarray  # (B,) the rho_n used (NaN for other models)


def _candidates(
    obs: Observation, rules: DecisionRules
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(base cell (B, 2), heading bin (B,), candidate cells (B, 5, 2), valid (B, 5))."""
    # A fixed-wing turning at the border can be off the map when it decides: candidates are
    # then taken from the nearest cell on the map, so that some of them always lie on it.
    grid = rules.grid
    pos = np.ascontiguousarray(obs.pos_enu_m, dtype=np.float64).reshape(-1, 2)
    b = pos.shape[0]
    base = np.empty((b, 2), np.int64)
    bins = np.empty(b, np.int64)
    cells = np.empty((b, N_CANDIDATES, 2), np.int64)
    valid = np.empty((b, N_CANDIDATES), np.bool_)
    _candidates_kernel(pos, np.ascontiguousarray(obs.heading_deg, dtype=np.float64).reshape(b),
                       rules.hop_cells, grid.n_cells_x, grid.n_cells_y, grid.cell_size_m,
                       rules.candidates_off_map, base, bins, cells, valid)
    return base, bins, cells, valid


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _candidates_kernel(pos, heading_deg, hop, nx, ny, cell_m, off_map, base, bins, cells,
                       valid) -> None:
    for b in range(pos.shape[0]):
        bins[b] = candidates_row(pos[b, 0], pos[b, 1], heading_deg[b], hop, nx, ny, cell_m,
                                 off_map, base[b], cells[b], valid[b])


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def candidates_row(x_m, y_m, heading_deg, hop, nx, ny, cell_m, off_map, base, cells,
                   valid) -> int:
    """The five candidates of one UAV at (x_m, y_m): fills base (2,), cells (5, 2) and
    valid (5,), returns the heading bin they were taken around. The UAV's cell is clipped
    onto the map; with no candidate on the map (facing a corner) the candidates are taken
    around the reverse heading."""
    bx = min(max(cell_index(x_m, cell_m), 0), nx - 1)
    by = min(max(cell_index(y_m, cell_m), 0), ny - 1)
    base[0], base[1] = bx, by
    h = bin_of_heading(heading_deg)
    for attempt in range(2):
        any_on = False
        for i in range(N_CANDIDATES):
            dx, dy = candidate_step(h, i)
            x, y = bx + dx * hop, by + dy * hop
            cells[i, 0], cells[i, 1] = x, y
            on = off_map or (0 <= x < nx and 0 <= y < ny)
            valid[i] = on
            any_on = any_on or on
        if any_on or attempt == 1:
            break
        h = (h + N_HEADINGS // 2) % N_HEADINGS
    return h


def _argmax_tie_break(weight: np.ndarray, valid: np.ndarray, draw: np.ndarray) -> np.ndarray:
    """Slot of the largest valid weight; exact ties broken by the uniform draw."""
    weight = np.ascontiguousarray(weight, dtype=np.float64)
    valid = np.ascontiguousarray(valid, dtype=np.bool_)
    draw = np.ascontiguousarray(np.broadcast_to(np.asarray(draw, np.float64), weight.shape[:1]))
    out = np.empty(weight.shape[0], np.int64)
    _tie_break_kernel(weight, valid, draw, out)
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _tie_break_kernel(weight: np.ndarray, valid: np.ndarray, draw: np.ndarray,
                      out: np.ndarray) -> None:
    for b in range(weight.shape[0]):
        out[b] = _tie_break_one(weight[b], valid[b], draw[b])


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _tie_break_one(weight: np.ndarray, valid: np.ndarray, draw: float) -> int:
    # Slots within _TIE_TOLERANCE of the best valid weight are tied; the draw picks the
    # floor(draw * n)-th of them in slot order. No valid slot at all: slot 0.
    best = -np.inf
    for i in range(weight.shape[0]):
        if valid[i] and weight[i] > best:
            best = weight[i]
    n_tied = 0
    for i in range(weight.shape[0]):
        if valid[i] and weight[i] >= best - _TIE_TOLERANCE:
            n_tied += 1
    pick = min(int(draw * n_tied), n_tied - 1)
    for i in range(weight.shape[0]):
        if valid[i] and weight[i] >= best - _TIE_TOLERANCE:
            if pick == 0:
                return i
            pick -= 1
    return 0


def _cacoc2_choice(
    obs: Observation, rules: DecisionRules, model: Cacoc2Model, cells: np.ndarray,
    valid: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(chaotic slot, P_d per slot, rho, next waypoint, its cell) of CACOC2."""
    b = valid.shape[0]
    slot, rho = np.empty(b, np.int64), np.empty(b)
    weight, next_wp = np.zeros(valid.shape), np.empty((b, 2))
    next_cell = np.empty((b, 2), np.int64)
    grid = rules.grid
    _cacoc2_kernel(pheromone.map_stack(obs.maps), np.ascontiguousarray(obs.map_index, np.int64),
                   cells, valid, grid.n_cells_x, grid.n_cells_y, grid.cell_size_m,
                   rules.hop_cells, *grid.on_map_bounds_m,
                   rossler.chaotic_sequence(model.rossler),
                   np.ascontiguousarray(obs.chaos_index, np.int64),
                   np.ascontiguousarray(obs.pos_enu_m, np.float64), float(model.flock_weight),
                   model.flock_force == "heading", np.ascontiguousarray(obs.nbr_valid, np.bool_),
                   np.ascontiguousarray(obs.nbr_heading_deg, np.float64),
                   np.ascontiguousarray(obs.nbr_pos_enu_m, np.float64), slot, weight, rho,
                   next_wp, next_cell)
    return slot, weight, rho, next_wp, next_cell


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _cacoc2_kernel(stack, map_index, cells, valid, nx, ny, cell_m, hop, low_m, east_max_m,
                   north_max_m, sequence, chaos_index, pos, flock_weight, flock_heading,
                   nbr_valid, nbr_heading_deg, nbr_pos, slot, weight, rho, next_wp,
                   next_cell) -> None:
    for b in range(cells.shape[0]):
        (slot[b], rho[b], next_wp[b, 0], next_wp[b, 1], next_cell[b, 0],
         next_cell[b, 1]) = cacoc2_row(
            stack[map_index[b]], cells[b], valid[b], nx, ny, cell_m, hop, low_m, east_max_m,
            north_max_m, sequence, chaos_index[b], pos[b, 0], pos[b, 1], flock_weight,
            flock_heading, nbr_valid[b], nbr_heading_deg[b], nbr_pos[b], weight[b])


@numba.njit(cache=True, nogil=True, inline="always")
def _unit(x: float, y: float) -> tuple[float, float]:
    # A unit vector along (x, y); a zero vector stays zero.
    norm = math.hypot(x, y)
    if norm > 1e-12:
        return x / norm, y / norm
    return 0.0, 0.0


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def cacoc2_row(grid_map, cells, valid, nx, ny, cell_m, hop, low_m, east_max_m, north_max_m,
               sequence, chaos_index, x_m, y_m, flock_weight, flock_heading, nbr_valid,
               nbr_heading_deg, nbr_pos, weight) -> tuple[int, float, float, float, int, int]:
    """CACOC2's decision of one UAV at (x_m, y_m) at position `chaos_index` of its chaotic
    sequence: fills P_d into weight's CACOC slots (the others stay as they are), returns
    (the chaotic slot, rho, the next waypoint, its cell). The waypoint is one hop along
    the flight direction V, kept on the map (`keep_on_map_one` within the bounds given)."""
    rho = sequence[chaos_index % sequence.shape[0]]
    # Kuiper's P_d = (tau_tot - tau_d) / (2 tau_tot) over three open cells, generalised to k
    # open cells as (tau_tot - tau_d) / ((k - 1) tau_tot); uniform when tau_tot = 0.
    tau = np.zeros(3)
    n_open, total = 0, 0.0
    for d in range(3):
        i = CACOC_SLOTS[d]
        if valid[i]:
            x, y = cells[i, 0], cells[i, 1]
            if 0 <= x < nx and 0 <= y < ny:
                tau[d] = float(grid_map[y + pheromone.BORDER, x + pheromone.BORDER])
            n_open += 1
        total += tau[d]
    best, cumulative, lar = 0, 0.0, 0
    for d in range(3):
        i = CACOC_SLOTS[d]
        if not valid[i]:
            p = 0.0
        elif n_open == 1:
            p = 1.0
        elif total > 0:
            p = (total - tau[d]) / (max(n_open - 1, 1) * total)
        else:
            p = 1.0 / max(n_open, 1)
        weight[i] = p
        # rho in [0, P_L) -> left, [P_L, P_L + P_A) -> ahead, the rest -> right.
        cumulative += p
        if rho >= cumulative:
            lar += 1
        if p > weight[CACOC_SLOTS[best]]:
            best = d
    lar = min(lar, 2)
    if n_open == 0:
        chosen = 0
        for i in range(valid.shape[0]):
            if valid[i]:
                chosen = i
                break
    else:
        # Rounding may put rho past the last open interval: take the most probable open one.
        chosen = CACOC_SLOTS[lar] if valid[CACOC_SLOTS[lar]] else CACOC_SLOTS[best]
    fx, fy = _unit((cells[chosen, 0] + 0.5) * cell_m - x_m, (cells[chosen, 1] + 0.5) * cell_m - y_m)
    if flock_weight > 0:
        # The mean direction of the valid neighbours, summed in table order with the
        # others adding 0 (as numpy's masked sum).
        sx, sy = 0.0, 0.0
        for j in range(nbr_valid.shape[0]):
            vx, vy = 0.0, 0.0
            if nbr_valid[j] and flock_heading:
                h = math.radians(nbr_heading_deg[j])
                vx, vy = math.sin(h), math.cos(h)
            elif nbr_valid[j]:
                vx, vy = _unit(nbr_pos[j, 0] - x_m, nbr_pos[j, 1] - y_m)
            sx += vx
            sy += vy
        gx, gy = _unit(sx, sy)
        cx, cy = fx + flock_weight * gx, fy + flock_weight * gy
        # Exactly opposite forces cancel: keep the chaotic direction then.
        if not math.hypot(cx, cy) < 1e-9:
            fx, fy = _unit(cx, cy)
    wx, wy = keep_on_map_one(x_m + fx * hop * cell_m, y_m + fy * hop * cell_m, low_m,
                             east_max_m, north_max_m)
    return chosen, rho, wx, wy, cell_index(wx, cell_m), cell_index(wy, cell_m)


def _decide_cap_or_repel(model: CapModel | RepelModel, rules: DecisionRules,
                         obs: Observation, base: np.ndarray, bins: np.ndarray,
                         cells: np.ndarray, valid: np.ndarray) -> Decision:
    """CAP's W = alpha (1 - P') (or the repel model's 1 - P') and the choice, in one
    compiled pass over the candidates."""
    b, k = valid.shape
    look, degree, alpha, weight = (np.empty((b, k)) for _ in range(4))
    choice = np.empty(b, np.int64)
    grid = rules.grid
    beta = float(model.beta) if isinstance(model, CapModel) else 0.0
    _cap_kernel(pheromone.map_stack(obs.maps), np.ascontiguousarray(obs.map_index, np.int64),
                cells, valid, grid.n_cells_x, grid.n_cells_y, grid.cell_size_m,
                float(rules.outside_pheromone), rules.outside_pheromone > 1.0,
                np.ascontiguousarray(obs.nbr_next_wp_enu_m, np.float64),
                np.ascontiguousarray(obs.nbr_valid, np.bool_), float(rules.tx_m), beta,
                np.ascontiguousarray(obs.tie_draw, np.float64), look, degree, alpha, weight,
                choice)
    next_cell = cells[np.arange(b), choice]
    return Decision(
        base_cell=base, heading_bin=bins, candidate_cells=cells, valid=valid, look_ahead=look,
        degree=degree, alpha=alpha, weight=weight, choice=choice, next_cell=next_cell,
        next_wp_enu_m=cell_center_m(next_cell, grid),
        chaos_index=np.asarray(obs.chaos_index, dtype=np.int64), rho=np.full(b, np.nan),
    )


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _cap_kernel(stack, map_index, cells, valid, nx, ny, cell_m, outside, clip_seen, nbr_wp,
                nbr_valid, tx_m, beta, draw, look, degree, alpha, weight, choice) -> None:
    for b in range(cells.shape[0]):
        choice[b] = cap_row(stack[map_index[b]], cells[b], valid[b], nx, ny, cell_m, outside,
                            clip_seen, nbr_wp[b], nbr_valid[b], tx_m, beta, draw[b], look[b],
                            degree[b], alpha[b], weight[b])


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def cap_row(grid_map, cells, valid, nx, ny, cell_m, outside, clip_seen, nbr_wp, nbr_valid,
            tx_m, beta, draw, look, degree, alpha, weight) -> int:
    """CAP's (or the repel model's) decision of one UAV over its candidates cells (K, 2):
    fills P', K, alpha and W (K,), returns the chosen slot.
    beta > 0: CAP (eqs. 6-10); beta 0: the repel model (alpha 1, no K). Invalid candidates
    keep K but read NaN for P' and W. P' is clipped to 1 where W uses it when the border
    is padded above 1 (the authors' profile), as their code does."""
    for i in range(cells.shape[0]):
        x, y = cells[i, 0], cells[i, 1]
        p = (pheromone.look_ahead_at(grid_map, x, y, nx, ny, outside) if valid[i]
             else np.nan)
        seen = min(p, 1.0) if clip_seen else p
        look[i] = p
        if beta > 0.0:
            k = connectivity.degree_one((x + 0.5) * cell_m, (y + 0.5) * cell_m, nbr_wp,
                                        nbr_valid, tx_m)
            a = min(k / beta, 1.0)
        else:
            k, a = np.nan, 1.0
        degree[i], alpha[i] = k, a
        weight[i] = a * (1.0 - seen) if valid[i] else np.nan
    return _tie_break_one(weight, valid, draw)


def _unit_rows(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis; zero vectors stay zero."""
    norm = np.hypot(v[..., 0], v[..., 1])[..., None]
    return np.where(norm > 1e-12, v / np.maximum(norm, 1e-12), 0.0)


def decide(model: Model, rules: DecisionRules, obs: Observation) -> Decision:
    """Pick the next waypoint of every UAV in the batch. Pure: same inputs, same output."""
    batch = np.arange(len(obs.map_index))
    base, bins, cells, valid = _candidates(obs, rules)
    if isinstance(model, CapModel | RepelModel):
        # CAP and repel in one compiled pass; BS-CAP and CACOC2 below, in numpy.
        return _decide_cap_or_repel(model, rules, obs, base, bins, cells, valid)
    look = pheromone.look_ahead(
        obs.maps, obs.map_index, cells, rules.grid, rules.outside_pheromone
    )
    look = np.where(valid, look, np.nan)
    # P' exceeds 1 only next to a border padded above 1 (authors' profile): their code clips.
    seen = np.minimum(look, 1.0) if rules.outside_pheromone > 1.0 else look
    nan5 = np.full(valid.shape, np.nan)
    rho = np.full(len(batch), np.nan)
    chaos_index = np.asarray(obs.chaos_index, dtype=np.int64)

    if isinstance(model, BsCapModel):
        degree, alpha, weight = bscap.weights(model.beta, rules, obs, cells, seen)
        choice = _argmax_tie_break(weight, valid, obs.tie_draw)
    elif isinstance(model, Cacoc2Model):
        degree, alpha = nan5, nan5
        choice, weight, rho, next_wp, next_cell = _cacoc2_choice(obs, rules, model, cells,
                                                                 valid)
        chaos_index = chaos_index + 1
    else:
        raise TypeError(f"unknown mobility model {model!r}")

    if not isinstance(model, Cacoc2Model):
        next_cell = cells[batch, choice]
        next_wp = cell_center_m(next_cell, rules.grid)
    return Decision(
        base_cell=base,
        heading_bin=bins,
        candidate_cells=cells,
        valid=valid,
        look_ahead=look,
        degree=degree,
        alpha=alpha,
        weight=np.where(valid, weight, np.nan),
        choice=choice,
        next_cell=next_cell,
        next_wp_enu_m=next_wp,
        chaos_index=chaos_index,
        rho=rho,
    )


# ArduPlane 4.7's WP_LOITER_RAD and PX4's NAV_LOITER_RAD default: what a companion assumes
# when its autopilot does not report its own.
DEFAULT_LOITER_RADIUS_M = 80.0
# Assumed when an autopilot does not report its bank limit: tighter turns than it can fly
# would make the reach too small.
DEFAULT_BANK_LIMIT_DEG = 45.0
STANDARD_GRAVITY_M_S2 = 9.80665
REACH_RULES = ("loiter", "capture")


def circled_radius_m(loiter_radius_m: float | None, speed_m_s: float,
                     bank_limit_deg: float | None) -> float | None:
    """The radius a fixed-wing autopilot really circles a target at: its loiter radius, but
    never tighter than it can turn at `speed_m_s` within its bank limit (ArduPlane and PX4
    both widen the circle then: 163 m at 40 m/s and 45 deg). None: flies through targets."""
    if loiter_radius_m is None:
        return None
    bank = DEFAULT_BANK_LIMIT_DEG if bank_limit_deg is None else bank_limit_deg
    turn_m = speed_m_s * speed_m_s / (STANDARD_GRAVITY_M_S2 * math.tan(math.radians(bank)))
    return max(abs(loiter_radius_m), turn_m)


@dataclass(frozen=True)
class Timing:
    """When decisions happen. The paper: every 5 s at 20 m/s and 10 s at 40 m/s, i.e. an
    interval proportional to speed, with the hop sized to what the UAV flies in it.

    A decision is due when the UAV reaches its waypoint. How near is "reached" (`reach_rule`):
      - "loiter" (default): a fixed-wing autopilot circles a target at its loiter radius and
        never comes closer (ArduPlane in GUIDED, PX4 in Hold), so the waypoint is reached
        within `reach_factor` x loiter radius + `reach_margin_m` (never less than
        `waypoint_capture_m`; ArduPlane flies its circle wider than WP_LOITER_RAD: 95 m for
        80 m in the recording of a real one, PX4 80 m for NAV_LOITER_RAD 80); the
        hop is lengthened when needed so that the next waypoint lies beyond that reach even
        from the far edge of the UAV's cell. A vehicle that flies through its waypoints
        (loiter radius None) reaches it within `waypoint_capture_m`.
      - "capture": within `waypoint_capture_m` whatever the autopilot does, the hop as given
        (the idealised reading the paper's figures were reproduced with).
    """

    decision_interval_s: float | None = None  # None: speed / 4 (5 s at 20 m/s, 10 s at 40 m/s)
    hop_cells: int | None = None  # None: round(speed * interval / cell size)
    waypoint_capture_m: float = 50.0
    # None: no timeout (the authors' code: their agile point masses always reach).
    decision_timeout_factor: float | None = 3.0
    reach_rule: str = "loiter"
    reach_factor: float = 1.2
    reach_margin_m: float = 10.0
    # Entering the waypoint's cell also counts as reaching it (false: the authors' code,
    # which tests the capture radius only).
    cell_entry_trigger: bool = True
    # Test the reach (and the border rule) on the position predicted this far ahead along
    # the current velocity; the authors' code tests its one-step (1 s) prediction.
    predict_s: float = 0.0

    def __post_init__(self) -> None:
        if self.reach_rule not in REACH_RULES:
            raise ValueError(f"timing.reach_rule must be one of {', '.join(REACH_RULES)}")
        if self.decision_timeout_factor is not None and not self.decision_timeout_factor > 0:
            raise ValueError("timing.decision_timeout_factor must be > 0, or null for none")
        if not (math.isfinite(self.predict_s) and self.predict_s >= 0):
            raise ValueError("timing.predict_s must be a finite number >= 0")
        if not (self.waypoint_capture_m > 0 and self.reach_margin_m >= 0
                and self.reach_factor >= 1):
            raise ValueError("timing: waypoint_capture_m must be > 0, reach_margin_m >= 0 "
                             "and reach_factor >= 1")

    def interval_s(self, speed_m_s: float) -> float:
        if self.decision_interval_s is not None:
            return float(self.decision_interval_s)
        return speed_m_s / 4.0

    def reach_m(self, loiter_radius_m: float | None) -> float:
        """How near the waypoint counts as reached, for an autopilot circling targets at
        `loiter_radius_m` (None: one that flies through them)."""
        if self.reach_rule == "capture" or loiter_radius_m is None:
            return self.waypoint_capture_m
        return max(self.waypoint_capture_m,
                   self.reach_factor * abs(loiter_radius_m) + self.reach_margin_m)

    def hop(self, speed_m_s: float, cell_size_m: float,
            loiter_radius_m: float | None = None) -> int:
        base = int(self.hop_cells) if self.hop_cells is not None else max(
            1, round(speed_m_s * self.interval_s(speed_m_s) / cell_size_m))
        if self.reach_rule == "capture" or loiter_radius_m is None:
            return base
        beyond = math.floor((self.reach_m(loiter_radius_m) + cell_size_m / 2) / cell_size_m) + 1
        return max(base, beyond)

    def timeout_s(self, speed_m_s: float) -> float:
        if self.decision_timeout_factor is None:
            return math.inf
        return self.decision_timeout_factor * self.interval_s(speed_m_s)


def decision_due(
    pos_enu_m: np.ndarray, cell_xy: np.ndarray, waypoint_enu_m: np.ndarray,
    waypoint_cell_xy: np.ndarray, since_decision_s: np.ndarray, capture_m: float,
    timeout_s: float, cell_entry: bool = True,
) -> np.ndarray:
    """(B,) the UAV reached its next-waypoint cell (entered it, unless `cell_entry` is off,
    or came within the capture radius of the waypoint), or its last decision is older than
    the timeout (a waypoint the airframe could not reach must not hold it forever)."""
    pos = _as_rows(pos_enu_m, np.float64, (-1, 2))
    b = pos.shape[0]
    out = np.empty(b, np.bool_)
    _due_kernel(pos, _as_rows(cell_xy, np.int64, (b, 2)),
                _as_rows(waypoint_enu_m, np.float64, (b, 2)),
                _as_rows(waypoint_cell_xy, np.int64, (b, 2)),
                _as_rows(since_decision_s, np.float64, (b,)),
                float(capture_m), float(timeout_s), bool(cell_entry), out)
    return out


def _as_rows(a: np.ndarray, dtype: type, shape: tuple[int, ...]) -> np.ndarray:
    """`a` as a C-contiguous array of `dtype` and `shape` (-1 first: any number of rows),
    broadcast if need be; no copy when it is one already (the batch's every-step case)."""
    if (isinstance(a, np.ndarray) and a.dtype == dtype and a.flags.c_contiguous
            and a.ndim == len(shape)
            and all(n == m for n, m in zip(a.shape, shape, strict=True) if m != -1)):
        return a
    arr = np.asarray(a, dtype=dtype)
    if shape[0] == -1:
        return np.ascontiguousarray(arr.reshape(shape))
    return np.ascontiguousarray(np.broadcast_to(arr, shape))


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _due_kernel(pos, cell, waypoint, wp_cell, since_s, capture_m, timeout_s, cell_entry,
                out) -> None:
    for b in range(pos.shape[0]):
        out[b] = due_row(pos[b, 0], pos[b, 1], cell[b, 0], cell[b, 1], waypoint[b, 0],
                         waypoint[b, 1], wp_cell[b, 0], wp_cell[b, 1], since_s[b], capture_m,
                         timeout_s, cell_entry)


@numba.njit(cache=True, nogil=True, inline="always")
def due_row(x_m, y_m, cell_x, cell_y, wp_x_m, wp_y_m, wp_cell_x, wp_cell_y, since_s,
            capture_m, timeout_s, cell_entry) -> bool:
    """`decision_due` of one UAV at (x_m, y_m) in cell (cell_x, cell_y)."""
    dx, dy = wp_x_m - x_m, wp_y_m - y_m
    if dx * dx + dy * dy <= capture_m * capture_m or since_s >= timeout_s:
        return True
    return cell_entry and cell_x == wp_cell_x and cell_y == wp_cell_y


def decide_all_headings(rules: DecisionRules, obs: Observation) -> Decision:
    """The authors' border (and start) rule: the cell `hop` cells away along whichever of
    all 8 headings has the least look-ahead pheromone P' (unclipped, off-map cells padded
    with `outside_pheromone`, off-map cells allowed), exact ties broken by the seeded draw.
    Follows `decide_3d`, controller state 1, of the authors' pheromone.py."""
    grid = rules.grid
    b = len(obs.map_index)
    base = np.clip(cell_of(obs.pos_enu_m, grid), 0, [grid.n_cells_x - 1, grid.n_cells_y - 1])
    bins = np.broadcast_to(np.arange(N_HEADINGS), (b, N_HEADINGS))
    cells = base[:, None, :] + HEADING_STEPS[bins] * rules.hop_cells
    valid = np.ones((b, N_HEADINGS), dtype=bool)
    look = pheromone.look_ahead(obs.maps, obs.map_index, cells, grid, rules.outside_pheromone)
    choice = _argmax_tie_break(-look, valid, obs.tie_draw)
    next_cell = cells[np.arange(b), choice]
    nan8 = np.full((b, N_HEADINGS), np.nan)
    return Decision(
        base_cell=base, heading_bin=heading_bin(obs.heading_deg), candidate_cells=cells,
        valid=valid, look_ahead=look, degree=nan8, alpha=nan8, weight=-look, choice=choice,
        next_cell=next_cell, next_wp_enu_m=cell_center_m(next_cell, grid),
        chaos_index=np.asarray(obs.chaos_index, dtype=np.int64), rho=np.full(b, np.nan),
    )


def heading_deg_of(vel_enu_m_s: np.ndarray) -> np.ndarray:
    """Compass course in degrees of (..., 2) ENU velocities."""
    v = np.ascontiguousarray(vel_enu_m_s, dtype=np.float64)
    out = np.empty(v.shape[:-1])
    _course_kernel(v.reshape(-1, 2), out.reshape(-1))
    return out if out.ndim else out[()]


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _course_kernel(vel: np.ndarray, out: np.ndarray) -> None:
    for i in range(vel.shape[0]):
        out[i] = course_deg_one(vel[i, 0], vel[i, 1])


@numba.njit(cache=True, nogil=True, inline="always")
def course_deg_one(east_m_s: float, north_m_s: float) -> float:
    """Compass course in degrees, in [0, 360), of one ENU velocity (0 at rest)."""
    return (math.atan2(east_m_s, north_m_s) * (180.0 / math.pi)) % 360.0

