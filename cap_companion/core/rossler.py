"""Chaotic numbers rho_n for CACOC from the first-return map of the Rossler attractor.

The Rossler system dx/dt = -y - z, dy/dt = x + a y, dz/dt = b + z (x - c), with
(a, b, c) = (0.432, 2, 4) by default, has a single-band chaotic attractor. On the Poincare
half-plane {y = y_-, x < x_-} through the inner fixed point (x_-, y_-), crossed downward, the
successive crossings x_n obey a unimodal first-return map that covers the whole band.
rho_n is x_n normalised to [0, 1] by the band's extent.

We integrate a bundle of orbits once per process (classic RK4), drop a transient, and lay the
orbits' crossing sequences end to end into one table of 2**17 values. A UAV reads the table from
a seeded offset, one value per decision, so its rho_n are successive returns of a true orbit of
the flow: deterministic, aperiodic, with the map's (non-uniform) invariant density. Iterating a
tabulated 1-D fit of the map instead was tried and rejected: the fit has stable periodic
windows that the flow does not, and orbits collapsed onto a 34-cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

SEQUENCE_LENGTH = 2**17
_N_ORBITS = 1024
_STEP = 0.04
_TRANSIENT_RETURNS = 16


@dataclass(frozen=True)
class RosslerParams:
    a: float = 0.432
    b: float = 2.0
    c: float = 4.0

    def __post_init__(self) -> None:
        if self.a <= 0 or self.c * self.c <= 4.0 * self.a * self.b:
            raise ValueError("rossler: need a > 0 and c^2 > 4ab (two fixed points)")


def _rhs(s: np.ndarray, p: RosslerParams) -> np.ndarray:
    x, y, z = s
    return np.stack([-y - z, x + p.a * y, p.b + z * (x - p.c)])


@lru_cache(maxsize=4)
def chaotic_sequence(params: RosslerParams = RosslerParams()) -> np.ndarray:
    """The table of rho_n in [0, 1] (read-only, length SEQUENCE_LENGTH)."""
    per_orbit = SEQUENCE_LENGTH // _N_ORBITS
    wanted = per_orbit + _TRANSIENT_RETURNS
    # Start points on a ring around the attractor: the table depends on the parameters only.
    # The C library's sin and cos (math), not numpy's: numpy's own SIMD versions differ
    # between CPUs, and the table (with every CACOC2 run) would with them.
    phase = np.linspace(0.0, 2.0 * math.pi, _N_ORBITS, endpoint=False)
    radius = np.array([3.0 + 0.5 * math.sin(7.0 * p) for p in phase])
    s = np.stack([radius * np.array([math.cos(p) for p in phase]),
                  radius * np.array([math.sin(p) for p in phase]), np.full(_N_ORBITS, 0.05)])
    x_fp = (params.c - math.sqrt(params.c**2 - 4.0 * params.a * params.b)) / 2.0
    y_fp = -x_fp / params.a
    returns = np.full((_N_ORBITS, wanted), np.nan)
    count = np.zeros(_N_ORBITS, dtype=np.int64)
    h = _STEP
    # Each loop turn takes about 6 time units; bound the work in case a parameter set has
    # no chaotic attractor.
    for _ in range(int(wanted * 12.0 / h)):
        k1 = _rhs(s, params)
        k2 = _rhs(s + 0.5 * h * k1, params)
        k3 = _rhs(s + 0.5 * h * k2, params)
        k4 = _rhs(s + h * k3, params)
        new = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        hit = (s[1] > y_fp) & (new[1] <= y_fp) & (new[0] < x_fp) & (count < wanted)
        if hit.any():
            i = np.nonzero(hit)[0]
            w = (s[1, i] - y_fp) / (s[1, i] - new[1, i])
            returns[i, count[i]] = s[0, i] + w * (new[0, i] - s[0, i])
            count[i] += 1
            if (count >= wanted).all():
                break
        s = new
    if not (count >= wanted).all() or not np.isfinite(s).all():
        raise ValueError("rossler: these parameters give no bounded chaotic orbit")
    x = returns[:, _TRANSIENT_RETURNS:].reshape(-1)
    rho = (x - x.min()) / (x.max() - x.min())
    rho.setflags(write=False)
    return rho


def rho_at(index: np.ndarray, params: RosslerParams = RosslerParams()) -> np.ndarray:
    """rho at sequence positions `index` (wrapping around the table)."""
    seq = chaotic_sequence(params)
    return seq[np.mod(np.asarray(index, dtype=np.int64), seq.size)]
