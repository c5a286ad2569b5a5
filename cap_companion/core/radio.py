"""The simulated radio's rule, shared by the batch simulator and the live companion's radio
model: a hello is delivered when sender and receiver are within Tx (inclusive, on squared
distances) and the keyed loss draw of (sender, receiver, the sender's hello seq) is at least
the loss probability."""

from __future__ import annotations

import numba
import numpy as np

from . import draws


@numba.njit(cache=True, nogil=True)
def within(dx_m: float, dy_m: float, tx_m: float) -> bool:
    """The range rule itself, for compiled code: two points (dx_m, dy_m) apart are linked
    when no further apart than Tx, on squared distances, inclusive."""
    return dx_m * dx_m + dy_m * dy_m <= tx_m * tx_m


def in_range(a_enu_m: tuple[float, float] | np.ndarray, b_enu_m: tuple[float, float] | np.ndarray,
             tx_m: float) -> bool:
    """True when points a and b (east, north) are no further apart than Tx."""
    return bool(within(float(a_enu_m[0]) - float(b_enu_m[0]),
                        float(a_enu_m[1]) - float(b_enu_m[1]), float(tx_m)))


def in_range_rows(a_enu_m: np.ndarray, b_enu_m: np.ndarray, tx_m: float) -> np.ndarray:
    """(K,) row k of points a (K, 2) is no further than Tx from row k of points b (K, 2)."""
    a = np.ascontiguousarray(a_enu_m, dtype=np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(b_enu_m, dtype=np.float64).reshape(-1, 2)
    out = np.empty(a.shape[0], np.bool_)
    _in_range_kernel(a, b, float(tx_m), out)
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _in_range_kernel(a: np.ndarray, b: np.ndarray, tx_m: float, out: np.ndarray) -> None:
    for k in range(a.shape[0]):
        out[k] = within(a[k, 0] - b[k, 0], a[k, 1] - b[k, 1], tx_m)


def links(pos_enu_m: np.ndarray, senders: np.ndarray, n_uavs: int, tx_m: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """Every (sender, receiver) pair within Tx, among swarms of `n_uavs` consecutive rows of
    `pos_enu_m` (B, 2): (index into `senders`, receiver row). `senders` must be in ascending
    row order. Pairs come swarm by swarm, receiver by receiver, then by sender: what a
    receiver merges arrives together, while its map and table are in cache (the merge and
    the table update give the same result in any order). A UAV never receives its own
    hello."""
    pos = np.ascontiguousarray(pos_enu_m, dtype=np.float64)
    senders = ascending_rows(senders, "radio.links")
    out_sender = np.empty(len(senders) * n_uavs, np.int64)
    out_receiver = np.empty(len(senders) * n_uavs, np.int64)
    count = links_into(pos, senders, int(n_uavs), float(tx_m), out_sender, out_receiver)
    return out_sender[:count], out_receiver[:count]


def ascending_rows(senders: np.ndarray, what: str) -> np.ndarray:
    """`senders` as C-contiguous int64 rows, or ValueError (naming `what`) unless they
    ascend: the order `links` and `links_into` pair them in."""
    senders = np.ascontiguousarray(senders, dtype=np.int64)
    if senders.size > 1 and not (np.diff(senders) > 0).all():
        raise ValueError(f"{what}: senders must be in ascending row order")
    return senders


@numba.njit(cache=True, nogil=True)
def links_into(pos, senders, n_uavs, tx_m, out_sender, out_receiver) -> int:
    """`links` for compiled callers: the pairs into the out arrays (room for
    len(senders) * n_uavs), their count returned; `senders` ascending, not checked."""
    count = 0
    first_sender = 0
    while first_sender < senders.shape[0]:
        # The senders of one swarm are consecutive: [first_sender, end).
        first = (senders[first_sender] // n_uavs) * n_uavs
        end = first_sender
        while end < senders.shape[0] and senders[end] < first + n_uavs:
            end += 1
        for r in range(first, first + n_uavs):
            for i in range(first_sender, end):
                s = senders[i]
                if r != s and within(pos[s, 0] - pos[r, 0], pos[s, 1] - pos[r, 1], tx_m):
                    out_sender[count] = i
                    out_receiver[count] = r
                    count += 1
        first_sender = end
    return count


def loss_draws(
    key: np.ndarray, sender_id: np.ndarray, receiver_id: np.ndarray, n_uavs: int,
    seq: np.ndarray,
) -> np.ndarray:
    """Uniform [0, 1) loss draws of hello `seq` of each sender at each receiver (broadcast)."""
    pair = np.asarray(sender_id, dtype=np.int64) * n_uavs + np.asarray(receiver_id, np.int64)
    return draws.uniform(key, draws.STREAM_HELLO_LOSS, pair, seq)


def survives(draw: np.ndarray, loss_probability: float) -> np.ndarray:
    """True where a hello is not lost."""
    return np.asarray(draw) >= loss_probability
