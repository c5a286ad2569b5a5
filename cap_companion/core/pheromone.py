"""Digital repel-pheromone maps: deposit, evaporation + diffusion (eqs. 2-3), look-ahead (eq. 6),
patch extraction and merge.

Maps are float32 arrays of shape (..., n_cells_y + 2, n_cells_x + 2) indexed [iy + 1, ix + 1]:
a one-cell border around the search area is scratch space for the diffusion stencil. Nothing
but `evaporate_diffuse` touches it, and every read of a cell outside the grid is masked to 0,
so the border may hold anything between steps.

Functions that address single maps take `map_index`, an index into the map array flattened
over its leading axes: the batch simulator passes the UAVs that act now, the live companion
passes [0].
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .grid import GridSpec

BORDER = 1
MAP_DTYPE = np.float32
# Adding and subtracting 2**-56 rounds every value below 2**-80 to exactly 0.
_FLUSH = MAP_DTYPE(2.0**-56)
_FLUSH_EVERY = 4


@dataclass(frozen=True)
class PheromoneParams:
    """Evaporation rate lambda, diffusion rate psi (eqs. 2-3), applied once per `step_s`."""

    evaporation: float = 0.006
    diffusion: float = 0.006
    step_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.evaporation <= 1.0:
            raise ValueError("pheromone.evaporation must be in [0, 1]")
        # From 8/9 on the centre weight 1 - 9 psi / 8 is no longer positive.
        if not 0.0 <= self.diffusion < 8.0 / 9.0:
            raise ValueError("pheromone.diffusion must be in [0, 8/9)")
        if not self.step_s > 0:
            raise ValueError("pheromone.step_s must be positive")


def new_maps(leading_shape: tuple[int, ...], grid: GridSpec) -> np.ndarray:
    """Zeroed maps with the scratch border."""
    return np.zeros(
        (*leading_shape, grid.n_cells_y + 2 * BORDER, grid.n_cells_x + 2 * BORDER), MAP_DTYPE
    )


def interior(maps: np.ndarray) -> np.ndarray:
    """View of the search-area cells, shape (..., n_cells_y, n_cells_x)."""
    return maps[..., BORDER:-BORDER, BORDER:-BORDER]


def map_stack(maps: np.ndarray) -> np.ndarray:
    """(M, H+2, W+2) view of maps with any leading shape, for kernels that update maps in
    place (ValueError unless the maps are C-contiguous)."""
    return _as_stack(maps)


def _as_stack(maps: np.ndarray) -> np.ndarray:
    """(M, H+2, W+2) view of maps with any leading shape; never a copy."""
    stack = maps.reshape(-1, maps.shape[-2], maps.shape[-1])
    # A C-contiguous array always reshapes to a view; only other layouts need the (slower)
    # memory check.
    if not maps.flags.c_contiguous and not np.shares_memory(stack, maps):
        raise ValueError("pheromone maps must be C-contiguous so they can be updated in place")
    return stack


def evaporate_diffuse(maps: np.ndarray, params: PheromoneParams, step_index: int) -> None:
    """One step of eqs. 2-3 on every map, in place; deposits are applied by `deposit`.

    p' = (1 - lambda) * ((1 - psi) * p + psi / 8 * sum of the 8 neighbours), where cells
    outside the search area count as 0: pheromone that diffuses over the border is lost.
    Rewritten with the 3x3 box sum B (centre included): p' = a (p + k B p) with
    a = (1 - lambda)(1 - 9 psi / 8) and k = psi / (8 - 9 psi); B is separable, so each map
    is one pass with three rolling row sums.

    `step_index` counts the caller's steps: on every 4th, values below 2**-80 (~1e-24) are
    flushed to 0. Diffusion fronts otherwise fill the maps with float32 subnormals, which
    halve the speed; 1 - P' is exactly 1 in float64 for any P' below 1e-16, so no CAP or
    repel decision can see the difference.
    """
    _step_kernel(_as_stack(maps), *step_constants(params, step_index))


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _step_kernel(stack: np.ndarray, a: np.float32, k: np.float32, flush: np.float32) -> None:
    row_sums = new_row_sums(stack)
    for m in range(stack.shape[0]):
        _step_map(stack[m], row_sums, a, k, flush)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _step_map(grid_map: np.ndarray, row_sums: np.ndarray, a: np.float32, k: np.float32,
              flush: np.float32) -> None:
    # The hottest loop of the batch simulator, hence numba: the same arithmetic in numpy
    # needs eight array passes and runs 2.6x slower.
    # Per cell: v = p + k*rowsum(above) + k*rowsum(here) + k*rowsum(below), summed in that
    # order, then ((v + flush) - flush) * a; flush is 0 or 2**-56.
    # Two passes, each one loop over the rows 1..H-2 taken as one flat run of cells: the
    # row sums first (into a map-sized scratch that stays in L1), then the update. The
    # border columns inside that run get values too, which is harmless: the border is
    # scratch, zeroed before the next step reads it. Loops over single rows of 60 cells,
    # or one pass with three rotating row buffers, give the same values but vectorise
    # worse and ran 1.2-1.7x slower; the slices keep every index non-negative, which is what
    # lets LLVM vectorise the loops.
    height, width = grid_map.shape
    n = height * width
    inner = n - 2 * width  # cells of rows 1..H-2
    for x in range(width):
        grid_map[0, x] = 0.0
        grid_map[height - 1, x] = 0.0
    for y in range(height):
        grid_map[y, 0] = 0.0
        grid_map[y, width - 1] = 0.0
    cells = grid_map.reshape(n)
    west = cells[width - 1:n - width - 1]
    here = cells[width:n - width]
    east = cells[width + 1:n - width + 1]
    sums = row_sums[width:n - width]
    sums_above = row_sums[0:inner]
    sums_below = row_sums[2 * width:n]
    for i in range(inner):
        sums[i] = (west[i] + here[i] + east[i]) * k
    if flush == 0.0:
        # (v + 0) - 0 is v for every v >= 0: the same values, two operations fewer.
        for i in range(inner):
            here[i] = (((here[i] + sums_above[i]) + sums[i]) + sums_below[i]) * a
    else:
        for i in range(inner):
            v = ((here[i] + sums_above[i]) + sums[i]) + sums_below[i]
            here[i] = ((v + flush) - flush) * a


def step_constants(params: PheromoneParams, step_index: int
                   ) -> tuple[np.float32, np.float32, np.float32]:
    """(a, k, flush) of `evaporate_diffuse` for step `step_index`."""
    # From Python flush_at's float32 comes back as a float: the kernels take float32.
    return (*step_rates(params), MAP_DTYPE(flush_at(step_index)))


def step_rates(params: PheromoneParams) -> tuple[np.float32, np.float32]:
    """(a, k) of `evaporate_diffuse`: the same at every step."""
    keep = 1.0 - params.evaporation
    a = MAP_DTYPE(keep * (1.0 - 9.0 * params.diffusion / 8.0))
    k = MAP_DTYPE(params.diffusion / (8.0 - 9.0 * params.diffusion))
    return a, k


@numba.njit(cache=True, nogil=True)
def flush_at(step_index: int) -> np.float32:
    """The flush of step `step_index` (`evaporate_diffuse`): 2**-56 on every 4th, else 0."""
    return _FLUSH if step_index % _FLUSH_EVERY == 0 else MAP_DTYPE(0.0)


def step_and_scan(
    maps: np.ndarray, params: PheromoneParams, step_index: int, cell_xy: np.ndarray,
    grid: GridSpec,
) -> None:
    """The once-per-step map update every harness applies: eqs. 2-3 on all maps, then each
    map's UAV marks the cell it is in again (cell_xy (M, 2): the cell of map m's UAV; one off
    the grid marks nothing), so the cell a UAV occupies reads 1 whenever it decides or sends
    a hello. Each map is re-scanned right after its own step, while it is in cache."""
    stack = _as_stack(maps)
    cells = np.ascontiguousarray(cell_xy, dtype=np.int64).reshape(stack.shape[0], 2)
    _step_scan_kernel(stack, *step_constants(params, step_index), cells, grid.n_cells_x,
                      grid.n_cells_y)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _step_scan_kernel(stack: np.ndarray, a: np.float32, k: np.float32, flush: np.float32,
                      cells: np.ndarray, nx: int, ny: int) -> None:
    row_sums = new_row_sums(stack)
    for m in range(stack.shape[0]):
        step_scan_one(stack, m, row_sums, a, k, flush, cells, nx, ny)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def new_row_sums(stack: np.ndarray) -> np.ndarray:
    """The zeroed scratch `step_scan_one` needs, one map's size (rows 0, H-1 stay 0)."""
    return np.zeros(stack.shape[1] * stack.shape[2], np.float32)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def step_scan_one(stack: np.ndarray, m: int, row_sums: np.ndarray, a: np.float32,
                  k: np.float32, flush: np.float32, cells: np.ndarray, nx: int, ny: int
                  ) -> None:
    """`step_and_scan` of map m alone (a, k, flush from `step_constants`), for compiled
    callers that step the maps of one swarm at a time."""
    _step_map(stack[m], row_sums, a, k, flush)
    x, y = cells[m, 0], cells[m, 1]
    if 0 <= x < nx and 0 <= y < ny:
        deposit_at(stack, m, x, y, nx, ny)


def _flat_index(
    maps: np.ndarray, map_index: np.ndarray, x: np.ndarray, y: np.ndarray, grid: GridSpec
) -> tuple[np.ndarray, np.ndarray]:
    """(flat index into `maps`, in-grid mask) of cells (x, y) of maps `map_index`, all three
    broadcast together. Coordinates are clamped onto the border ring first, so an index never
    leaves its own map even for cells far off the grid."""
    height, width = maps.shape[-2], maps.shape[-1]
    x = np.asarray(x, dtype=np.int64)
    y = np.asarray(y, dtype=np.int64)
    valid = (x >= 0) & (x < grid.n_cells_x) & (y >= 0) & (y < grid.n_cells_y)
    # In-place arithmetic: fresh temporaries of this size cost page faults on every call.
    idx = np.minimum(y, grid.n_cells_y)
    np.maximum(idx, -BORDER, out=idx)
    idx += BORDER
    idx *= width
    idx += np.maximum(np.minimum(x, grid.n_cells_x), -BORDER)
    idx += BORDER
    idx += np.asarray(map_index, dtype=np.int64) * (height * width)
    return idx, valid


def read_cells(
    maps: np.ndarray, map_index: np.ndarray, cell_xy: np.ndarray, grid: GridSpec
) -> np.ndarray:
    """Pheromone at cells (..., 2) of maps `map_index`; cells outside the grid read 0."""
    cell_xy = np.asarray(cell_xy)
    idx, valid = _flat_index(maps, map_index, cell_xy[..., 0], cell_xy[..., 1], grid)
    return np.where(valid, maps.reshape(-1)[idx], MAP_DTYPE(0.0))


def deposit(maps: np.ndarray, map_index: np.ndarray, cell_xy: np.ndarray, grid: GridSpec) -> None:
    """A UAV scanning a cell sets its own map there to 1 (a deposit saturates).

    Off-grid cells land on the scratch border, which no read sees.
    """
    cells = np.ascontiguousarray(cell_xy, dtype=np.int64).reshape(-1, 2)
    index = np.ascontiguousarray(np.broadcast_to(np.asarray(map_index, np.int64),
                                                 cells.shape[:1]))
    _deposit_kernel(_as_stack(maps), index, cells, grid.n_cells_x, grid.n_cells_y)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _deposit_kernel(stack: np.ndarray, map_index: np.ndarray, cells: np.ndarray, nx: int,
                    ny: int) -> None:
    for i in range(cells.shape[0]):
        deposit_at(stack, map_index[i], cells[i, 0], cells[i, 1], nx, ny)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def deposit_at(stack: np.ndarray, m: int, x: int, y: int, nx: int, ny: int) -> None:
    """The deposit of one UAV scanning cell (x, y) into map m of a bordered stack. Clamped
    onto the border ring, as _flat_index does: an index never leaves its map."""
    stack[m, min(max(y, -BORDER), ny) + BORDER, min(max(x, -BORDER), nx) + BORDER] = 1.0


def look_ahead(
    maps: np.ndarray, map_index: np.ndarray, cell_xy: np.ndarray, grid: GridSpec,
    outside: float = 1.0,
) -> np.ndarray:
    """Look-ahead pheromone P' (eq. 6) at cells (B, K, 2) of maps `map_index` (B,).

    P' = (4 P(x,y) + sum of the 8 neighbours' P) / 12. Neighbours off the map count as
    `outside`: 1 by default, "nothing left to find there"; with 0 the border would look
    like unexplored ground and UAVs fly along it. Returned as float64 (B, K).
    """
    stack = _as_stack(maps)
    cells = np.ascontiguousarray(cell_xy, dtype=np.int64)
    index = np.ascontiguousarray(np.broadcast_to(np.asarray(map_index, dtype=np.int64),
                                                 cells.shape[:1]))
    out = np.empty(cells.shape[:2])
    _look_ahead_kernel(stack, index, cells, grid.n_cells_x, grid.n_cells_y, float(outside), out)
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def look_ahead_at(grid_map: np.ndarray, x: int, y: int, nx: int, ny: int,
                  outside: float) -> float:
    """P' (eq. 6) at cell (x, y) of one bordered map. The sum runs in a fixed order (rows
    from south, cells from west, the centre weighted 4) in float64 and is divided by 12
    once: the same value on every machine, whatever BLAS numpy has."""
    total = 0.0
    for dy in range(-1, 2):
        yy = y + dy
        for dx in range(-1, 2):
            xx = x + dx
            v = (float(grid_map[yy + BORDER, xx + BORDER])
                 if 0 <= xx < nx and 0 <= yy < ny else outside)
            total += 4.0 * v if dx == 0 and dy == 0 else v
    return total / 12.0


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _look_ahead_kernel(stack: np.ndarray, map_index: np.ndarray, cells: np.ndarray, nx: int,
                       ny: int, outside: float, out: np.ndarray) -> None:
    for b in range(cells.shape[0]):
        grid_map = stack[map_index[b]]
        for i in range(cells.shape[1]):
            out[b, i] = look_ahead_at(grid_map, cells[b, i, 0], cells[b, i, 1], nx, ny, outside)


def check_patch_cells(patch_cells: int) -> None:
    """ValueError unless a patch of `patch_cells` x `patch_cells` has a centre cell."""
    if patch_cells <= 0 or patch_cells % 2 == 0:
        raise ValueError("patch_cells must be a positive odd number")


def read_patch(
    maps: np.ndarray, map_index: np.ndarray, center_xy: np.ndarray, patch_cells: int,
    grid: GridSpec,
) -> np.ndarray:
    """(B, S, S) float32 patch [dy, dx] around `center_xy` (B, 2); off-grid cells read 0."""
    check_patch_cells(patch_cells)
    stack = _as_stack(maps)
    map_index = np.ascontiguousarray(map_index, dtype=np.int64)
    out = np.empty((len(map_index), patch_cells, patch_cells), MAP_DTYPE)
    _read_patch_kernel(stack, map_index, np.ascontiguousarray(center_xy, dtype=np.int64),
                       grid.n_cells_x, grid.n_cells_y, out)
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _read_patch_kernel(stack: np.ndarray, map_index: np.ndarray, center: np.ndarray,
                       nx: int, ny: int, out: np.ndarray) -> None:
    # Every hello sent reads one (half of the swarm each second): a loop, not index arrays.
    for b in range(map_index.shape[0]):
        read_patch_one(stack[map_index[b]], center[b, 0], center[b, 1], nx, ny, out[b])


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def read_patch_one(grid_map: np.ndarray, cx: int, cy: int, nx: int, ny: int,
                   out: np.ndarray) -> None:
    """The (S, S) patch of one map around cell (cx, cy) into `out`; off-grid cells read 0."""
    size = out.shape[0]
    r = size // 2
    for dy in range(size):
        y = cy + dy - r
        for dx in range(size):
            x = cx + dx - r
            inside = 0 <= x < nx and 0 <= y < ny
            out[dy, dx] = grid_map[y + BORDER, x + BORDER] if inside else 0.0


def check_pheromone(values: np.ndarray, what: str) -> None:
    """ValueError unless every value is a pheromone level: finite and in [0, 1]. The maps
    hold nothing else (a deposit saturates at 1), so a value from outside (a hello) that is
    not one is refused whole rather than clamped: it cannot be a real map's."""
    if values.size and not (values.min() >= 0.0 and values.max() <= 1.0):  # NaN fails too
        flat = np.asarray(values).ravel()
        bad = int(np.nonzero(~((flat >= 0.0) & (flat <= 1.0)))[0][0])
        raise ValueError(f"{what}: value {float(flat[bad])} at flat index {bad} is not a "
                         "pheromone level (finite, in [0, 1])")


def _merge_inputs(maps: np.ndarray, map_index: np.ndarray, values: np.ndarray,
                  which: np.ndarray | None, checked: bool, what: str
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(map stack, values, map_index, which) as the merge kernels take them, checked."""
    stack = _as_stack(maps)
    values = np.ascontiguousarray(values, dtype=MAP_DTYPE)
    if not checked:
        check_pheromone(values, what)
    map_index = np.ascontiguousarray(map_index, dtype=np.int64)
    which = (np.arange(len(map_index), dtype=np.int64) if which is None
             else np.ascontiguousarray(which, dtype=np.int64))
    if which.shape != map_index.shape:
        raise ValueError(f"{what}: map_index and which differ in length")
    return stack, values, map_index, which


def merge_patches(
    maps: np.ndarray, map_index: np.ndarray, center_xy: np.ndarray, patches: np.ndarray,
    grid: GridSpec, which: np.ndarray | None = None, checked: bool = False,
) -> None:
    """Element-wise max of patches (S, P, P) centred at `center_xy` (S, 2) into maps, in
    place: map `map_index[i]` takes patch `which[i]` (default: patch i). Several patches may
    target the same map. Cells of a patch off the grid are ignored, so whatever a sender put
    there never enters the grid. ValueError for a value that is not in [0, 1] (NaN, inf, 2),
    unless `checked`: the caller has checked them already (Agents.receive does).
    """
    stack, patches, map_index, which = _merge_inputs(maps, map_index, patches, which,
                                                     checked, "merge_patches")
    _merge_kernel(stack, map_index, np.ascontiguousarray(center_xy, dtype=np.int64), patches,
                  which, grid.n_cells_x, grid.n_cells_y)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _merge_kernel(stack: np.ndarray, map_index: np.ndarray, center: np.ndarray,
                  patches: np.ndarray, which: np.ndarray, nx: int, ny: int) -> None:
    # Every delivered hello of a batch lands here (tens of thousands per second of a large
    # swarm); a loop avoids building and scattering index arrays for each of them.
    for d in range(map_index.shape[0]):
        s = which[d]
        merge_patch_one(stack[map_index[d]], patches[s], center[s, 0], center[s, 1], nx, ny)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def merge_patch_one(grid_map: np.ndarray, patch: np.ndarray, cx: int, cy: int, nx: int,
                    ny: int) -> None:
    """Element-wise max of one (S, S) patch centred at cell (cx, cy) into one map; cells of
    the patch off the grid are ignored."""
    size = patch.shape[0]
    r = size // 2
    for dy in range(size):
        y = cy + dy - r
        if y < 0 or y >= ny:
            continue
        for dx in range(size):
            x = cx + dx - r
            if x < 0 or x >= nx:
                continue
            v = patch[dy, dx]
            if v > grid_map[y + BORDER, x + BORDER]:
                grid_map[y + BORDER, x + BORDER] = v


def merge_whole(
    maps: np.ndarray, map_index: np.ndarray, others: np.ndarray, which: np.ndarray | None = None,
    checked: bool = False,
) -> None:
    """Element-wise max of whole interiors `others` (S, H, W) into maps, in place: map
    `map_index[i]` takes `others[which[i]]` (default: i). For the authors' variant that
    exchanges whole maps (patch size 0). ValueError for a value that is not in [0, 1],
    unless `checked` (the caller has checked them already).
    """
    stack, others, map_index, which = _merge_inputs(maps, map_index, others, which, checked,
                                                    "merge_whole")
    if others.shape[1:] != (stack.shape[1] - 2 * BORDER, stack.shape[2] - 2 * BORDER):
        raise ValueError(f"merge_whole: maps of shape {others.shape[1:]} do not fit the grid")
    _merge_whole_kernel(stack, map_index, others, which)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _merge_whole_kernel(stack: np.ndarray, map_index: np.ndarray, others: np.ndarray,
                        which: np.ndarray) -> None:
    # In delivery order: a map merged into twice takes both, as the loop of np.maximum did.
    height, width = others.shape[1], others.shape[2]
    for d in range(map_index.shape[0]):
        grid_map = stack[map_index[d]]
        other = others[which[d]]
        for y in range(height):
            for x in range(width):
                v = other[y, x]
                if v > grid_map[y + BORDER, x + BORDER]:
                    grid_map[y + BORDER, x + BORDER] = v
