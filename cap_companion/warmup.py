"""Compile the core's numba loops once, before a launcher starts many processes that use them.

numba caches compiled code on disk, but a cold cache (a fresh install, or an edited core)
makes every process compile the same loops at once: 20 companions on two cores, each
compiling for a minute, miss the launcher's start deadline. A tiny batch run here compiles
(or loads) them at normal priority first; the companions then load them from the cache.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .core.mobility import Model


def warm_compiled_core(model: Model | None = None) -> float:
    """Wall seconds it took: well under a second when the cache is warm. `model` (default
    CAP): the model the processes will fly, whose decision loop is compiled too."""
    t0 = time.monotonic()
    # Imported here: the launcher needs none of this unless it warms.
    from .batch import world
    from .core.mobility import CapModel

    # Two UAVs for 20 s: every tick, hello, decision and flight loop runs at least once,
    # step by step as the live companion calls them (not the batch's compiled loop, which
    # no companion runs and which a batch compiles on first use).
    scenario = world.Scenario(model=model or CapModel(2.0), n_uavs=2, duration_s=20.0)
    world.World(scenario, [1]).run(compiled=False)
    return time.monotonic() - t0
