"""The decision record (`/uavK/decision`): the one definition of what a live decision logs
and of how replay turns a record back into the decision's inputs.

A record holds what the decision was made from (`inputs`: position, course, the autopilot's
loiter radius and bank limit, the draw counters, the neighbours it used; `map_window`: the
map cells it could read) and what it chose (P', K, alpha, W, the choice, the next cell and
waypoint). `written(...)` builds it in the companion; `situation(...)` rebuilds the rules
and the `Observation` from it for `cap-replay check`, `whatif` and `rerun`, through the
same core constructors the companion decided with (`core.agent.observe`,
`core.agent.decision_rules`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .core import pheromone
from .core.agent import Agents, decision_rules, observe
from .core.mobility import Decision, DecisionRules, Observation
from .core.params import SwarmParams

# Fields of a record that the decision computed (the rest are its inputs).
RESULT_FIELDS = ("base_cell", "heading_bin", "candidates", "valid", "look_ahead", "degree",
                 "alpha", "weight", "choice", "next_cell", "next_wp_enu_m", "rho",
                 "chaos_index_after")


def _list(a: np.ndarray) -> list:
    return np.asarray(a).tolist()


def map_window(agents: Agents, row: int, dec: Decision, i: int = 0) -> dict[str, Any]:
    """The map cells a decision can read: a square of radius hop + 1 around its base cell."""
    r = agents.rules.hop_cells + 1
    cx, cy = (int(v) for v in dec.base_cell[i])
    size = 2 * r + 1
    values = pheromone.read_patch(agents.maps, np.array([row]), np.array([[cx, cy]]), size,
                                  agents.swarm.grid)[0]
    return {"center": [cx, cy], "size": size, "values": values.tolist()}


def inputs(agents: Agents, row: int, t_s: float, pos_enu_m: np.ndarray, course_deg: float,
           loiter_radius_m: float | None, bank_limit_deg: float | None,
           decisions_before: int, chaos_index_before: int) -> dict[str, Any]:
    """What row `row` of `agents` decided from at `t_s`: the neighbours it held as valid,
    and its draw counters as they were before `Agents.decide` advanced them."""
    valid = agents.neighbor_valid(np.array([row]), t_s)[0]
    return {
        "pos_enu_m": _list(pos_enu_m), "course_deg": float(course_deg),
        "loiter_radius_m": loiter_radius_m, "bank_limit_deg": bank_limit_deg,
        "decisions_before": int(decisions_before), "chaos_index": int(chaos_index_before),
        "neighbors": [{"id": int(j), "next_wp_enu_m": _list(agents.nbr_wp[row, j]),
                       "pos_enu_m": _list(agents.nbr_pos[row, j]),
                       "heading_deg": float(agents.nbr_heading[row, j])}
                      for j in np.nonzero(valid)[0]],
    }


def written(t_s: float, dec: Decision, i: int, window: dict[str, Any],
            inputs: dict[str, Any]) -> dict[str, Any]:
    """The record of decision row `i` of `dec`, made at `t_s` from `inputs` and `window`."""
    return {
        "t_s": t_s,
        "base_cell": _list(dec.base_cell[i]), "heading_bin": int(dec.heading_bin[i]),
        "candidates": _list(dec.candidate_cells[i]), "valid": _list(dec.valid[i]),
        "look_ahead": _list(dec.look_ahead[i]), "degree": _list(dec.degree[i]),
        "alpha": _list(dec.alpha[i]), "weight": _list(dec.weight[i]),
        "choice": int(dec.choice[i]), "next_cell": _list(dec.next_cell[i]),
        "next_wp_enu_m": _list(dec.next_wp_enu_m[i]), "rho": float(dec.rho[i]),
        "chaos_index_after": int(dec.chaos_index[i]),
        "inputs": inputs, "map_window": window,
    }


@dataclass(frozen=True)
class Situation:
    """A logged decision's inputs, ready for `core.mobility.decide`."""

    rules: DecisionRules
    obs: Observation


class RecordError(ValueError):
    """A decision record that cannot be read back (names the field)."""


def situation(rec: dict[str, Any], swarm: SwarmParams, speed_m_s: float, n_uavs: int,
              run_key: np.uint64, uav_id: int) -> Situation:
    """The rules and Observation of a logged decision, as its UAV had them: the logged map
    window in an otherwise empty map (the decision reads nothing else), the neighbours it
    held valid, its draw counters."""
    try:
        inp, win = rec["inputs"], rec["map_window"]
        # Records from before the autopilot's loiter radius was logged: the rule they were
        # made with (no radius).
        _, rules = decision_rules(swarm, speed_m_s, inp.get("loiter_radius_m"),
                                  inp.get("bank_limit_deg"))
        grid = swarm.grid
        maps = pheromone.new_maps((1,), grid)
        pheromone.merge_patches(maps, np.array([0]), np.array([win["center"]]),
                                np.array([win["values"]], dtype=np.float32), grid)
        nbr_pos = np.zeros((1, n_uavs, 2))
        nbr_wp = np.zeros((1, n_uavs, 2))
        nbr_heading = np.zeros((1, n_uavs))
        valid = np.zeros((1, n_uavs), bool)
        for nb in inp["neighbors"]:
            j = int(nb["id"])
            if not 0 <= j < n_uavs:
                raise RecordError(f"neighbour id {j} outside the swarm of {n_uavs}")
            nbr_pos[0, j], nbr_wp[0, j] = nb["pos_enu_m"], nb["next_wp_enu_m"]
            nbr_heading[0, j] = nb["heading_deg"]
            valid[0, j] = True
        obs = observe(np.array([inp["pos_enu_m"]], np.float64),
                      np.array([inp["course_deg"]], np.float64), maps, np.array([0]), nbr_pos,
                      nbr_wp, nbr_heading, valid, np.array([run_key], np.uint64),
                      np.array([uav_id]), np.array([inp["decisions_before"]]),
                      np.array([inp["chaos_index"]]))
    except (KeyError, TypeError, IndexError) as exc:
        raise RecordError(f"decision record at t_s={rec.get('t_s')}: missing or malformed "
                          f"field {exc}") from None
    return Situation(rules, obs)


def result_fields(dec: Decision, i: int = 0) -> dict[str, Any]:
    """The result fields of decision row `i`, as a record spells them."""
    rec = written(0.0, dec, i, {}, {})
    return {k: rec[k] for k in RESULT_FIELDS}
