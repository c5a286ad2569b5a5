"""Vectorised swarm world: R independent runs of N UAVs advanced together.

Everything per UAV lives in arrays with a flat leading axis of R*N (run-major); the hot loop
has no per-UAV Python. What each UAV does (its own pheromone map, its neighbour table filled
only by hellos it received, decisions, collision avoidance) is `core.agent.Agents`, the same
object the live companion drives with one UAV; vehicles fly `sim_vehicle.dynamics` under
`sim_vehicle.guidance`. Randomness is keyed by (run seed, UAV, counter), so a run's result
does not depend on which other runs share its batch.

Order of one physics step at time t:
  1. on whole seconds: evaporate + diffuse every map and re-deposit at each UAV's cell
     (it keeps scanning it), then collision avoidance on hello information;
  2. UAVs whose hello phase falls on t broadcast; receivers within Tx (true positions)
     that the loss model spares merge the patch and refresh their table entry.
  With a lossless radio, 1 and 2 are one compiled pass (Agents.tick_and_exchange) that
  checks collisions first, with the same result: the check and the map step share no state.
  3. UAVs whose decision is due pick their next waypoint;
  4. every metric period: NCC and ANC of the true-position graph;
  5. vehicles advance by dt; a UAV entering a new cell deposits there and counts an entry.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from cap_companion.core import connectivity, draws, metrics, radio
from cap_companion.core.agent import Agents
from cap_companion.core.mobility import Model, heading_deg_of
from cap_companion.core.params import SwarmParams, start_positions_enu_m
from sim_vehicle import dynamics, guidance

from . import loop, point_mass
from .flight import Flight

VEHICLE_GUIDANCE = ("guided", "track", "authors")


@dataclass(frozen=True)
class Scenario:
    """One point of a sweep: a model on a swarm of a size and speed, for a duration."""

    model: Model
    n_uavs: int = 20
    speed_m_s: float = 20.0
    duration_s: float = 8000.0
    swarm: SwarmParams = SwarmParams()
    airframe: dynamics.AirframeParams = dynamics.AirframeParams()
    guidance: guidance.GuidanceParams = guidance.GuidanceParams()
    physics_dt_s: float = 0.5
    hello_loss_probability: float = 0.0
    # How a vehicle flies to its next waypoint. "guided": as ArduPlane in GUIDED (and
    # sim-vehicle): loiter navigation around the point all the way, the L1 loiter
    # controller first flying at it, then circling it at the loiter radius. "track": along
    # the straight line from where the waypoint was commanded, closer to the paper's
    # point-mass UAVs. "authors": the authors' turn-rate limited point masses (point_mass.py).
    vehicle_guidance: str = "guided"
    point_mass: point_mass.PointMassParams = point_mass.PointMassParams()
    # Vehicle time from the position a decision was made on to the vehicle flying its
    # waypoint (rounded to the physics step). 0: at once, the paper's idealisation. A live
    # swarm has the link's round trip and the companion's processing there, which a
    # simulator's speedup multiplies: 20x on 50 ms is a simulated second.
    command_delay_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.command_delay_s) and self.command_delay_s >= 0):
            raise ValueError("command_delay_s must be a finite number >= 0")
        if self.vehicle_guidance not in VEHICLE_GUIDANCE:
            raise ValueError(f"vehicle_guidance must be one of {', '.join(VEHICLE_GUIDANCE)}")
        if not (isinstance(self.n_uavs, int) and self.n_uavs >= 1):
            raise ValueError("n_uavs must be an integer >= 1")
        if not self.speed_m_s > 0:
            raise ValueError("speed_m_s must be > 0")
        if not self.duration_s > 0:
            raise ValueError("duration_s must be > 0")
        if not 0.0 <= self.hello_loss_probability <= 1.0:
            raise ValueError("hello_loss_probability must be in [0, 1]")
        step = self.swarm.pheromone.step_s
        ratio = step / self.physics_dt_s
        if not (self.physics_dt_s > 0 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError("physics_dt_s must divide pheromone.step_s")
        for name, period in (("hello.period_s", self.swarm.hello.period_s),
                             ("metric_period_s", self.swarm.metric_period_s)):
            r = period / self.physics_dt_s
            if abs(r - round(r)) > 1e-9:
                raise ValueError(f"{name} must be a multiple of physics_dt_s")


@dataclass
class RunResult:
    seed: int
    tc_s: float
    fairness: float
    ncc: float
    anc: float
    coverage: float
    decisions: int
    hellos_sent: int
    hellos_delivered: int
    escapes: int
    coverage_curve: np.ndarray = field(repr=False)  # fraction at each metric sample
    trace_enu_m: np.ndarray | None = field(default=None, repr=False)  # (T, N, 2) if traced
    # Time-averaged fraction of UAVs with a multi-hop path to the base station.
    bs_connected: float = math.nan


def simulate(
    scenario: Scenario, seeds: list[int], trace_period_s: float | None = None
) -> list[RunResult]:
    """Run every seed of the scenario to completion; one result per seed, in order.
    With `trace_period_s`, each result also carries the UAV positions at that period."""
    return World(scenario, seeds, trace_period_s).run()


class World:
    """The mutable state of a batch of runs; `run()` advances it to the end.

    UAV behaviour is `core.agent.Agents` over all R*N UAVs; the world adds what a real swarm
    gets from physics and radio: vehicle motion, true-range hello delivery, and the
    ground-truth metrics.
    """

    def __init__(
        self, scenario: Scenario, seeds: list[int], trace_period_s: float | None = None
    ) -> None:
        sc = self.sc = scenario
        sw = sc.swarm
        self.seeds = [int(s) for s in seeds]
        R, N = len(self.seeds), sc.n_uavs
        self.R, self.N, self.B = R, N, R * N
        run_keys = np.array([draws.run_key(s) for s in self.seeds], dtype=np.uint64)
        self.key = np.repeat(run_keys, N)  # (B,)
        self.uav = np.tile(np.arange(N, dtype=np.int64), R)  # (B,)
        self.run_of = np.repeat(np.arange(R, dtype=np.int64), N)

        pos = np.concatenate(
            [start_positions_enu_m(sw.start, k, np.arange(N)) for k in run_keys]
        )
        heading = math.radians(sw.start.heading_deg)
        if sc.vehicle_guidance == "authors":
            self.vehicles = point_mass.initial_state(pos, sw.start.heading_deg, sc.speed_m_s)
        else:
            self.vehicles = dynamics.initial_state(pos, heading, sc.speed_m_s)
        self.alt_cmd = self.vehicles.alt_m.copy()
        self.airspeed_cmd = np.full(self.B, sc.speed_m_s)
        self._refresh_motion()
        self.flight = Flight(sc.airframe, sc.guidance, sc.vehicle_guidance == "guided",
                             sc.guidance.loiter_radius_m, sc.physics_dt_s)

        grid = sw.grid
        self.coverage = metrics.CoverageCounter(R, grid.n_cells_y, grid.n_cells_x)
        # Guided vehicles circle each waypoint at the loiter radius, as the live autopilot
        # does; tracking ones fly through it: the decision rule follows (Timing.reach_m).
        loiter = sc.guidance.loiter_radius_m if sc.vehicle_guidance == "guided" else None
        bank = None if sc.vehicle_guidance == "authors" else sc.airframe.bank_limit_deg
        self.agents = Agents(sw, sc.model, sc.speed_m_s, N, self.uav, self.key, pos,
                             loiter_radius_m=loiter, bank_limit_deg=bank)
        self._count_entries(self.agents.rows, 0.0)

        hp = sw.hello
        # A lossless radio with patches between UAVs in range: each hello round is compiled
        # (Agents.exchange), and with one round per tick so is the tick with it; the others
        # take the three-step path.
        self._compiled_round = (hp.channel != "global" and sc.hello_loss_probability == 0
                                and hp.patch_cells > 0)
        self._one_pass_hellos = self._compiled_round and not hp.chain_merge
        self.hellos_sent = np.zeros(R, np.int64)
        self.hellos_delivered = np.zeros(R, np.int64)
        self.ncc_sum = np.zeros(R)
        self.anc_sum = np.zeros(R)
        self.bs_sum = np.zeros(R)
        self.n_samples = 0
        self.sample_times: list[float] = []
        self.coverage_samples: list[np.ndarray] = []
        self.trace_every = (
            None if trace_period_s is None else max(1, round(trace_period_s / sc.physics_dt_s))
        )
        self.trace: list[np.ndarray] = []
        self.k = 0
        self.per_tick = round(sw.pheromone.step_s / sc.physics_dt_s)
        self.per_sample = round(sw.metric_period_s / sc.physics_dt_s)
        self.delay_steps = round(sc.command_delay_s / sc.physics_dt_s)
        # (waypoint, origin) of the last delay_steps + 1 steps: the commands in transit.
        self._in_transit: deque[tuple[np.ndarray, np.ndarray]] = deque()

    # Views used by tests and tools.
    @property
    def maps(self) -> np.ndarray:
        return self.agents.maps

    @property
    def waypoint(self) -> np.ndarray:
        return self.agents.waypoint

    @property
    def nbr_stamp(self) -> np.ndarray:
        return self.agents.nbr_stamp

    @property
    def nbr_pos(self) -> np.ndarray:
        return self.agents.nbr_pos

    @property
    def nbr_wp(self) -> np.ndarray:
        return self.agents.nbr_wp

    # --- physics, radio and ground truth -------------------------------------------------

    def _refresh_motion(self) -> None:
        """Ground velocity, speed and course of every vehicle, once per physics step."""
        self.vel, self.ground_speed = self.vehicles.ground_motion(self.sc.airframe)
        self.course_deg = heading_deg_of(self.vel)

    def _count_entries(self, rows: np.ndarray, t_s: float) -> None:
        """Ground truth of cells scanned: per-run entry counts, coverage and Tc."""
        if rows.size:
            self.coverage.enter_rows(rows, self.run_of, self.agents.cell, t_s)

    # Views of the ground truth, by their old names (tests and tools read them).
    @property
    def entry_counts(self) -> np.ndarray:
        return self.coverage.counts

    @property
    def covered(self) -> np.ndarray:
        return self.coverage.covered

    @property
    def tc_s(self) -> np.ndarray:
        return self.coverage.tc_s

    def _tick(self, t_s: float) -> None:
        """The pheromone step, collision avoidance and the hellos of this tick."""
        sc, ag = self.sc, self.agents
        pos = self.vehicles.pos_enu_m
        if self._one_pass_hellos:
            _, senders, delivered = ag.tick_and_exchange(
                t_s, pos, self.vel, self.course_deg, self.ground_speed, sc.swarm.tx_m)
            self._count_round(senders, delivered)
            return
        ag.tick(t_s, pos, self.vel)
        senders = ag.hello_rows()
        if senders.size and sc.swarm.hello.chain_merge:
            # One sender ID at a time (all runs together): a loop over IDs, not UAVs.
            ids = self.uav[senders]
            for j in np.unique(ids):
                self._hello(senders[ids == j], t_s)
        elif senders.size:
            self._hello(senders, t_s)

    def _count_round(self, senders: np.ndarray, delivered: np.ndarray) -> None:
        """Hellos sent and delivered of a compiled round, per run."""
        run = self.run_of[senders]
        self.hellos_sent += np.bincount(run, minlength=self.R)
        self.hellos_delivered += np.bincount(run, weights=delivered,
                                             minlength=self.R).astype(np.int64)

    def _hello(self, senders: np.ndarray, t_s: float) -> None:
        """Senders broadcast; delivery by true range (positions now) and the loss model."""
        sc, N = self.sc, self.N
        pos = self.vehicles.pos_enu_m
        if self._compiled_round:  # chain_merge runs one round per sender id
            self._count_round(senders, self.agents.exchange(
                senders, t_s, pos, self.course_deg, self.ground_speed, sc.swarm.tx_m))
            return
        run = self.run_of[senders]
        self.hellos_sent += np.bincount(run, minlength=self.R)
        global_channel = sc.swarm.hello.channel == "global"
        hellos = self.agents.compose(senders, t_s, pos[senders], self.course_deg[senders],
                                     self.ground_speed[senders])
        # Receivers: the other UAVs of the sender's run within Tx.
        # "global" channel: the table entry reaches every UAV of the run, the patch only
        # those within Tx (the authors' code merges maps between true-range neighbours).
        s_idx, receivers = radio.links(pos, senders, N, math.inf if global_channel
                                       else sc.swarm.tx_m)
        if sc.hello_loss_probability > 0:
            u = radio.loss_draws(self.key[senders[s_idx]], self.uav[senders[s_idx]],
                                 self.uav[receivers], N, hellos.seq[s_idx])
            kept = radio.survives(u, sc.hello_loss_probability)
            s_idx, receivers = s_idx[kept], receivers[kept]
        if s_idx.size == 0:
            return
        self.hellos_delivered += np.bincount(run[s_idx], minlength=self.R)
        merge = None
        if global_channel:
            merge = radio.in_range_rows(pos[senders[s_idx]], pos[receivers], sc.swarm.tx_m)
        self.agents.receive(receivers, hellos, s_idx, merge=merge, checked=True)

    def _sample_metrics(self) -> None:
        pos = self.vehicles.pos_enu_m.reshape(self.R, self.N, 2)
        links = connectivity.adjacency(pos, self.sc.swarm.tx_m)
        self.ncc_sum += connectivity.n_components(links)
        self.anc_sum += connectivity.mean_degree(links)
        self.bs_sum += connectivity.base_station_fraction(
            pos, self.sc.swarm.base_station_enu_m, self.sc.swarm.tx_m)
        self.n_samples += 1
        self.sample_times.append(self.t_s)
        self.coverage_samples.append(self.coverage.coverage)

    def _flown(self) -> tuple[np.ndarray, np.ndarray]:
        """(waypoint, origin) the vehicles fly now: the agents' own, or with a command
        delay, those they had delay_steps physics steps ago."""
        if self.delay_steps == 0:
            return self.agents.waypoint, self.agents.origin
        transit = self._in_transit
        transit.append((self.agents.waypoint.copy(), self.agents.origin.copy()))
        if len(transit) > self.delay_steps + 1:
            transit.popleft()
        return transit[0]

    def _fly(self, dt_s: float, t_end_s: float) -> None:
        sc = self.sc
        waypoint, origin = self._flown()
        if sc.vehicle_guidance == "authors":
            ag = self.agents
            self.vehicles = point_mass.step(self.vehicles, waypoint, dt_s, sc.point_mass,
                                            ag.face_now)
            ag.face_now = np.zeros(self.B, dtype=bool)
            self._refresh_motion()
            self._count_entries(self.agents.move(self.vehicles.pos_enu_m), t_end_s)
            return
        self.flight.step(self.vehicles, waypoint, origin, self.airspeed_cmd, self.alt_cmd,
                         self.vel, self.ground_speed, self.course_deg)
        self._count_entries(self.agents.move(self.vehicles.pos_enu_m), t_end_s)

    # --- main loop ----------------------------------------------------------------------

    def step(self) -> None:
        """Advance every run by one physics step (see the module docstring for the order)."""
        sc = self.sc
        k = self.k
        t = k * sc.physics_dt_s
        pos = self.vehicles.pos_enu_m
        if k % self.per_tick == 0:
            self._tick(t)
        self.agents.decide(t, pos, self.course_deg, self.vel, record=False)
        self._sample_and_trace(k)
        self._fly(sc.physics_dt_s, t + sc.physics_dt_s)
        self.k += 1

    @property
    def t_s(self) -> float:
        """Simulated time reached."""
        return self.k * self.sc.physics_dt_s

    def run(self, compiled: bool = True) -> list[RunResult]:
        """Advance to the end; the results. The steps run as one compiled loop between
        metric samples (batch/loop.py) where `compiled_refusal` allows and `compiled` is
        on, else one `step` at a time: the same results either way."""
        n_steps = round(self.sc.duration_s / self.sc.physics_dt_s)
        if compiled and self.compiled_refusal() is None:
            self._run_compiled(n_steps)
        while self.k < n_steps:
            self.step()
        self._sample_metrics()
        return self._results()

    def compiled_refusal(self) -> str | None:
        """Why `run` cannot take this world's steps as a compiled loop (None: it can)."""
        sc = self.sc
        if sc.hello_loss_probability > 0:
            return "hello loss"
        if sc.vehicle_guidance == "authors":
            return "the authors' point-mass vehicles"
        if self.delay_steps:
            return "command delay"
        return self.agents.compiled_step_refusal()

    def _samples_at(self, k: int) -> tuple[bool, bool]:
        """(metrics sampled, positions traced) in step k, after its decisions: the one rule
        of both paths (`step`, and where `_run_compiled`'s stretches end)."""
        return k % self.per_sample == 0, bool(self.trace_every and k % self.trace_every == 0)

    def _sample_and_trace(self, k: int) -> None:
        sample, trace = self._samples_at(k)
        if sample:
            self._sample_metrics()
        if trace:
            self.trace.append(self.vehicles.pos_enu_m.reshape(self.R, self.N, 2).copy())

    def _run_compiled(self, n_steps: int) -> None:
        """`run`'s steps from self.k on, as `step` takes them, in compiled stretches that
        end where `step` samples metrics or traces (run_steps)."""
        sc, ag = self.sc, self.agents
        pos = self.vehicles.pos_enu_m
        fixed = (n_steps, sc.physics_dt_s, self.per_tick)
        motion = (float(sc.swarm.tx_m), pos, self.vel, self.course_deg, self.ground_speed)
        bound = (ag.compiled_step_args(),
                 self.flight.kernel_args(self.vehicles, ag.waypoint, ag.origin,
                                         self.airspeed_cmd, self.alt_cmd, self.vel,
                                         self.ground_speed, self.course_deg),
                 self.coverage.kernel_args(self.run_of, ag.cell), self.run_of,
                 self.hellos_sent, self.hellos_delivered)

        def refuse_non_finite(when: str) -> None:
            # What Agents.decide and move refuse on the other path: a position that is not
            # finite would become an arbitrary cell index.
            if not np.isfinite(pos).all():
                bad = [int(i) for i in np.argwhere(~np.isfinite(pos))[0]]
                raise ValueError(f"pos_enu_m{bad} is {pos[tuple(bad)]}, not finite ({when})")

        def stretch(k_from: int, k_to: int, fly_first: bool) -> None:
            ag.tick_index, stopped = loop.run_steps(k_from, k_to, fly_first, *fixed,
                                                    ag.tick_index, *motion, *bound)
            if stopped != k_to:  # the flight of step stopped - 1 left a position not finite
                self.k = stopped - 1
                refuse_non_finite(f"after the flight of step {stopped - 1}")

        if self.k >= n_steps:
            return
        refuse_non_finite(f"before step {self.k}")
        stretch(self.k, self.k + 1, False)  # the first half of step self.k
        while True:
            k = self.k
            self._sample_and_trace(k)
            nxt = k + 1
            while nxt < n_steps and not any(self._samples_at(nxt)):
                nxt += 1
            stretch(k + 1, nxt + 1, True)  # flies steps k..nxt-1, takes nxt's first half
            self.k = nxt
            if nxt == n_steps:
                return

    def _results(self) -> list[RunResult]:
        mp = self.sc.swarm.metrics
        counts = self.entry_counts
        if mp.fairness_cells == "interior":
            counts = counts[:, 1:-1, 1:-1]
        fairness = metrics.jain_fairness(counts)
        curve = np.stack(self.coverage_samples, axis=-1)
        tc_s = self.tc_s
        if mp.tc_from_samples:
            tc_s = metrics.first_time_at_or_above(np.array(self.sample_times), curve)
        decisions = self.agents.decisions.reshape(self.R, self.N).sum(axis=1)
        escapes = self.agents.escapes.reshape(self.R, self.N).sum(axis=1)
        trace = np.stack(self.trace, axis=1) if self.trace else None
        return [
            RunResult(
                seed=self.seeds[r],
                tc_s=float(tc_s[r]),
                fairness=float(fairness[r]),
                ncc=float(self.ncc_sum[r] / self.n_samples),
                anc=float(self.anc_sum[r] / self.n_samples),
                coverage=float(curve[r, -1]),
                decisions=int(decisions[r]),
                hellos_sent=int(self.hellos_sent[r]),
                hellos_delivered=int(self.hellos_delivered[r]),
                escapes=int(escapes[r]),
                coverage_curve=curve[r],
                trace_enu_m=None if trace is None else trace[r],
                bs_connected=float(self.bs_sum[r] / self.n_samples),
            )
            for r in range(self.R)
        ]
