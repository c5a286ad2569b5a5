"""What a UAV's companion does, for a batch of UAVs at once: the one implementation of the
per-UAV behaviour that the batch simulator (B = runs x UAVs) and the live companion (B = 1)
both drive. Harnesses only supply positions, time and the radio; everything a UAV decides,
stores and sends is here.

Events, in the order a harness applies them within one instant:
  tick(t)        every pheromone step (1 s): eqs. 2-3 + re-scan, then collision avoidance;
  compose(rows)  UAVs whose hello phase falls on this tick build their hello;
  receive(...)   hellos that reached a UAV: stale/duplicate check, patch merge, table entry;
  decide(t)      UAVs whose decision is due pick their next waypoint;
  move(t, pos)   new positions: a UAV entering a cell deposits and counts an entry.
The batch takes tick, compose and receive of a lossless radio as one compiled pass,
tick_and_exchange(t), with the same result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from . import draws, pheromone, radio, rossler
from .collision import authors_escape_waypoints, escape_one, velocity_one
from .grid import N_CANDIDATES, cell_center_m, cell_index, cell_of, keep_on_map_one
from .mobility import (
    Cacoc2Model,
    CapModel,
    Decision,
    DecisionRules,
    Model,
    Observation,
    RepelModel,
    cacoc2_row,
    candidates_row,
    cap_row,
    circled_radius_m,
    decide,
    decide_all_headings,
    decision_due,
    due_row,
)
from .params import SwarmParams


def _finite(what: str, values: np.ndarray) -> np.ndarray:
    """`values` as float64, or ValueError naming the first that is NaN or infinite: a
    position or time that is not finite would turn into an arbitrary cell index."""
    arr = np.asarray(values, dtype=np.float64)
    if not _all_finite(arr.reshape(-1)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"{what}{list(map(int, bad))} is {arr[tuple(bad)]}, not finite")
    return arr


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _all_finite(values: np.ndarray) -> bool:
    # One pass and no temporary: the batch checks its positions every physics step.
    n_bad = 0
    for v in values:
        n_bad += not math.isfinite(v)
    return n_bad == 0


@dataclass(frozen=True)
class HelloBatch:
    """Hellos of S senders, as arrays (the wire record is cap_companion.hello.Hello)."""

    uav_id: np.ndarray  # (S,) int
    seq: np.ndarray  # (S,) int
    t_s: np.ndarray  # (S,)
    pos_enu_m: np.ndarray  # (S, 2)
    course_deg: np.ndarray  # (S,)
    speed_m_s: np.ndarray  # (S,)
    next_wp_enu_m: np.ndarray  # (S, 2)
    patch_center: np.ndarray  # (S, 2) int cell
    patch: np.ndarray  # (S, P, P) float32, or (S, H, W) whole maps

    def take(self, index: np.ndarray) -> HelloBatch:
        return HelloBatch(*(getattr(self, f)[index] for f in self.__dataclass_fields__))


def observe(
    pos_enu_m: np.ndarray, course_deg: np.ndarray, maps: np.ndarray, map_index: np.ndarray,
    nbr_pos_enu_m: np.ndarray, nbr_next_wp_enu_m: np.ndarray, nbr_heading_deg: np.ndarray,
    nbr_valid: np.ndarray, key: np.ndarray, uav_id: np.ndarray, decisions_before: np.ndarray,
    chaos_index: np.ndarray,
) -> Observation:
    """What B deciding UAVs read: the one construction of a decision's Observation, used by
    `Agents.decide` (batch and live) and by replay from a logged decision
    (cap_companion/decision_log.py). The tie-break draw is keyed by (run key, UAV, number of
    decisions it made before)."""
    return Observation(
        pos_enu_m=np.asarray(pos_enu_m, np.float64), heading_deg=np.asarray(course_deg,
                                                                           np.float64),
        maps=maps, map_index=np.asarray(map_index, np.int64),
        nbr_pos_enu_m=nbr_pos_enu_m, nbr_next_wp_enu_m=nbr_next_wp_enu_m,
        nbr_heading_deg=nbr_heading_deg, nbr_valid=nbr_valid,
        tie_draw=np.atleast_1d(draws.uniform(key, draws.STREAM_TIE_BREAK, uav_id,
                                             decisions_before)),
        chaos_index=np.asarray(chaos_index, np.int64),
    )


def decision_rules(swarm: SwarmParams, speed_m_s: float, loiter_radius_m: float | None,
                   bank_limit_deg: float | None) -> tuple[float | None, DecisionRules]:
    """(the radius targets are really circled at, the decision rules) for UAVs at
    `speed_m_s` whose autopilots report this loiter radius and bank limit."""
    circled = circled_radius_m(loiter_radius_m, speed_m_s, bank_limit_deg)
    return circled, swarm.rules(speed_m_s, circled)


class Agents:
    """Mutable state of B UAVs of swarms of `n_slots` UAVs (ids 0..n_slots-1).

    `uav_id` and `key` (the run's draw key) identify each UAV; B UAVs may belong to different
    runs (the batch simulator) or be one live UAV.
    """

    def __init__(
        self, swarm: SwarmParams, model: Model, speed_m_s: float, n_slots: int,
        uav_id: np.ndarray, key: np.ndarray, pos_enu_m: np.ndarray,
        loiter_radius_m: float | None = None, bank_limit_deg: float | None = None,
    ) -> None:
        self.swarm, self.model, self.speed_m_s, self.n_slots = swarm, model, speed_m_s, n_slots
        # How the vehicles' autopilots fly a waypoint: circled at their loiter radius, or
        # wider where they cannot turn that tight (None: flown through). It sets the reach
        # radius and the hop (Timing).
        self.loiter_radius_m, self.rules = decision_rules(swarm, speed_m_s, loiter_radius_m,
                                                          bank_limit_deg)
        loiter_radius_m = self.loiter_radius_m
        self.reach_m = swarm.timing.reach_m(loiter_radius_m)
        self.uav_id = np.asarray(uav_id, dtype=np.int64)
        self.key = np.asarray(key, dtype=np.uint64)
        b = self.B = len(self.uav_id)
        self.rows = np.arange(b)
        self.timeout_s = swarm.timing.timeout_s(speed_m_s)
        self.escape_m = swarm.escape_distance_m(speed_m_s, loiter_radius_m)
        grid = swarm.grid
        pos = np.array(pos_enu_m, dtype=np.float64).reshape(b, 2)

        self.maps = pheromone.new_maps((b,), grid)
        self.cell = cell_of(pos, grid)
        self.entries = np.zeros(b, np.int64)
        self.waypoint = pos.copy()
        self.wp_cell = self.cell.copy()
        self.origin = pos.copy()
        self.t_decided = np.full(b, -np.inf)
        self.decisions = np.zeros(b, np.int64)
        self.escapes = np.zeros(b, np.int64)
        # Rows whose next decision is the all-headings rule (start or border, params.py).
        self.heading_pending = np.full(b, swarm.start.first_decision == "all_headings")
        # Rows that got an escape waypoint at the last tick: the authors' rule skips their
        # reach test in that step.
        self.escaped_now = np.zeros(b, dtype=bool)
        # Rows given an escape (authors' rule) or an all-headings waypoint since the harness
        # last looked: the authors' vehicle faces those at once (`airspace` and state 1 reset
        # its turn countdown; a model's own decision does not).
        self.face_now = np.zeros(b, dtype=bool)
        self._no_skip = np.zeros(b, dtype=bool)
        # Outputs of the compiled CAP / repel decision, one row per deciding UAV: rows,
        # base cell, heading bin, candidate cells, valid, P', K, alpha, W, choice.
        k = N_CANDIDATES
        self._cap_buffers = (
            np.empty(b, np.int64), np.empty((b, 2), np.int64), np.empty(b, np.int64),
            np.empty((b, k, 2), np.int64), np.empty((b, k), np.bool_),
            *(np.empty((b, k)) for _ in range(4)), np.empty(b, np.int64))
        # and CACOC2's: next cell, next waypoint, rho.
        self._cacoc2_buffers = (np.empty((b, 2), np.int64), np.empty((b, 2)), np.empty(b))
        if isinstance(model, Cacoc2Model):
            u = draws.uniform(self.key, draws.STREAM_ROSSLER_START, self.uav_id, 0)
            self.chaos_index = (u * rossler.SEQUENCE_LENGTH).astype(np.int64)
        else:
            self.chaos_index = np.zeros(b, np.int64)

        # Hello phase: each UAV sends on its own whole second of the period, so the hellos
        # of a swarm are spread out rather than synchronised.
        self.hello_slots = max(1, round(swarm.hello.period_s / swarm.pheromone.step_s))
        u = draws.uniform(self.key, draws.STREAM_START_JITTER, self.uav_id, 2)
        self.hello_slot = (u * self.hello_slots).astype(np.int64)
        if swarm.hello.phase == "synchronous":
            self.hello_slot[:] = 0
        self.hello_seq = np.zeros(b, np.int64)
        self._slot_rows = [np.nonzero(self.hello_slot == s)[0] for s in range(self.hello_slots)]

        # Neighbour tables: [row, sender id].
        n = n_slots
        self.nbr_pos = np.zeros((b, n, 2))
        self.nbr_wp = np.zeros((b, n, 2))
        self.nbr_heading = np.zeros((b, n))
        self.nbr_vel = np.zeros((b, n, 2))
        self.nbr_stamp = np.full((b, n), -np.inf)
        self.nbr_seq = np.full((b, n), -1, np.int64)
        self.not_self = self.uav_id[:, None] != np.arange(n)[None, :]
        self.tick_index = 0
        self._cap_args = self._bind_cap_kernel_args()
        self._cacoc2_args = self._bind_cacoc2_kernel_args()
        self.move(pos, force=True)

    # --- what the UAV knows -------------------------------------------------------------

    def neighbor_valid(self, rows: np.ndarray, t_s: float) -> np.ndarray:
        """(len(rows), n_slots): entries heard within the neighbour timeout, not self."""
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        out = np.empty((rows.shape[0], self.n_slots), np.bool_)
        _neighbor_valid_kernel(rows, self.nbr_stamp, t_s - self.swarm.hello.neighbor_timeout_s,
                               self.uav_id, out)
        return out

    # --- events -------------------------------------------------------------------------

    def tick(self, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> np.ndarray:
        """One pheromone step and a collision check. Returns the rows that got an escape
        waypoint (the harness commands them)."""
        sw = self.swarm
        if self.tick_index > 0:
            pheromone.step_and_scan(self.maps, sw.pheromone, self.tick_index, self.cell,
                                    sw.grid)
        self.tick_index += 1
        return self._avoid_collisions(t_s, pos_enu_m, vel_enu_m_s)

    def tick_and_exchange(
        self, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray,
        course_deg: np.ndarray, speed_m_s: np.ndarray, tx_m: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`tick`, then `exchange` of the hellos of `hello_rows()`, with the same result, in
        one compiled pass that steps each swarm's maps and then exchanges its hellos while
        those maps are still in cache (a batch's maps are not: 15 KB each, 300 of them per
        worker). Returns (escaped rows, senders, each sender's deliveries).

        The collision check runs first here: it reads only positions and the neighbour
        tables and writes only the escape bookkeeping (waypoint, wp_cell, origin,
        t_decided, escapes), none of which the map step reads (maps and cells), while the
        hellos it precedes in `tick` carry its waypoints."""
        pheromone.check_patch_cells(self.swarm.hello.patch_cells)  # before anything changes
        escaped = self._avoid_collisions(t_s, pos_enu_m, vel_enu_m_s)
        step_maps = self.tick_index > 0
        self.tick_index += 1
        senders = self.hello_rows()
        delivered = self._run_exchange(senders, t_s, pos_enu_m, course_deg, speed_m_s, tx_m,
                                       step_maps)
        return escaped, senders, delivered

    def _avoid_collisions(self, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray
                          ) -> np.ndarray:
        """The collision check of a tick; returns the rows given an escape waypoint."""
        sw = self.swarm
        if not sw.collision.enabled:
            return np.zeros(0, np.int64)
        if sw.collision.rule != "authors":
            return self._cpa_escapes(t_s, pos_enu_m, vel_enu_m_s)
        valid = self.neighbor_valid(self.rows, t_s)
        conflict, escape = authors_escape_waypoints(
            pos_enu_m, vel_enu_m_s, self.nbr_pos, self.nbr_vel, valid, sw.collision)
        self.escaped_now = conflict
        self.face_now |= conflict
        idx = np.nonzero(conflict)[0]
        if idx.size:
            _store_escapes_kernel(idx, escape, np.ascontiguousarray(pos_enu_m, np.float64),
                                  float(t_s), float(sw.grid.cell_size_m), self.waypoint,
                                  self.wp_cell, self.origin, self.t_decided, self.escapes)
        return idx

    def _cpa_escapes(self, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray
                     ) -> np.ndarray:
        """`collision.escape_waypoints` on the valid table entries, kept on the map and
        stored for the rows in conflict, in one compiled pass; returns those rows."""
        sw = self.swarm
        cp, grid = sw.collision, sw.grid
        rows = np.empty(self.B, np.int64)
        n = _cpa_escape_kernel(
            float(t_s), float(t_s - sw.hello.neighbor_timeout_s), self.uav_id,
            np.ascontiguousarray(pos_enu_m, dtype=np.float64),
            np.ascontiguousarray(vel_enu_m_s, dtype=np.float64), self.nbr_pos, self.nbr_vel,
            self.nbr_stamp, float(cp.buffer_m), float(cp.horizon_s), float(self.escape_m),
            *grid.on_map_bounds_m, float(grid.cell_size_m), self.waypoint, self.wp_cell,
            self.origin, self.t_decided, self.escapes, rows)
        return rows[:n]

    def hello_rows(self) -> np.ndarray:
        """Rows whose hello phase falls on the tick just taken."""
        return self._slot_rows[(self.tick_index - 1) % self.hello_slots]

    def compose(
        self, rows: np.ndarray, t_s: float, pos_enu_m: np.ndarray, course_deg: np.ndarray,
        speed_m_s: np.ndarray,
    ) -> HelloBatch:
        """The hellos of `rows` (positions etc. given for those rows); advances their seq."""
        grid = self.swarm.grid
        size = self.swarm.hello.patch_cells
        if size == 0:
            patch = pheromone.interior(self.maps)[rows].copy()
        else:
            patch = pheromone.read_patch(self.maps, rows, self.cell[rows], size, grid)
        batch = HelloBatch(
            uav_id=self.uav_id[rows], seq=self.hello_seq[rows].copy(),
            t_s=np.full(len(rows), float(t_s)), pos_enu_m=np.asarray(pos_enu_m, float),
            course_deg=np.asarray(course_deg, float), speed_m_s=np.asarray(speed_m_s, float),
            next_wp_enu_m=self.waypoint[rows].copy(), patch_center=self.cell[rows].copy(),
            patch=patch,
        )
        self.hello_seq[rows] += 1
        return batch

    def receive(
        self, rows: np.ndarray, hellos: HelloBatch, which: np.ndarray | None = None,
        merge: np.ndarray | None = None, checked: bool = False,
    ) -> np.ndarray:
        """Row rows[i] received hello which[i] of `hellos` (default: hello i). Newer hellos
        (by sender time, then seq) from other UAVs of the swarm are merged and stored;
        returns which deliveries were accepted. `merge` (bool per delivery, default all):
        which of them also carry the pheromone patch (hello.channel "global" delivers the
        table entry to every UAV but the patch only within range). Hellos with a value that
        is not finite, or a patch value outside [0, 1], are refused whole (ValueError),
        unless `checked`: the caller composed them itself from its own agents (the batch
        world), so they hold nothing else."""
        if not checked:
            # All checks before anything is stored: a refused batch changes nothing.
            for name in ("t_s", "pos_enu_m", "next_wp_enu_m", "course_deg", "speed_m_s"):
                _finite(f"hello {name}", getattr(hellos, name))
            pheromone.check_pheromone(np.asarray(hellos.patch), "hello patch")
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        which = (np.arange(len(rows), dtype=np.int64) if which is None
                 else np.ascontiguousarray(which, dtype=np.int64))
        ok = np.zeros(len(rows), dtype=np.bool_)
        _store_hellos(rows, which, np.ascontiguousarray(hellos.uav_id, dtype=np.int64),
                      np.ascontiguousarray(hellos.seq, dtype=np.int64),
                      np.ascontiguousarray(hellos.t_s, dtype=np.float64),
                      np.ascontiguousarray(hellos.pos_enu_m, dtype=np.float64),
                      np.ascontiguousarray(hellos.next_wp_enu_m, dtype=np.float64),
                      np.ascontiguousarray(hellos.course_deg, dtype=np.float64),
                      np.ascontiguousarray(hellos.speed_m_s, dtype=np.float64),
                      self.uav_id, self.nbr_stamp, self.nbr_seq, self.nbr_pos, self.nbr_wp,
                      self.nbr_heading, self.nbr_vel, ok)
        idx = np.nonzero(ok if merge is None else ok & merge)[0]
        if idx.size == 0:
            return ok
        if self.swarm.hello.patch_cells == 0:
            pheromone.merge_whole(self.maps, rows[idx], hellos.patch, which[idx], checked=True)
        else:
            pheromone.merge_patches(self.maps, rows[idx], hellos.patch_center, hellos.patch,
                                    self.swarm.grid, which[idx], checked=True)
        return ok

    def exchange(self, senders: np.ndarray, t_s: float, pos_enu_m: np.ndarray,
                 course_deg: np.ndarray, speed_m_s: np.ndarray, tx_m: float) -> np.ndarray:
        """The hellos of `senders` (ascending rows), delivered by true range among swarms of
        n_slots consecutive rows and received, in one compiled pass: the same as `compose`,
        `radio.links` and `receive` one after the other (a lossless radio, patches merged
        between UAVs in range), without their arrays. `pos_enu_m`, `course_deg` and
        `speed_m_s` are every row's. Returns the deliveries of each sender's hello."""
        pheromone.check_patch_cells(self.swarm.hello.patch_cells)  # not whole-map exchange
        return self._run_exchange(senders, t_s, pos_enu_m, course_deg, speed_m_s, tx_m, False)

    def _run_exchange(self, senders: np.ndarray, t_s: float, pos_enu_m: np.ndarray,
                      course_deg: np.ndarray, speed_m_s: np.ndarray, tx_m: float,
                      step_maps: bool) -> np.ndarray:
        """`exchange` (patch_cells checked by the caller), after the map step of the tick
        just counted when `step_maps`."""
        size = self.swarm.hello.patch_cells
        senders = radio.ascending_rows(senders, "the hello round")
        sw = self.swarm
        grid = sw.grid
        delivered = np.zeros(len(senders), np.int64)
        pair_room = len(senders) * self.n_slots
        a, k, flush = pheromone.step_constants(sw.pheromone, self.tick_index - 1)
        _tick_exchange_kernel(
            step_maps, a, k, flush,
            senders, float(t_s), np.ascontiguousarray(pos_enu_m, dtype=np.float64),
            np.ascontiguousarray(course_deg, dtype=np.float64),
            np.ascontiguousarray(speed_m_s, dtype=np.float64), self.n_slots, float(tx_m),
            pheromone.map_stack(self.maps), self.cell, self.waypoint, self.hello_seq,
            self.uav_id, grid.n_cells_x, grid.n_cells_y,
            np.empty((len(senders), size, size), pheromone.MAP_DTYPE), self.nbr_stamp,
            self.nbr_seq, self.nbr_pos, self.nbr_wp, self.nbr_heading, self.nbr_vel,
            np.empty(pair_room, np.int64), np.empty(pair_room, np.int64), delivered)
        return delivered

    def compiled_step_refusal(self) -> str | None:
        """Why `tick_at` and `decide_at` cannot stand for tick_and_exchange and decide on
        these agents (None: they can). They cover a lossless patch exchange with the CPA
        collision rule or none, CAP, repel or CACOC2 decisions at the position, no border
        rule and no all-headings start; the rest stays with the methods."""
        sw = self.swarm
        refusals = (
            (sw.hello.channel == "global", "global hello channel"),
            (sw.hello.chain_merge, "chain merge"),
            (sw.hello.patch_cells <= 0 or sw.hello.patch_cells % 2 == 0, "whole-map hellos"),
            (sw.collision.enabled and sw.collision.rule == "authors", "collision rule"),
            (sw.border.rule != "none", "border rule"),
            (bool(self.heading_pending.any()), "all-headings decision pending"),
            (sw.timing.predict_s > 0, "predicted position"),
            (not isinstance(self.model, CapModel | RepelModel | Cacoc2Model), "model"),
        )
        return next((why for refused, why in refusals if refused), None)

    def compiled_step_args(self) -> tuple:
        """What `tick_at` and `decide_at` take besides time, motion and the tick count, bound
        once (the agents' arrays are only ever updated in place): (collision, exchange,
        model kind, CAP / repel arguments, CACOC2 arguments, `move_at`'s). Only for agents
        `compiled_step_refusal` accepts (ValueError otherwise)."""
        why = self.compiled_step_refusal()
        if why is not None:
            raise ValueError(f"no compiled step for these agents ({why})")
        sw, grid = self.swarm, self.swarm.grid
        cp = sw.collision
        size = sw.hello.patch_cells
        slot_rows = np.full((self.hello_slots, max(len(r) for r in self._slot_rows)), -1,
                            np.int64)
        slot_count = np.zeros(self.hello_slots, np.int64)
        for slot, rows in enumerate(self._slot_rows):
            slot_rows[slot, :len(rows)] = rows
            slot_count[slot] = len(rows)
        most = slot_rows.shape[1]
        collision = (
            bool(cp.enabled), float(sw.hello.neighbor_timeout_s), self.uav_id, self.nbr_pos,
            self.nbr_vel, self.nbr_stamp, float(cp.buffer_m), float(cp.horizon_s),
            float(self.escape_m), *grid.on_map_bounds_m, float(grid.cell_size_m),
            self.waypoint, self.wp_cell, self.origin, self.t_decided, self.escapes,
            np.empty(self.B, np.int64))
        exchange = (
            *pheromone.step_rates(sw.pheromone), slot_rows, slot_count, self.n_slots,
            pheromone.map_stack(self.maps), self.cell, self.waypoint, self.hello_seq,
            self.uav_id, grid.n_cells_x, grid.n_cells_y,
            np.empty((most, size, size), pheromone.MAP_DTYPE), self.nbr_stamp, self.nbr_seq,
            self.nbr_pos, self.nbr_wp, self.nbr_heading, self.nbr_vel,
            np.empty(most * self.n_slots, np.int64), np.empty(most * self.n_slots, np.int64),
            np.zeros(most, np.int64))
        tables, timing, rule, state = self._cap_args
        cap = (tables, timing, self._no_skip, rule, float(sw.hello.neighbor_timeout_s), state)
        c_timing, c_rule, c_state = self._cacoc2_args
        cacoc2 = (self.cell, self.wp_cell, c_timing, self._no_skip, c_rule,
                  float(sw.hello.neighbor_timeout_s), c_state)
        kind = DECIDE_CACOC2 if isinstance(self.model, Cacoc2Model) else DECIDE_CAP_OR_REPEL
        move = (float(grid.cell_size_m), grid.n_cells_x, grid.n_cells_y, self.cell,
                pheromone.map_stack(self.maps), self.entries, np.empty(self.B, np.int64))
        return collision, exchange, kind, cap, cacoc2, move

    def decide(
        self, t_s: float, pos_enu_m: np.ndarray, course_deg: np.ndarray,
        vel_enu_m_s: np.ndarray | None = None, record: bool = True,
    ) -> tuple[np.ndarray, Decision | None]:
        """Decisions of the UAVs that are due; returns (rows, decision for those rows), the
        decision None when no row decided or `record` is off (the batch needs only the new
        waypoints). `vel_enu_m_s` is needed only for `timing.predict_s` > 0."""
        pos_enu_m = _finite("pos_enu_m", pos_enu_m)
        course_deg = np.ascontiguousarray(course_deg, dtype=np.float64)
        sw = self.swarm
        tm = sw.timing
        probe = pos_enu_m
        if tm.predict_s > 0:
            if vel_enu_m_s is None:
                raise ValueError("timing.predict_s > 0 needs the UAVs' velocities")
            probe = pos_enu_m + np.asarray(vel_enu_m_s) * tm.predict_s
        # Rows that may not take a model decision now: those pending the all-headings rule,
        # and (authors' collision rule) those given an escape waypoint at this tick.
        pending = self.heading_pending
        skip = pending if pending.any() or sw.border.rule != "none" else None
        if sw.collision.rule == "authors":
            skip = self.escaped_now if skip is None else skip | self.escaped_now
            self.escaped_now = np.zeros(self.B, dtype=bool)
        rows_h = np.nonzero(pending)[0] if skip is not None else self.rows[:0]
        if sw.border.rule == "all_headings":
            # Flagged now, decided at the next step (the authors' state 1).
            grid, m = sw.grid, sw.border.buffer_m
            near = ((probe[:, 0] < m) | (probe[:, 1] < m)
                    | (probe[:, 0] > grid.width_m - m) | (probe[:, 1] > grid.height_m - m))
            self.heading_pending = near & ~pending
        elif rows_h.size:
            self.heading_pending = np.zeros(self.B, dtype=bool)
        if isinstance(self.model, CapModel | RepelModel):
            idx, dec = self._decide_due_cap_or_repel(t_s, probe, pos_enu_m, course_deg, skip,
                                                     record)
        elif isinstance(self.model, Cacoc2Model):
            idx, dec = self._decide_due_cacoc2(t_s, probe, pos_enu_m, course_deg, skip, record)
        else:
            due = decision_due(probe, self.cell, self.waypoint, self.wp_cell,
                               t_s - self.t_decided, self.reach_m, self.timeout_s,
                               tm.cell_entry_trigger)
            if skip is not None:
                due &= ~skip
            idx = np.nonzero(due)[0]
            dec = self._decide_rows(t_s, idx, pos_enu_m, course_deg)
        # Pending rows are never due (skip holds them), so the two sets never overlap and
        # neither decision sees the other's.
        dec_h = self._decide_rows(t_s, rows_h, pos_enu_m, course_deg, all_headings=True)
        if rows_h.size == 0:
            return idx, dec
        if idx.size == 0:
            return rows_h, dec_h
        both = None if dec is None else _concat_decisions(dec_h, dec)
        return np.concatenate([rows_h, idx]), both

    def _decide_rows(self, t_s: float, idx: np.ndarray, pos_enu_m: np.ndarray,
                     course_deg: np.ndarray, all_headings: bool = False) -> Decision | None:
        """Decisions of rows `idx` by the all-headings rule or the model (mobility.decide),
        stored as the rows' new waypoints."""
        if idx.size == 0:
            return None
        obs = self._observe(t_s, idx, pos_enu_m, course_deg)
        if all_headings:
            dec = decide_all_headings(self.rules, obs)
            self.face_now[idx] = True
        else:
            dec = decide(self.model, self.rules, obs)
        _store_decisions(np.ascontiguousarray(idx, np.int64),
                         np.ascontiguousarray(dec.next_cell, np.int64),
                         np.ascontiguousarray(dec.next_wp_enu_m, np.float64), pos_enu_m,
                         float(t_s), self.waypoint, self.wp_cell, self.origin, self.t_decided,
                         self.decisions)
        self.chaos_index[idx] = dec.chaos_index
        return dec

    def _observe(self, t_s: float, idx: np.ndarray, pos_enu_m: np.ndarray,
                 course_deg: np.ndarray) -> Observation:
        return observe(pos_enu_m[idx], course_deg[idx], self.maps, idx, self.nbr_pos[idx],
                       self.nbr_wp[idx], self.nbr_heading[idx], self.neighbor_valid(idx, t_s),
                       self.key[idx], self.uav_id[idx], self.decisions[idx],
                       self.chaos_index[idx])

    def _decide_due_cap_or_repel(
        self, t_s: float, probe_enu_m: np.ndarray, pos_enu_m: np.ndarray,
        course_deg: np.ndarray, skip: np.ndarray | None, record: bool,
    ) -> tuple[np.ndarray, Decision | None]:
        """The due rows (decision_due at `probe_enu_m`, less `skip`) decided by CAP or the
        repel model and stored, in one compiled pass over the agents' own tables. The same
        row functions as decision_due, mobility.decide and _decide_rows (due_row,
        candidates_row, cap_row, uniform_one, entry_valid, store_decision_row), so it gives
        what those give for the same state."""
        grid = self.swarm.grid
        buf = self._cap_buffers
        tables, timing, rule, state = self._cap_args
        n = _cap_decide_kernel(
            np.ascontiguousarray(probe_enu_m, dtype=np.float64), pos_enu_m, course_deg,
            *tables, float(t_s), *timing, self._no_skip if skip is None else skip, *rule,
            t_s - self.swarm.hello.neighbor_timeout_s, *state)
        rows = buf[0][:n].copy()
        if not (record and n):
            return rows, None
        _, base, bins, cells, valid, look, degree, alpha, weight, choice = (
            a[:n].copy() for a in buf)
        next_cell = cells[np.arange(n), choice]
        return rows, Decision(
            base_cell=base, heading_bin=bins, candidate_cells=cells, valid=valid,
            look_ahead=look, degree=degree, alpha=alpha, weight=weight, choice=choice,
            next_cell=next_cell, next_wp_enu_m=cell_center_m(next_cell, grid),
            chaos_index=self.chaos_index[rows], rho=np.full(n, np.nan),
        )

    def _bind_cap_kernel_args(self) -> tuple[tuple, tuple, tuple, tuple]:
        """The CAP / repel kernel's arguments that are the same at every call (constants,
        and the agents' arrays, which are only ever updated in place), bound once:
        building them each step cost more than the kernel's pass over the rows not due."""
        rules, grid = self.rules, self.swarm.grid
        beta = float(self.model.beta) if isinstance(self.model, CapModel) else 0.0
        return (
            (self.cell, self.wp_cell),
            (self.reach_m, self.timeout_s, self.swarm.timing.cell_entry_trigger),
            (pheromone.map_stack(self.maps), rules.hop_cells, grid.n_cells_x,
             grid.n_cells_y, grid.cell_size_m, rules.candidates_off_map,
             float(rules.outside_pheromone), rules.outside_pheromone > 1.0,
             float(rules.tx_m), beta, self.nbr_wp, self.nbr_stamp),
            (self.uav_id, self.key, np.uint64(draws.STREAM_TIE_BREAK), self.waypoint,
             self.origin, self.t_decided, self.decisions, *self._cap_buffers))

    def _bind_cacoc2_kernel_args(self) -> tuple[tuple, tuple, tuple]:
        """`_bind_cap_kernel_args` for CACOC2's kernel. Any model gets them (the compiled
        step takes both kernels' arguments), with a one-entry sequence and no flocking
        where the model is not CACOC2: they are only read when it is."""
        model, rules, grid, tm = self.model, self.rules, self.swarm.grid, self.swarm.timing
        if isinstance(model, Cacoc2Model):
            chaos = (rossler.chaotic_sequence(model.rossler), float(model.flock_weight),
                     model.flock_force == "heading")
        else:
            # Read-only like the real table: the same types, so the compiled step that takes
            # both kernels' arguments is compiled once for every model.
            unused = np.zeros(1)
            unused.setflags(write=False)
            chaos = (unused, 0.0, False)
        return (
            (self.reach_m, self.timeout_s, tm.cell_entry_trigger),
            (pheromone.map_stack(self.maps), rules.hop_cells, grid.n_cells_x, grid.n_cells_y,
             grid.cell_size_m, rules.candidates_off_map, float(rules.outside_pheromone),
             *chaos, self.nbr_stamp),
            (self.uav_id, self.nbr_heading, self.nbr_pos, *grid.on_map_bounds_m,
             self.waypoint, self.origin, self.t_decided, self.decisions, self.chaos_index,
             *self._cap_buffers[:6], *self._cap_buffers[8:], *self._cacoc2_buffers))

    def _decide_due_cacoc2(
        self, t_s: float, probe_enu_m: np.ndarray, pos_enu_m: np.ndarray,
        course_deg: np.ndarray, skip: np.ndarray | None, record: bool,
    ) -> tuple[np.ndarray, Decision | None]:
        """`_decide_due_cap_or_repel` for CACOC2: the same due rows, decided by cacoc2_row
        (what mobility.decide runs) and stored, in one compiled pass."""
        rows, base, bins, cells, valid, look, _, _, weight, choice = self._cap_buffers
        next_cell, next_wp, rho = self._cacoc2_buffers
        timing, rule, state = self._cacoc2_args
        n = _cacoc2_decide_kernel(
            np.ascontiguousarray(probe_enu_m, dtype=np.float64), pos_enu_m, course_deg,
            self.cell, self.wp_cell, float(t_s), *timing, self._no_skip if skip is None else skip,
            *rule, t_s - self.swarm.hello.neighbor_timeout_s, *state)
        decided = rows[:n].copy()
        if not (record and n):
            return decided, None
        nan = np.full((n, N_CANDIDATES), np.nan)
        return decided, Decision(
            base_cell=base[:n].copy(), heading_bin=bins[:n].copy(),
            candidate_cells=cells[:n].copy(), valid=valid[:n].copy(), look_ahead=look[:n].copy(),
            degree=nan, alpha=nan.copy(), weight=weight[:n].copy(), choice=choice[:n].copy(),
            next_cell=next_cell[:n].copy(), next_wp_enu_m=next_wp[:n].copy(),
            chaos_index=self.chaos_index[decided], rho=rho[:n].copy(),
        )

    def move(self, pos_enu_m: np.ndarray, force: bool = False) -> np.ndarray:
        """New positions of all B UAVs. Those that entered a cell on the map (or all, with
        `force`) scan it: deposit 1 and count an entry. Returns those rows."""
        grid = self.swarm.grid
        pos = np.ascontiguousarray(_finite("pos_enu_m", pos_enu_m)).reshape(self.B, 2)
        rows = np.empty(self.B, np.int64)
        n = _move_kernel(pos, grid.cell_size_m, grid.n_cells_x, grid.n_cells_y, force,
                         self.cell, pheromone.map_stack(self.maps), self.entries, rows)
        return rows[:n]


def _concat_decisions(a: Decision, b: Decision) -> Decision:
    """Two decisions of different rows in one, candidate axes padded (invalid, NaN) to the
    wider of the two (all-headings decisions have 8 candidates, the models' 5)."""
    k = max(a.valid.shape[1], b.valid.shape[1])

    def pad(x: np.ndarray) -> np.ndarray:
        if x.shape[1] == k:
            return x
        fill = False if x.dtype == bool else (0 if x.dtype.kind == "i" else np.nan)
        extra = np.full((x.shape[0], k - x.shape[1], *x.shape[2:]), fill, dtype=x.dtype)
        return np.concatenate([x, extra], axis=1)

    per_candidate = {"candidate_cells", "valid", "look_ahead", "degree", "alpha", "weight"}
    return Decision(**{
        f: np.concatenate([pad(getattr(a, f)), pad(getattr(b, f))] if f in per_candidate
                          else [getattr(a, f), getattr(b, f)])
        for f in Decision.__dataclass_fields__
    })


@numba.njit(cache=True, boundscheck=False, nogil=True)
def entry_valid(stamp_s: float, fresh_after_s: float, own_id: int, slot: int) -> bool:
    """A neighbour-table entry counts: heard at or after `fresh_after_s` (now minus the
    neighbour timeout) and not the UAV's own slot."""
    return stamp_s >= fresh_after_s and slot != own_id


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _cpa_escape_kernel(t_s, fresh_after_s, own_id, pos, vel, nbr_pos, nbr_vel, stamp,
                       buffer_m, horizon_s, escape_m, low_m, east_max_m, north_max_m, cell_m,
                       waypoint, wp_cell, origin, t_decided, escapes, rows) -> int:
    # Every UAV against its table every second: the ages and validity escape_waypoints
    # takes as (B, M) arrays are made here one table row at a time.
    n_slots = stamp.shape[1]
    age, valid = np.empty(n_slots), np.empty(n_slots, np.bool_)
    n = 0
    for b in range(pos.shape[0]):
        for j in range(n_slots):
            valid[j] = entry_valid(stamp[b, j], fresh_after_s, own_id[b], j)
            age[j] = t_s - stamp[b, j]
        hit, ex, ey = escape_one(pos[b, 0], pos[b, 1], vel[b, 0], vel[b, 1], nbr_pos[b],
                                 nbr_vel[b], age, valid, buffer_m, horizon_s, escape_m)
        if not hit:
            continue
        ex, ey = keep_on_map_one(ex, ey, low_m, east_max_m, north_max_m)
        store_escape_one(b, ex, ey, pos, t_s, cell_m, waypoint, wp_cell, origin, t_decided,
                         escapes)
        rows[n] = b
        n += 1
    return n


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _store_escapes_kernel(rows, escape, pos, t_s, cell_m, waypoint, wp_cell, origin,
                          t_decided, escapes) -> None:
    for i in range(rows.shape[0]):
        b = rows[i]
        store_escape_one(b, escape[b, 0], escape[b, 1], pos, t_s, cell_m, waypoint, wp_cell,
                         origin, t_decided, escapes)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def store_escape_one(b, ex, ey, pos, t_s, cell_m, waypoint, wp_cell, origin, t_decided,
                     escapes) -> None:
    """Row b flies escape waypoint (ex, ey) from where it is now, as a decision taken at
    t_s (either collision rule)."""
    waypoint[b, 0], waypoint[b, 1] = ex, ey
    wp_cell[b, 0], wp_cell[b, 1] = cell_index(ex, cell_m), cell_index(ey, cell_m)
    origin[b, 0], origin[b, 1] = pos[b, 0], pos[b, 1]
    t_decided[b] = t_s
    escapes[b] += 1


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _neighbor_valid_kernel(rows, stamp, fresh_after_s, own_id, out) -> None:
    for i in range(rows.shape[0]):
        r = rows[i]
        for j in range(stamp.shape[1]):
            out[i, j] = entry_valid(stamp[r, j], fresh_after_s, own_id[r], j)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _row_due(r, skip, probe, cell, wp_cell, waypoint, t_s, t_decided, reach_m, timeout_s,
             cell_entry) -> bool:
    # What every model's compiled pass asks first of row r: is it due (and not skipped)?
    # Kept apart from _entries_and_candidates: with both in one helper, the CAP kernel
    # took 27 us instead of 7 for 300 UAVs with none due (most rows, every step).
    return not skip[r] and due_row(probe[r, 0], probe[r, 1], cell[r, 0], cell[r, 1],
                                   waypoint[r, 0], waypoint[r, 1], wp_cell[r, 0],
                                   wp_cell[r, 1], t_s - t_decided[r], reach_m, timeout_s,
                                   cell_entry)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _entries_and_candidates(r, n, pos, course_deg, nbr_stamp, fresh_after_s, uav_id, hop, nx,
                            ny, cell_m, off_map, nbr_valid, base, bins, cells,
                            valid) -> None:
    # Then, for a due row: its valid table entries into nbr_valid and its candidates into
    # output n.
    for j in range(nbr_stamp.shape[1]):
        nbr_valid[j] = entry_valid(nbr_stamp[r, j], fresh_after_s, uav_id[r], j)
    bins[n] = candidates_row(pos[r, 0], pos[r, 1], course_deg[r], hop, nx, ny, cell_m,
                             off_map, base[n], cells[n], valid[n])


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _cap_decide_kernel(probe, pos, course_deg, cell, wp_cell, t_s, reach_m, timeout_s,
                       cell_entry, skip, stack, hop, nx, ny, cell_m, off_map, outside,
                       clip_seen, tx_m, beta, nbr_wp, nbr_stamp, fresh_after_s, uav_id, key,
                       stream, waypoint, origin, t_decided, decisions, rows, base, bins,
                       cells, valid, look, degree, alpha, weight, choice) -> int:
    # Every row that is due decides on its own map (map index = row) and table, in row
    # order; outputs are per decision n. Returns how many decided.
    nbr_valid = np.empty(nbr_stamp.shape[1], np.bool_)
    n = 0
    for r in range(pos.shape[0]):
        if not _row_due(r, skip, probe, cell, wp_cell, waypoint, t_s, t_decided, reach_m,
                        timeout_s, cell_entry):
            continue
        _entries_and_candidates(r, n, pos, course_deg, nbr_stamp, fresh_after_s, uav_id, hop,
                                nx, ny, cell_m, off_map, nbr_valid, base, bins, cells, valid)
        draw = draws.uniform_one(key[r], stream, np.uint64(uav_id[r]), np.uint64(decisions[r]))
        c = cap_row(stack[r], cells[n], valid[n], nx, ny, cell_m, outside, clip_seen,
                    nbr_wp[r], nbr_valid, tx_m, beta, draw, look[n], degree[n], alpha[n],
                    weight[n])
        choice[n] = c
        x, y = cells[n, c, 0], cells[n, c, 1]
        store_decision_row(r, x, y, (x + 0.5) * cell_m, (y + 0.5) * cell_m, pos[r, 0],
                           pos[r, 1], t_s, waypoint, wp_cell, origin, t_decided, decisions)
        rows[n] = r
        n += 1
    return n


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _cacoc2_decide_kernel(probe, pos, course_deg, cell, wp_cell, t_s, reach_m, timeout_s,
                          cell_entry, skip, stack, hop, nx, ny, cell_m, off_map, outside,
                          sequence, flock_weight, flock_heading, nbr_stamp, fresh_after_s,
                          uav_id, nbr_heading, nbr_pos, low_m, east_max_m, north_max_m,
                          waypoint, origin, t_decided, decisions, chaos_index, rows, base,
                          bins, cells, valid, look, weight, choice, next_cell, next_wp,
                          rho) -> int:
    # As _cap_decide_kernel, with CACOC2's row: the waypoint is one hop along the flight
    # direction, kept on the map, and the UAV moves on along its chaotic sequence.
    nbr_valid = np.empty(nbr_stamp.shape[1], np.bool_)
    n = 0
    for r in range(pos.shape[0]):
        if not _row_due(r, skip, probe, cell, wp_cell, waypoint, t_s, t_decided, reach_m,
                        timeout_s, cell_entry):
            continue
        _entries_and_candidates(r, n, pos, course_deg, nbr_stamp, fresh_after_s, uav_id, hop,
                                nx, ny, cell_m, off_map, nbr_valid, base, bins, cells, valid)
        grid_map = stack[r]
        for i in range(cells.shape[1]):
            weight[n, i] = 0.0
            look[n, i] = (pheromone.look_ahead_at(grid_map, cells[n, i, 0], cells[n, i, 1], nx,
                                                  ny, outside) if valid[n, i] else np.nan)
        c, r_n, wx, wy, cx, cy = cacoc2_row(
            grid_map, cells[n], valid[n], nx, ny, cell_m, hop, low_m, east_max_m,
            north_max_m, sequence, chaos_index[r], pos[r, 0], pos[r, 1], flock_weight,
            flock_heading, nbr_valid, nbr_heading[r], nbr_pos[r], weight[n])
        for i in range(cells.shape[1]):
            if not valid[n, i]:
                weight[n, i] = np.nan
        choice[n], rho[n] = c, r_n
        next_cell[n, 0], next_cell[n, 1], next_wp[n, 0], next_wp[n, 1] = cx, cy, wx, wy
        store_decision_row(r, cx, cy, wx, wy, pos[r, 0], pos[r, 1], t_s, waypoint, wp_cell,
                           origin, t_decided, decisions)
        chaos_index[r] += 1
        rows[n] = r
        n += 1
    return n


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _store_decisions(idx, next_cell, next_wp, pos, t_s, waypoint, wp_cell, origin, t_decided,
                     decisions) -> None:
    for n in range(idx.shape[0]):
        r = idx[n]
        store_decision_row(r, next_cell[n, 0], next_cell[n, 1], next_wp[n, 0], next_wp[n, 1],
                           pos[r, 0], pos[r, 1], t_s, waypoint, wp_cell, origin, t_decided,
                           decisions)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def store_decision_row(r, cell_x, cell_y, wp_x_m, wp_y_m, x_m, y_m, t_s, waypoint, wp_cell,
                       origin, t_decided, decisions) -> None:
    """Row r decided at (x_m, y_m) and time t_s: it flies to (wp_x_m, wp_y_m) in cell
    (cell_x, cell_y) from there, and has made one decision more."""
    waypoint[r, 0], waypoint[r, 1] = wp_x_m, wp_y_m
    wp_cell[r, 0], wp_cell[r, 1] = cell_x, cell_y
    origin[r, 0], origin[r, 1] = x_m, y_m
    t_decided[r] = t_s
    decisions[r] += 1


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _store_hellos(rows, which, sender, seq, t_s, pos, wp, course, speed, own_id,
                  stamp, stored_seq, nbr_pos, nbr_wp, nbr_heading, nbr_vel, ok) -> None:
    # One delivery at a time, so that a hello is compared with whatever an earlier one of
    # the same call stored (duplicates in a batch of received datagrams).
    for i in range(rows.shape[0]):
        h = which[i]
        vel_e, vel_n = velocity_one(course[h], speed[h])
        ok[i] = store_hello_one(rows[i], sender[h], seq[h], t_s[h], pos[h, 0], pos[h, 1],
                                wp[h, 0], wp[h, 1], course[h], vel_e, vel_n, own_id, stamp,
                                stored_seq, nbr_pos, nbr_wp, nbr_heading, nbr_vel)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _tick_exchange_kernel(step_maps, a, k, flush, senders, t_s, pos, course, speed, n_uavs,
                          tx_m, stack, cell, waypoint, hello_seq, own_id, nx, ny, patches,
                          stamp, stored_seq, nbr_pos, nbr_wp, nbr_heading, nbr_vel,
                          pair_sender, pair_receiver, delivered) -> None:
    # Swarm by swarm (n_uavs consecutive rows; hellos never cross swarms): its maps
    # stepped, if due, then its hellos exchanged, so the patches are read from and merged
    # into maps the step has just brought into cache.
    row_sums = pheromone.new_row_sums(stack)
    first = 0
    for swarm_start in range(0, stack.shape[0], n_uavs):
        if step_maps:
            for m in range(swarm_start, min(swarm_start + n_uavs, stack.shape[0])):
                pheromone.step_scan_one(stack, m, row_sums, a, k, flush, cell, nx, ny)
        end = first
        while end < senders.shape[0] and senders[end] < swarm_start + n_uavs:
            end += 1
        if end > first:
            _exchange_rows(senders[first:end], t_s, pos, course, speed, n_uavs, tx_m, stack,
                           cell, waypoint, hello_seq, own_id, nx, ny, patches[first:end],
                           stamp, stored_seq, nbr_pos, nbr_wp, nbr_heading, nbr_vel,
                           pair_sender, pair_receiver, delivered[first:end])
        first = end


DECIDE_CAP_OR_REPEL, DECIDE_CACOC2 = 0, 1  # `decide_at`'s model kinds


@numba.njit(cache=True, boundscheck=False, nogil=True)
def tick_at(t_s, tick_index, pos, vel, course, speed, tx_m, collision, exchange):
    """Tick number `tick_index` (0 first) at t_s for compiled callers, with the arguments of
    `Agents.compiled_step_args`: what `tick_and_exchange` does (the CPA check, then each
    swarm's map step and hello round), through the same kernels. Returns (senders, each
    one's deliveries), views into the bound buffers."""
    (enabled, nbr_timeout_s, own_id, nbr_pos, nbr_vel, stamp, buffer_m, horizon_s, escape_m,
     low_m, east_max_m, north_max_m, cell_m, waypoint, wp_cell, origin, t_decided, escapes,
     escape_rows) = collision
    if enabled:
        _cpa_escape_kernel(t_s, t_s - nbr_timeout_s, own_id, pos, vel, nbr_pos, nbr_vel, stamp,
                           buffer_m, horizon_s, escape_m, low_m, east_max_m, north_max_m,
                           cell_m, waypoint, wp_cell, origin, t_decided, escapes, escape_rows)
    (a, k, slot_rows, slot_count, n_slots, stack, cell, waypoint, hello_seq, uav_id, nx, ny,
     patches, stamp, stored_seq, nbr_pos, nbr_wp, nbr_heading, nbr_vel, pair_sender,
     pair_receiver, delivered) = exchange
    slot = tick_index % slot_rows.shape[0]
    n = slot_count[slot]
    senders = slot_rows[slot, :n]
    delivered[:n] = 0
    _tick_exchange_kernel(tick_index > 0, a, k, pheromone.flush_at(tick_index), senders, t_s,
                          pos, course, speed, n_slots, tx_m, stack, cell, waypoint, hello_seq,
                          uav_id, nx, ny, patches[:n], stamp, stored_seq, nbr_pos, nbr_wp,
                          nbr_heading, nbr_vel, pair_sender, pair_receiver, delivered[:n])
    return senders, delivered[:n]


@numba.njit(cache=True, boundscheck=False, nogil=True)
def decide_at(t_s, pos, course, kind, cap, cacoc2) -> int:
    """The decisions due at t_s for compiled callers (`Agents.compiled_step_args`): what
    `decide` does for these agents, through the same kernels. Returns how many decided."""
    if kind == DECIDE_CACOC2:
        cell, wp_cell, timing, skip, rule, nbr_timeout_s, state = cacoc2
        return _cacoc2_decide_kernel(pos, pos, course, cell, wp_cell, t_s, *timing, skip,
                                     *rule, t_s - nbr_timeout_s, *state)
    tables, timing, skip, rule, nbr_timeout_s, state = cap
    return _cap_decide_kernel(pos, pos, course, *tables, t_s, *timing, skip, *rule,
                              t_s - nbr_timeout_s, *state)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def move_at(pos, move):
    """`Agents.move` (no force) for compiled callers: returns the rows that entered a cell
    on the map, a view into the bound buffer."""
    cell_m, nx, ny, cell, stack, entries, rows = move
    return rows[:_move_kernel(pos, cell_m, nx, ny, False, cell, stack, entries, rows)]


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def _exchange_rows(senders, t_s, pos, course, speed, n_uavs, tx_m, stack, cell, waypoint,
                   hello_seq, own_id, nx, ny, patches, stamp, stored_seq, nbr_pos, nbr_wp,
                   nbr_heading, nbr_vel, pair_sender, pair_receiver, delivered) -> None:
    # Every patch is read before any is merged, as compose does before receive: a sender
    # that also receives this round sends its map as it was.
    # A hello's velocity is made once per sender, not once per delivery: the same values
    # (velocity_one of what it carries), one sine and cosine per hello instead of per UAV
    # in range.
    velocity = np.empty((senders.shape[0], 2))
    for i in range(senders.shape[0]):
        s = senders[i]
        pheromone.read_patch_one(stack[s], cell[s, 0], cell[s, 1], nx, ny, patches[i])
        velocity[i, 0], velocity[i, 1] = velocity_one(course[s], speed[s])
    count = radio.links_into(pos, senders, n_uavs, tx_m, pair_sender, pair_receiver)
    for d in range(count):
        i, r = pair_sender[d], pair_receiver[d]
        s = senders[i]
        delivered[i] += 1
        if store_hello_one(r, own_id[s], hello_seq[s], t_s, pos[s, 0], pos[s, 1],
                           waypoint[s, 0], waypoint[s, 1], course[s], velocity[i, 0],
                           velocity[i, 1], own_id, stamp, stored_seq, nbr_pos, nbr_wp,
                           nbr_heading, nbr_vel):
            pheromone.merge_patch_one(stack[r], patches[i], cell[s, 0], cell[s, 1], nx, ny)
    for i in range(senders.shape[0]):
        hello_seq[senders[i]] += 1


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def store_hello_one(r, j, seq, t_s, x_m, y_m, wp_x_m, wp_y_m, course_deg, vel_e_m_s,
                    vel_n_m_s, own_id, stamp, stored_seq, nbr_pos, nbr_wp, nbr_heading,
                    nbr_vel) -> bool:
    """Row r heard hello `seq` of UAV j, sent at t_s: stored in r's table entry for j when it
    is newer (by sender time, then seq) and not r's own; returns whether it was. What a
    hello carries is course and speed; the table keeps the velocity they give
    (`velocity_one`, which the caller makes)."""
    if j < 0 or j >= stamp.shape[1] or j == own_id[r]:
        return False
    if not (t_s > stamp[r, j] or (t_s == stamp[r, j] and seq > stored_seq[r, j])):
        return False  # stale or duplicate
    stamp[r, j] = t_s
    stored_seq[r, j] = seq
    nbr_pos[r, j, 0], nbr_pos[r, j, 1] = x_m, y_m
    nbr_wp[r, j, 0], nbr_wp[r, j, 1] = wp_x_m, wp_y_m
    nbr_heading[r, j] = course_deg
    nbr_vel[r, j, 0], nbr_vel[r, j, 1] = vel_e_m_s, vel_n_m_s
    return True


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _move_kernel(pos, cell_m, nx, ny, force, cell, stack, entries, rows) -> int:
    # The cell of each UAV; one that entered a cell on the map (or every one, with force)
    # deposits there and counts an entry. Returns how many.
    n = 0
    for b in range(pos.shape[0]):
        x, y = cell_index(pos[b, 0], cell_m), cell_index(pos[b, 1], cell_m)
        moved = force or x != cell[b, 0] or y != cell[b, 1]
        cell[b, 0], cell[b, 1] = x, y
        if moved and 0 <= x < nx and 0 <= y < ny:
            pheromone.deposit_at(stack, b, x, y, nx, ny)
            entries[b] += 1
            rows[n] = b
            n += 1
    return n
