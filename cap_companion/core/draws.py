"""Counter-based random draws: a uniform number from (key, stream, counter) alone.

Every random choice of the models (tie-breaks, hello loss, Rossler start points) is a pure
function of the run's key, what the draw is for, which UAV draws, and how many draws that UAV
made before. So a run gives the same result whether it is simulated alone, in a batch of 30,
on one worker or on eight, and the live companion reproduces the batch simulator's draws.
The mixer is SplitMix64 (Steele, Lea, Flood 2014), applied twice.
"""

from __future__ import annotations

import numba
import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)

# Streams: one per purpose, so adding a new kind of draw never shifts the others.
STREAM_TIE_BREAK = 1
STREAM_HELLO_LOSS = 2
STREAM_ROSSLER_START = 3
STREAM_START_JITTER = 4


@numba.njit(cache=True, nogil=True)
def _mix(z: np.uint64) -> np.uint64:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _uniform_kernel(key: np.ndarray, stream: np.uint64, uav: np.ndarray, counter: np.ndarray,
                    out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i] = uniform_one(key[i], stream, uav[i], counter[i])


@numba.njit(cache=True, nogil=True)
def uniform_one(key: np.uint64, stream: np.uint64, uav: np.uint64, counter: np.uint64) -> float:
    """The draw of `uniform` for one (key, stream, uav, counter), from compiled code."""
    # uint64 arithmetic wraps, as the mixer needs.
    z = key ^ (stream * _GOLDEN)
    z = _mix(z + uav * _GOLDEN)
    z = _mix(z + (counter + np.uint64(1)) * _GOLDEN)
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


def run_key(seed: int) -> np.uint64:
    """64-bit key of a run from its integer seed (via numpy's SeedSequence)."""
    state = np.random.SeedSequence(int(seed)).generate_state(2, dtype=np.uint32)
    return np.uint64((int(state[0]) << 32) | int(state[1]))


def uniform(
    key: np.ndarray | np.uint64, stream: int, uav: np.ndarray | int, counter: np.ndarray | int
) -> np.ndarray:
    """Uniform float64 in [0, 1) for each broadcast (key, uav, counter) of a stream."""
    arrays = [np.asarray(key, dtype=np.uint64), np.asarray(uav).astype(np.uint64, copy=False),
              np.asarray(counter).astype(np.uint64, copy=False)]
    shape = arrays[0].shape
    if not (arrays[1].shape == shape and arrays[2].shape == shape):
        shape = np.broadcast_shapes(*(a.shape for a in arrays))
        arrays = [np.broadcast_to(a, shape) for a in arrays]
    flat = [np.ascontiguousarray(a).reshape(-1) for a in arrays]
    out = np.empty(flat[0].shape[0])
    _uniform_kernel(flat[0], np.uint64(stream), flat[1], flat[2], out)
    return out.reshape(shape) if shape else out[0]
