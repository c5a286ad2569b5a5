"""Distance-weighted connectivity (eqs. 7-8) and the network measures built on true links."""

from __future__ import annotations

import math

import numba
import numpy as np

from .radio import within


def gamma(distance_m: np.ndarray, tx_m: float) -> np.ndarray:
    """Distance-weighted connectivity gamma_uv (eq. 7) of distances (any shape); see
    `gamma_at`."""
    d = np.asarray(distance_m, dtype=np.float64)
    flat = np.ascontiguousarray(d).reshape(-1)
    out = np.empty_like(flat)
    _gamma_kernel(flat, float(tx_m), out)
    return out.reshape(d.shape)


@numba.njit(cache=True, nogil=True)
def gamma_at(distance_m: float, tx_m: float) -> float:
    """gamma_uv (eq. 7): 1 up to 0.6 Tx, then 2.5 (1 - d / Tx) down to 0 at Tx, 0 beyond.
    The taper is >= 1 exactly where d <= 0.6 Tx and <= 0 where d >= Tx, so clipping it to
    [0, 1] is eq. 7."""
    return min(max(2.5 * (1.0 - distance_m / tx_m), 0.0), 1.0)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _gamma_kernel(d: np.ndarray, tx_m: float, out: np.ndarray) -> None:
    for i in range(d.shape[0]):
        out[i] = gamma_at(d[i], tx_m)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def degree_one(px: float, py: float, neighbor: np.ndarray, valid: np.ndarray,
               tx_m: float) -> float:
    """K (eq. 8) at point (px, py) against neighbours (M, 2) where `valid` (M,): gamma
    summed in table-slot order, so the value is the same on every machine."""
    k = 0.0
    for j in range(neighbor.shape[0]):
        if valid[j]:
            dx, dy = px - neighbor[j, 0], py - neighbor[j, 1]
            k += gamma_at(math.sqrt(dx * dx + dy * dy), tx_m)
    return k


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _degree_kernel(p: np.ndarray, q: np.ndarray, valid: np.ndarray, tx_m: float,
                   out: np.ndarray) -> None:
    for b in range(p.shape[0]):
        for i in range(p.shape[1]):
            out[b, i] = degree_one(p[b, i, 0], p[b, i, 1], q[b], valid[b], tx_m)


def degree_at(
    point_enu_m: np.ndarray, neighbor_enu_m: np.ndarray, neighbor_valid: np.ndarray, tx_m: float
) -> np.ndarray:
    """Distance-weighted degree K (eq. 8) of a UAV placed at each point.

    point_enu_m (B, K, 2): e.g. the 5 candidate waypoints; neighbor_enu_m (B, M, 2): the
    neighbours' advertised next waypoints; neighbor_valid (B, M): table entries that count.
    Returns (B, K).
    """
    p = np.ascontiguousarray(point_enu_m, dtype=np.float64)
    q = np.ascontiguousarray(neighbor_enu_m, dtype=np.float64)
    out = np.empty(p.shape[:2])
    _degree_kernel(p, q, np.ascontiguousarray(neighbor_valid, dtype=np.bool_), float(tx_m),
                   out)
    return out


def adjacency(pos_enu_m: np.ndarray, tx_m: float) -> np.ndarray:
    """Links (..., N, N) between UAVs no further apart than Tx (radio's range rule: squared
    distances, inclusive); no self-links."""
    pos = np.asarray(pos_enu_m, dtype=np.float64)
    n = pos.shape[-2]
    flat = np.ascontiguousarray(pos).reshape(-1, n, 2)
    links = np.empty((flat.shape[0], n, n), np.bool_)
    _adjacency_kernel(flat, float(tx_m), links)
    return links.reshape(*pos.shape[:-2], n, n)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _adjacency_kernel(pos: np.ndarray, tx_m: float, links: np.ndarray) -> None:
    # Every sample of the batch's metrics (each run's N x N graph): a loop instead of an
    # (R, N, N, 2) difference array.
    n = pos.shape[1]
    for g in range(pos.shape[0]):
        for u in range(n):
            links[g, u, u] = False
            for v in range(u + 1, n):
                linked = within(pos[g, u, 0] - pos[g, v, 0], pos[g, u, 1] - pos[g, v, 1], tx_m)
                links[g, u, v] = linked
                links[g, v, u] = linked


def component_labels(links: np.ndarray) -> np.ndarray:
    """Connected-component label of every node (..., N): the smallest node index in it.

    One compiled search per graph of the batch (a component is labelled from its smallest
    node, visited first); links are read as a symmetric boolean adjacency.
    """
    links = np.asarray(links, dtype=bool)
    n = links.shape[-1]
    flat = np.ascontiguousarray(links).reshape(-1, n, n)
    labels = np.empty(flat.shape[:2], np.int64)
    _labels_kernel(flat, labels)
    return labels.reshape(links.shape[:-1])


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _labels_kernel(links: np.ndarray, labels: np.ndarray) -> None:
    n = links.shape[1]
    stack = np.empty(n, np.int64)
    for g in range(links.shape[0]):
        labels[g, :] = -1
        for root in range(n):  # ascending: each component is reached first at its minimum
            if labels[g, root] >= 0:
                continue
            labels[g, root] = root
            top = 0
            stack[top] = root
            top += 1
            while top > 0:
                top -= 1
                u = stack[top]
                for v in range(n):
                    if links[g, u, v] and labels[g, v] < 0:
                        labels[g, v] = root
                        stack[top] = v
                        top += 1


def n_components(links: np.ndarray) -> np.ndarray:
    """Number of connected components (NCC sample) of each graph (...,)."""
    labels = component_labels(links)
    n = labels.shape[-1]
    return (labels == np.arange(n)).sum(axis=-1)


def mean_degree(links: np.ndarray) -> np.ndarray:
    """Average number of links per UAV (ANC sample) of each graph (...,)."""
    links = np.asarray(links, dtype=bool)
    return links.sum(axis=(-2, -1)) / links.shape[-1]


def with_node(pos_enu_m: np.ndarray, node_enu_m: np.ndarray) -> np.ndarray:
    """Positions (..., N, 2) with one more node (a base station) appended as node N."""
    pos = np.asarray(pos_enu_m, dtype=np.float64)
    extra = np.broadcast_to(np.asarray(node_enu_m, dtype=np.float64), (*pos.shape[:-2], 1, 2))
    return np.concatenate([pos, extra], axis=-2)


def base_station_fraction(pos_enu_m: np.ndarray, base_enu_m: np.ndarray,
                          tx_m: float) -> np.ndarray:
    """Fraction of the N UAVs (..., N, 2) with a multi-hop path to the base station at
    `base_enu_m`, on the true-position graph (a link when no further apart than Tx): the
    base-station connectivity of BS-CAP (Devaraju, Ihler, Kumar 2024), one sample (...,)."""
    pos = np.asarray(pos_enu_m, dtype=np.float64)
    n = pos.shape[-2]
    labels = component_labels(adjacency(with_node(pos, base_enu_m), tx_m))
    return (labels[..., :n] == labels[..., n:]).sum(axis=-1) / n


def hops_from(links: np.ndarray, source: int) -> np.ndarray:
    """Hop count (..., G) of every node from node `source` over links (..., G, G);
    G (more than any path) where unreachable. Breadth-first, all graphs at once."""
    links = np.asarray(links, dtype=bool)
    g = links.shape[-1]
    dist = np.full(links.shape[:-1], g, dtype=np.int64)
    dist[..., source] = 0
    for _ in range(g):
        step = np.where(links, dist[..., None, :] + 1, g).min(axis=-1)
        new = np.minimum(dist, step)
        if np.array_equal(new, dist):
            break
        dist = new
    return dist
