"""BS-CAP (Devaraju, Ihler, Kumar, IEEE TAES 60(6), 2024): CAP that keeps a multi-hop route
to a base station. Follows the heuristic of the authors' BSCAP_mobility_model/pheromone.py
(`decide_3d` with MOBILILTY_MODEL_TYPE 'BSCAP', `alpha_func_BSCAP`, `base_station_connected`,
`connected_to_BS`); our reading, not their code:

- K_i as CAP (eq. 8), alpha_i = K/beta up to beta, 1 up to K = 3, falling by 1/3 per unit
  of K to 1/3 at K = 5 and 1/3 beyond (crowding is discouraged); W_i = alpha_i (1 - P'_i).
- A candidate is *routed* when the UAV placed there has a multi-hop path to the base
  station over the graph of the neighbours' advertised next waypoints (the base station
  at its fixed position). If some candidates are routed, only they count (W of the others
  is 0). If none is: a UAV that has a route now (the graph of the neighbours' advertised
  positions and its own) flies toward it, to the candidate nearest the base station when
  it links to it directly, else to the candidate nearest the next hop's advertised next
  waypoint (next hop: the lowest-numbered table neighbour one hop nearer the base
  station, where the authors take networkx's first shortest path). With no route at all,
  W stays as above.

What a UAV knows is its neighbour table: under the default radio channel it holds only
UAVs heard directly, so a route is only seen through them; the authors' code gives every
UAV every other UAV's hello (`swarm.hello.channel: global`), and their "now" graph uses true
positions where we use the advertised ones.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import connectivity
from .grid import cell_center_m

if TYPE_CHECKING:
    from .mobility import DecisionRules, Observation


def alpha(degree: np.ndarray, beta: float) -> np.ndarray:
    """BS-CAP's alpha of the distance-weighted degree K (`alpha_func_BSCAP`)."""
    k = np.asarray(degree, dtype=np.float64)
    return np.where(k <= beta, k / beta,
                    np.where(k <= 3.0, 1.0, np.where(k <= 5.0, 1.0 - (k - 3.0) / 3.0, 1.0 / 3.0)))


def _graph_nodes(table_enu_m: np.ndarray, own_enu_m: np.ndarray,
                 base_enu_m: np.ndarray) -> np.ndarray:
    """Nodes (..., M + 2, 2): the M table slots, the UAV itself (node M), the base (M + 1)."""
    own = np.asarray(own_enu_m, dtype=np.float64)[..., None, :]
    table = np.broadcast_to(table_enu_m, (*own.shape[:-2], *np.shape(table_enu_m)[-2:]))
    return connectivity.with_node(np.concatenate([table, own], axis=-2), base_enu_m)


def _links(nodes: np.ndarray, table_valid: np.ndarray, tx_m: float) -> np.ndarray:
    """Adjacency of graph nodes with the table slots that are not valid cut off."""
    links = connectivity.adjacency(nodes, tx_m)
    ok = np.concatenate([table_valid, np.ones((*table_valid.shape[:-1], 2), bool)], axis=-1)
    return links & ok[..., :, None] & ok[..., None, :]


def routed(candidates_enu_m: np.ndarray, nbr_next_wp_enu_m: np.ndarray,
           nbr_valid: np.ndarray, base_enu_m: np.ndarray, tx_m: float) -> np.ndarray:
    """(B, K): the UAV at each candidate (B, K, 2) has a multi-hop path to the base station
    over the neighbours' advertised next waypoints (B, M, 2) (`base_station_connected`)."""
    m = nbr_valid.shape[-1]
    nodes = _graph_nodes(nbr_next_wp_enu_m[:, None], candidates_enu_m, base_enu_m)
    valid = np.broadcast_to(np.asarray(nbr_valid, bool)[:, None, :],
                            (*candidates_enu_m.shape[:-1], m))
    labels = connectivity.component_labels(_links(nodes, valid, tx_m))
    return labels[..., m] == labels[..., m + 1]


def weights(beta: float, rules: DecisionRules, obs: Observation, cells: np.ndarray,
            look: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, alpha, W) of BS-CAP for the candidate cells (B, 5, 2); `look` is P' as CAP uses it
    (NaN where a candidate is not valid)."""
    base = np.asarray(rules.base_station_enu_m, dtype=np.float64)
    centers = cell_center_m(cells, rules.grid)
    nbr_valid = np.asarray(obs.nbr_valid, dtype=bool)
    degree = connectivity.degree_at(centers, obs.nbr_next_wp_enu_m, nbr_valid, rules.tx_m)
    a = alpha(degree, beta)
    weight = a * (1.0 - look)
    valid = np.isfinite(look)
    ok = routed(centers, obs.nbr_next_wp_enu_m, nbr_valid, base, rules.tx_m) & valid
    some = ok.any(axis=-1)
    weight = np.where(some[:, None], np.where(ok, weight, 0.0), weight)
    lost = np.nonzero(~some)[0]
    if lost.size == 0:
        return degree, a, weight
    # No candidate keeps a route: a UAV routed now heads back along its route.
    m = nbr_valid.shape[-1]
    nodes = _graph_nodes(obs.nbr_pos_enu_m[lost], obs.pos_enu_m[lost], base)
    links = _links(nodes, nbr_valid[lost], rules.tx_m)
    hops = connectivity.hops_from(links, m + 1)
    own_hops = hops[:, m]
    routed_now = own_hops <= m + 1
    direct = own_hops == 1
    # Next hop: the lowest-numbered table neighbour linked to us one hop nearer the base.
    nearer = links[:, m, :m] & (hops[:, :m] == (own_hops - 1)[:, None])
    next_hop = np.argmax(nearer, axis=-1)
    target = np.where(direct[:, None], base,
                      np.asarray(obs.nbr_next_wp_enu_m)[lost, next_hop])
    d = np.hypot(*(centers[lost] - target[:, None, :]).transpose(2, 0, 1))
    d = np.where(valid[lost], d, np.inf)
    pick = np.argmin(d, axis=-1)
    toward = np.zeros((lost.size, d.shape[-1]))
    toward[np.arange(lost.size), pick] = 1.0
    weight[lost] = np.where(routed_now[:, None], toward, weight[lost])
    return degree, a, weight
