"""The paper's performance metrics over batched arrays.

coverage = fraction of cells entered at least once; Tc = first time coverage >= 90 %
(NaN when never reached: a censored run is not a fast run); F = Jain's fairness index over
per-cell entry counts; NCC / ANC = number of connected components / mean links per UAV of the
true-position graph, each averaged over samples taken every metric period.
"""

from __future__ import annotations

import math

import numba
import numpy as np

TC_COVERAGE_FRACTION = 0.9


def coverage_fraction(entry_counts: np.ndarray) -> np.ndarray:
    """Fraction of cells (last two axes) entered at least once."""
    counts = np.asarray(entry_counts)
    n_cells = counts.shape[-1] * counts.shape[-2]
    return np.count_nonzero(counts, axis=(-2, -1)) / n_cells


def jain_fairness(entry_counts: np.ndarray) -> np.ndarray:
    """Jain's index (sum x)^2 / (n sum x^2) over the cells (last two axes); NaN if all zero."""
    x = np.asarray(entry_counts, dtype=np.float64).reshape(*np.shape(entry_counts)[:-2], -1)
    total = x.sum(axis=-1)
    squares = (x * x).sum(axis=-1)
    n = x.shape[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(squares > 0, total * total / (n * squares), np.nan)


def first_time_at_or_above(
    times_s: np.ndarray, values: np.ndarray, threshold: float = TC_COVERAGE_FRACTION
) -> np.ndarray:
    """Per series (leading axes of values (..., T)), the first time value >= threshold, or NaN."""
    values = np.asarray(values)
    hit = values >= threshold
    first = np.argmax(hit, axis=-1)
    t = np.asarray(times_s, dtype=np.float64)[first]
    return np.where(hit.any(axis=-1), t, np.nan)


def mean_sem(samples: np.ndarray) -> tuple[float, float, int]:
    """(mean, standard error of the mean, count) over the finite samples."""
    x = np.asarray(samples, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return math.nan, math.nan, 0
    mean = float(x.mean())
    sem = float(x.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
    return mean, sem, n


class CoverageCounter:
    """Cells entered, per run: entry counts, cells covered and Tc. The one definition of
    coverage and Tc that the batch world (many runs), replay (a run's logs) and the
    launcher's live progress (one run) all count with. Entries outside the grid are not
    counted; Tc is the time of the entry that brought coverage to 90 %."""

    def __init__(self, n_runs: int, n_cells_y: int, n_cells_x: int) -> None:
        self.counts = np.zeros((n_runs, n_cells_y, n_cells_x), np.int64)
        self.n_cells = n_cells_y * n_cells_x
        self.covered = np.zeros(n_runs, np.int64)
        self.tc_s = np.full(n_runs, np.nan)

    def enter(self, runs: np.ndarray, cells_xy: np.ndarray, t_s: float) -> np.ndarray:
        """Run runs[i] entered cell cells_xy[i] (x, y) at `t_s`. Returns the cells each run
        covered for the first time (several UAVs of a run entering one fresh cell at once
        count it once)."""
        runs = np.ascontiguousarray(runs, np.int64).reshape(-1)
        cells = np.ascontiguousarray(cells_xy, np.int64).reshape(-1, 2)
        return self.enter_rows(np.arange(runs.shape[0]), runs, cells, t_s)

    def enter_rows(self, rows: np.ndarray, run_of_row: np.ndarray, cell_of_row: np.ndarray,
                   t_s: float) -> np.ndarray:
        """`enter` for the UAVs `rows` of tables run_of_row (B,) and cell_of_row (B, 2), without
        gathering them first (the batch world's every-step case)."""
        fresh = np.zeros(len(self.covered), np.int64)
        _enter_kernel(self.counts, np.ascontiguousarray(rows, np.int64),
                      np.ascontiguousarray(run_of_row, np.int64),
                      np.ascontiguousarray(cell_of_row, np.int64), fresh, self.covered,
                      self.tc_s, self.tc_cells, float(t_s))
        return fresh

    @property
    def tc_cells(self) -> float:
        """Cells a run must have covered for Tc."""
        return TC_COVERAGE_FRACTION * self.n_cells

    def kernel_args(self, run_of_row: np.ndarray, cell_of_row: np.ndarray) -> tuple:
        """What `enter_rows_at` takes besides the rows and the time, bound once."""
        return (self.counts, np.ascontiguousarray(run_of_row, np.int64), cell_of_row,
                np.zeros(len(self.covered), np.int64), self.covered, self.tc_s, self.tc_cells)

    @property
    def coverage(self) -> np.ndarray:
        """Fraction of cells covered, per run."""
        return self.covered / self.n_cells


@numba.njit(cache=True, boundscheck=False, nogil=True)
def enter_rows_at(rows: np.ndarray, t_s: float, args: tuple) -> None:
    """`CoverageCounter.enter_rows` for compiled callers, on its `kernel_args`."""
    counts, run_of, cells, fresh, covered, tc_s, tc_cells = args
    fresh[:] = 0
    _enter_kernel(counts, rows, run_of, cells, fresh, covered, tc_s, tc_cells, t_s)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _enter_kernel(counts: np.ndarray, rows: np.ndarray, run_of: np.ndarray, cells: np.ndarray,
                  fresh: np.ndarray, covered: np.ndarray, tc_s: np.ndarray,
                  tc_cells: float, t_s: float) -> None:
    # One entry at a time: a second UAV of a run entering a cell the first just covered
    # finds it counted, so a fresh cell is counted once. Tc is the first time a run's
    # covered cells reach tc_cells.
    _, ny, nx = counts.shape
    for i in range(rows.shape[0]):
        b = rows[i]
        x, y, r = cells[b, 0], cells[b, 1], run_of[b]
        if 0 <= x < nx and 0 <= y < ny:
            if counts[r, y, x] == 0:
                fresh[r] += 1
            counts[r, y, x] += 1
    for r in range(covered.shape[0]):
        covered[r] += fresh[r]
        if covered[r] >= tc_cells and math.isnan(tc_s[r]):
            tc_s[r] = t_s
