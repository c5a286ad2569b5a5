"""Memory bandwidth of this machine (STREAM-style copy and triad on arrays far larger than
the caches, one thread) against what the batch simulator's pheromone step achieves (eqs. 2-3
over runs x UAVs maps of 62 x 62 float32 cells, in place: one read and one write of every
cell per step). The ratio says how far the map step is from the memory limit. The same step
on 20 maps (0.3 MB, inside one core's L2) says how much of its time is memory at all: when
the two take about as long per map, the step is bound by its arithmetic, not by memory.

    .venv/bin/python benchmarks/bench_memory.py [--maps 600] [--repeat 5]
Prints the figures and, last, one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cap_companion.core import pheromone
from cap_companion.core.params import SwarmParams


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _copy(dst: np.ndarray, src: np.ndarray) -> None:
    for i in range(src.shape[0]):
        dst[i] = src[i]


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _triad(dst: np.ndarray, a: np.ndarray, b: np.ndarray, s: np.float32) -> None:
    for i in range(a.shape[0]):
        dst[i] = a[i] + s * b[i]


def best_s(fn, repeat: int) -> float:
    fn()  # compile / fault the pages in
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def stream(mib: int, repeat: int) -> tuple[float, float, float]:
    """(copy, triad, numpy copy) GB/s on float32 arrays of `mib` MiB each."""
    n = mib * (1 << 20) // 4
    a = np.ones(n, np.float32)
    b = np.full(n, 2.0, np.float32)
    c = np.zeros(n, np.float32)
    copy_s = best_s(lambda: _copy(c, a), repeat)
    triad_s = best_s(lambda: _triad(c, a, b, np.float32(3.0)), repeat)
    numpy_copy_s = best_s(lambda: np.copyto(c, a), repeat)
    # copy reads a and writes c; triad reads a and b and writes c.
    return (2 * a.nbytes / copy_s / 1e9, 3 * a.nbytes / triad_s / 1e9,
            2 * a.nbytes / numpy_copy_s / 1e9)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stream-mib", type=int, default=256, help="size of each STREAM array")
    ap.add_argument("--maps", type=int, default=600, help="maps per step (30 runs x 20 UAVs)")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    copy_gb_s, triad_gb_s, numpy_copy_gb_s = stream(args.stream_mib, args.repeat)

    sw = SwarmParams()
    maps = pheromone.new_maps((args.maps,), sw.grid)
    rng = np.random.default_rng(1)
    pheromone.interior(maps)[:] = rng.random(pheromone.interior(maps).shape, np.float32)

    def steps() -> None:
        for k in range(args.steps):
            pheromone.evaporate_diffuse(maps, sw.pheromone, k + 1)

    step_s = best_s(steps, args.repeat) / args.steps
    step_gb_s = 2 * maps.nbytes / step_s / 1e9  # each cell read once and written once
    cells_per_s = maps.size / step_s
    l2_maps = maps[:20].copy()

    def l2_steps() -> None:
        for k in range(args.steps * 20):
            pheromone.evaporate_diffuse(l2_maps, sw.pheromone, k + 1)

    l2_map_us = best_s(l2_steps, args.repeat) / (args.steps * 20) / 20 * 1e6
    map_us = step_s / args.maps * 1e6
    print(f"STREAM copy (numba, 1 thread) {copy_gb_s:.1f} GB/s, numpy copy "
          f"{numpy_copy_gb_s:.1f} GB/s, triad {triad_gb_s:.1f} GB/s")
    print(f"map step: {args.maps} maps of {maps.shape[1]}x{maps.shape[2]} float32 "
          f"({maps.nbytes / 1e6:.1f} MB) in {step_s * 1e3:.2f} ms: {step_gb_s:.1f} GB/s, "
          f"{cells_per_s / 1e9:.2f} G cells/s = {step_gb_s / copy_gb_s:.0%} of copy bandwidth")
    print(f"per map: {map_us:.2f} us with {args.maps} maps, {l2_map_us:.2f} us with 20 maps "
          "in L2")
    print(json.dumps({
        "stream_copy_gb_s": round(copy_gb_s, 2), "stream_triad_gb_s": round(triad_gb_s, 2),
        "numpy_copy_gb_s": round(numpy_copy_gb_s, 2), "maps": args.maps,
        "maps_mb": round(maps.nbytes / 1e6, 2), "map_step_ms": round(step_s * 1e3, 3),
        "map_step_gb_s": round(step_gb_s, 2), "map_step_cells_per_s": round(cells_per_s),
        "map_step_fraction_of_copy": round(step_gb_s / copy_gb_s, 3),
        "map_step_us_per_map": round(map_us, 3), "l2_map_step_us_per_map": round(l2_map_us, 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
