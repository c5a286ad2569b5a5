"""Search-area grid, the 8 discrete headings and the 5 heading-relative candidates.

Frames: local ENU in metres with the origin at the south-west corner of the search area,
x east and y north. Cell (ix, iy) covers [ix*c, (ix+1)*c) x [iy*c, (iy+1)*c).
Heading bins follow the compass: bin 0 is north, bins increase clockwise in 45 deg steps.
"""

from __future__ import annotations

from dataclasses import dataclass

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


def heading_bin(heading_deg: np.ndarray) -> np.ndarray:
    """Nearest of the 8 heading bins for compass headings in degrees."""
    return np.mod(np.rint(np.asarray(heading_deg) / HEADING_STEP_DEG).astype(np.int64), N_HEADINGS)


def bin_heading_deg(bin_index: np.ndarray) -> np.ndarray:
    """Compass heading in degrees of a heading bin."""
    return np.mod(np.asarray(bin_index), N_HEADINGS) * HEADING_STEP_DEG


def cell_of(pos_enu_m: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Integer cell (ix, iy) containing each position; may lie outside the grid."""
    return np.floor(np.asarray(pos_enu_m, dtype=np.float64) / grid.cell_size_m).astype(np.int64)


def cell_center_m(cell_xy: np.ndarray, grid: GridSpec) -> np.ndarray:
    """ENU position in metres of the centre of each cell."""
    return (np.asarray(cell_xy, dtype=np.float64) + 0.5) * grid.cell_size_m


def keep_on_map_m(pos_enu_m: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Positions (..., 2) moved, where needed, to at least half a cell inside the search area:
    a waypoint computed off the grid (an escape, a CACOC2 step) is commanded there instead."""
    half = 0.5 * grid.cell_size_m
    return np.clip(pos_enu_m, half, [grid.width_m - half, grid.height_m - half])


def in_grid(cell_xy: np.ndarray, grid: GridSpec) -> np.ndarray:
    """True where a cell (last axis = ix, iy) lies inside the search area."""
    cell_xy = np.asarray(cell_xy)
    ix, iy = cell_xy[..., 0], cell_xy[..., 1]
    return (ix >= 0) & (ix < grid.n_cells_x) & (iy >= 0) & (iy < grid.n_cells_y)


def candidate_bins(heading_bin_index: np.ndarray) -> np.ndarray:
    """Heading bins of the 5 candidates (..., 5), ordered from 90 deg left to 90 deg right."""
    return np.mod(np.asarray(heading_bin_index)[..., None] + CANDIDATE_TURNS, N_HEADINGS)


def candidate_cells(
    cell_xy: np.ndarray, heading_bin_index: np.ndarray, hop_cells: int | np.ndarray, grid: GridSpec
) -> tuple[np.ndarray, np.ndarray]:
    """The 5 next-waypoint cells `hop_cells` away from `cell_xy` and whether each is on the map.

    Returns (cells (..., 5, 2) int64, valid (..., 5) bool). Cells outside the map are never
    candidates, so callers must mask them with `valid`.
    """
    bins = candidate_bins(heading_bin_index)
    hop = np.asarray(hop_cells, dtype=np.int64)[..., None, None]
    cells = np.asarray(cell_xy, dtype=np.int64)[..., None, :] + HEADING_STEPS[bins] * hop
    return cells, in_grid(cells, grid)
