"""How much a second worker gives on this host: the same compiled compute (the batch's map
step on maps that fit in L2, so memory is not what is measured) timed in one process, then
in two at once. On a machine with two real cores two workers do 2x the work; on this VM it
has been seen anywhere from 1.0x to 2.0x within one session (the two vCPUs share a core
with whatever else the host runs), which is why the batch figures are compared as ratios
measured in the same run.

    .venv/bin/python benchmarks/host_probe.py
Prints the figures and, last, one JSON line. Other benchmarks import `pair_speedup`.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from cap_companion.core import pheromone
from cap_companion.core.params import SwarmParams


def _work(steps: int) -> float:
    """Seconds for `steps` map steps of 20 maps (0.3 MB: inside one core's L2)."""
    sw = SwarmParams()
    maps = pheromone.new_maps((20,), sw.grid)
    pheromone.interior(maps)[:] = np.random.default_rng(1).random(
        pheromone.interior(maps).shape, np.float32)
    pheromone.evaporate_diffuse(maps, sw.pheromone, 1)  # compiled before the clock starts
    t0 = time.perf_counter()
    for k in range(steps):
        pheromone.evaporate_diffuse(maps, sw.pheromone, k + 1)
    return time.perf_counter() - t0


def pair_speedup(steps: int = 20000) -> dict[str, float]:
    """{single_s, pair_s, pair_speedup}: one process alone, then two at once (the slower
    of the two); the speedup is the work of two over the time of the pair, against one."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_work, [10, 10])  # start-up and compilation outside the figures
        single_s = pool.apply(_work, (steps,))
        pair_s = max(pool.map(_work, [steps, steps]))
    return {"single_s": round(single_s, 3), "pair_s": round(pair_s, 3),
            "pair_speedup": round(2.0 * single_s / pair_s, 2)}


def main() -> int:
    result = pair_speedup()
    print(f"one process {result['single_s']:.2f} s, two at once {result['pair_s']:.2f} s: "
          f"two workers give {result['pair_speedup']:.2f}x one")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
