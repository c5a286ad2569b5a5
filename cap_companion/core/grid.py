"""Search-area grid, the 8 discrete headings and the 5 heading-relative candidates.

Frames: local ENU in metres with the origin at the south-west corner of the search area,
x east and y north. Cell (ix, iy) covers [ix*c, (ix+1)*c) x [iy*c, (iy+1)*c).
Heading bins follow the compass: bin 0 is north, bins increase clockwise in 45 deg steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

N_HEADINGS = 8
HEADING_STEP_DEG = 360.0 / N_HEADINGS
# (dx, dy) of one cell step for heading bins 0..7: N, NE, E, SE, S, SW, W, NW.
HEADING_STEPS = np.array(
    [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)], dtype=np.int64
)
# Relative turns of the 5 candidates, in heading bins: up to 90 deg left or right.
CANDIDATE_TURNS = np.array([-2, -1, 0, 1, 2], dtype=np.int64)
N_CANDIDATES = CANDIDATE_TURNS.size


@dataclass(frozen=True)
class GridSpec:
    """A rectangular search area divided into square cells."""

    n_cells_x: int = 60
    n_cells_y: int = 60
    cell_size_m: float = 100.0

    def __post_init__(self) -> None:
        if self.n_cells_x <= 0 or self.n_cells_y <= 0:
            raise ValueError("grid: n_cells_x and n_cells_y must be positive")
        if not self.cell_size_m > 0:
            raise ValueError("grid: cell_size_m must be positive")

    @property
    def width_m(self) -> float:
        return self.n_cells_x * self.cell_size_m

    @property
    def height_m(self) -> float:
        return self.n_cells_y * self.cell_size_m

    @property
    def n_cells(self) -> int:
        return self.n_cells_x * self.n_cells_y

    @property
    def shape(self) -> tuple[int, int]:
        """Array shape of a map indexed [iy, ix]."""
        return (self.n_cells_y, self.n_cells_x)

    @property
    def on_map_bounds_m(self) -> tuple[float, float, float]:
        """(low, east max, north max) in metres: half a cell in from each edge, where
        `keep_on_map_m` puts a waypoint computed off the grid (`keep_on_map_one`'s bounds)."""
        half = 0.5 * self.cell_size_m
        return half, self.width_m - half, self.height_m - half


def heading_bin(heading_deg: np.ndarray) -> np.ndarray:
    """Nearest of the 8 heading bins for compass headings in degrees (`bin_of_heading`)."""
    h = np.asarray(heading_deg, dtype=np.float64)
    flat = np.ascontiguousarray(h).reshape(-1)
    out = np.empty(flat.shape[0], np.int64)
    _heading_bins(flat, out)
    return out.reshape(h.shape)


@numba.njit(cache=True, nogil=True)
def bin_of_heading(heading_deg: float) -> int:
    """The heading bin nearest a compass heading (halves round to even, as np.rint)."""
    return int(np.rint(heading_deg / HEADING_STEP_DEG)) % N_HEADINGS


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _heading_bins(h: np.ndarray, out: np.ndarray) -> None:
    for i in range(h.shape[0]):
        out[i] = bin_of_heading(h[i])


@numba.njit(cache=True, nogil=True)
def candidate_step(heading_bin_index: int, slot: int) -> tuple[int, int]:
    """(dx, dy) of one cell toward candidate `slot` (0..4) around a heading bin."""
    step = candidate_bin(heading_bin_index, slot)
    return HEADING_STEPS[step, 0], HEADING_STEPS[step, 1]


def bin_heading_deg(bin_index: np.ndarray) -> np.ndarray:
    """Compass heading in degrees of a heading bin."""
    return np.mod(np.asarray(bin_index), N_HEADINGS) * HEADING_STEP_DEG


def cell_of(pos_enu_m: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Integer cell (ix, iy) containing each position; may lie outside the grid
    (`cell_index` per coordinate)."""
    p = np.asarray(pos_enu_m, dtype=np.float64)
    flat = np.ascontiguousarray(p).reshape(-1)
    out = np.empty(flat.shape[0], np.int64)
    _cell_indices(flat, float(grid.cell_size_m), out)
    return out.reshape(p.shape)


@numba.njit(cache=True, nogil=True)
def cell_index(coord_m: float, cell_size_m: float) -> int:
    """Index of the cell a coordinate (east or north, metres) lies in: cells are
    [i c, (i + 1) c)."""
    return math.floor(coord_m / cell_size_m)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _cell_indices(coords: np.ndarray, cell_size_m: float, out: np.ndarray) -> None:
    for i in range(coords.shape[0]):
        out[i] = cell_index(coords[i], cell_size_m)


def cell_center_m(cell_xy: np.ndarray, grid: GridSpec) -> np.ndarray:
    """ENU position in metres of the centre of each cell."""
    return (np.asarray(cell_xy, dtype=np.float64) + 0.5) * grid.cell_size_m


def keep_on_map_m(pos_enu_m: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Positions (..., 2) moved, where needed, to at least half a cell inside the search area:
    a waypoint computed off the grid (an escape, a CACOC2 step) is commanded there instead."""
    pos = np.ascontiguousarray(pos_enu_m, dtype=np.float64)
    out = np.empty(pos.shape)
    _keep_on_map_kernel(pos.reshape(-1, 2), *grid.on_map_bounds_m, out.reshape(-1, 2))
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _keep_on_map_kernel(pos, low_m, east_max_m, north_max_m, out) -> None:
    for i in range(pos.shape[0]):
        out[i, 0], out[i, 1] = keep_on_map_one(pos[i, 0], pos[i, 1], low_m, east_max_m,
                                               north_max_m)


@numba.njit(cache=True, nogil=True, inline="always")
def keep_on_map_one(x_m: float, y_m: float, low_m: float, east_max_m: float,
                    north_max_m: float) -> tuple[float, float]:
    """`keep_on_map_m` of one point, for compiled code (bounds: half a cell in from each
    edge). np.clip's rule, min(max(v, low), high), without its per-call overhead."""
    return min(max(x_m, low_m), east_max_m), min(max(y_m, low_m), north_max_m)


def in_grid(cell_xy: np.ndarray, grid: GridSpec) -> np.ndarray:
    """True where a cell (last axis = ix, iy) lies inside the search area."""
    cell_xy = np.asarray(cell_xy)
    ix, iy = cell_xy[..., 0], cell_xy[..., 1]
    return (ix >= 0) & (ix < grid.n_cells_x) & (iy >= 0) & (iy < grid.n_cells_y)


def candidate_bins(heading_bin_index: np.ndarray) -> np.ndarray:
    """Heading bins of the 5 candidates (..., 5), ordered from 90 deg left to 90 deg right
    (`candidate_bin`)."""
    h = np.asarray(heading_bin_index, dtype=np.int64)
    flat = np.ascontiguousarray(h).reshape(-1)
    out = np.empty((flat.shape[0], N_CANDIDATES), np.int64)
    _candidate_bins_kernel(flat, out)
    return out.reshape(*h.shape, N_CANDIDATES)


@numba.njit(cache=True, nogil=True)
def candidate_bin(heading_bin_index: int, slot: int) -> int:
    """Heading bin of candidate `slot` (0 = 90 deg left .. 4 = 90 deg right)."""
    return (heading_bin_index + CANDIDATE_TURNS[slot]) % N_HEADINGS


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _candidate_bins_kernel(h: np.ndarray, out: np.ndarray) -> None:
    for b in range(h.shape[0]):
        for i in range(N_CANDIDATES):
            out[b, i] = candidate_bin(h[b], i)


def candidate_cells(
    cell_xy: np.ndarray, heading_bin_index: np.ndarray, hop_cells: int | np.ndarray, grid: GridSpec
) -> tuple[np.ndarray, np.ndarray]:
    """The 5 next-waypoint cells `hop_cells` away from `cell_xy` and whether each is on the map.

    Returns (cells (..., 5, 2) int64, valid (..., 5) bool). Cells outside the map are never
    candidates, so callers must mask them with `valid`.
    """
    cell_xy = np.asarray(cell_xy, dtype=np.int64)
    shape = np.broadcast_shapes(cell_xy.shape[:-1], np.shape(heading_bin_index),
                                np.shape(hop_cells))
    x, y, bins, hop = (np.ascontiguousarray(np.broadcast_to(a, shape)).reshape(-1) for a in
                       (cell_xy[..., 0], cell_xy[..., 1],
                        np.asarray(heading_bin_index, np.int64), np.asarray(hop_cells, np.int64)))
    cells = np.empty((x.shape[0], N_CANDIDATES, 2), np.int64)
    _candidate_cells_kernel(x, y, bins, hop, cells)
    cells = cells.reshape(*shape, N_CANDIDATES, 2)
    return cells, in_grid(cells, grid)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _candidate_cells_kernel(x: np.ndarray, y: np.ndarray, bins: np.ndarray, hop: np.ndarray,
                            cells: np.ndarray) -> None:
    for b in range(x.shape[0]):
        for i in range(N_CANDIDATES):
            dx, dy = candidate_step(bins[b], i)
            cells[b, i, 0] = x[b] + dx * hop[b]
            cells[b, i, 1] = y[b] + dy * hop[b]
