"""One UAV's companion logic, pure: telemetry and hellos in; vehicle commands, hellos out and
log records out. No sockets, clocks or files: the runtime (cap_companion/runtime.py) feeds it
and carries its outputs, replay can feed it logged inputs.

The search itself is `core.agent.Agents` with one UAV, the object the batch simulator drives
for thousands: the same map dynamics, hello handling, decisions and collision rule.

Flight flow (ArduPlane numbering; the link adapter maps modes for PX4):
  WAIT_VEHICLE  until the autopilot's heartbeat is seen
  PREFLIGHT     until SYS_STATUS reports pre-arm checks passed
  TAKEOFF       mode TAKEOFF, arm, climb until safely airborne (the autopilot's own
                takeoff altitude governs the climb; PX4 gets `takeoff_alt_m` in NAV_TAKEOFF)
  HOLD          GUIDED, loiter where it is at its own cruise altitude until the swarm's
                common mission start time
  SEARCH        mode GUIDED; every CAP decision becomes a reposition command
  RTL           at the end of the mission
  OVERRIDE      the mode was changed by someone else (pilot, ground station, failsafe),
                or the autopilot reports a failsafe (HEARTBEAT CRITICAL or EMERGENCY): no
                commands until the vehicle is handed back in a `resume_from` mode with no
                failsafe reported
  DONE          landed or home reached
A companion that starts (or restarts) with its vehicle already armed and airborne in a
`resume_from` mode (GUIDED by default) skips to HOLD / SEARCH: that is how a restarted
companion rejoins the swarm. With `auto_takeoff: false` it never arms: it waits for the
operator to launch the vehicle and hand it over.
PX4 differs in the takeoff only: it arms first, takes off by NAV_TAKEOFF, and the companion
waits for PX4 to end the takeoff itself (it switches to Hold) before anything else.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarm_shared import timebase

from . import decision_log
from . import hello as wire
from .core import pheromone
from .core import radio as core_radio
from .core.agent import Agents, HelloBatch
from .core.mobility import DEFAULT_LOITER_RADIUS_M, Model, heading_deg_of
from .core.params import SwarmParams
from .radio import DelayLine, RadioModel

# An autopilot that ends its takeoff itself (PX4 switches to Hold) and has not done so after
# this long at the takeoff altitude is taken over anyway.
TAKEOFF_GRACE_S = 60.0
# HEARTBEATs after the ACK of an accepted arm or mode command by which the vehicle shows
# it: ArduPilot sends one at once, PX4 at its next 1 Hz beat, whose state may still be the
# one from before the command; the second is after it on both.
BEATS_TO_SHOW_A_COMMAND = 2
# A vehicle clock that goes back by more than this restarted: the autopilot rebooted (a
# smaller step back is a report out of order).
REBOOT_BACKSTEP_S = 10.0


def clock_went_back(t_s: float, newest_t_s: float) -> bool:
    """Whether a vehicle clock read `t_s` after it had read `newest_t_s` restarted: the one
    rule by which the companion, its link and its heartbeat count tell a reboot."""
    return t_s < newest_t_s - REBOOT_BACKSTEP_S

CLOCKS = ("vehicle", "utc")
PHASES = ("WAIT_VEHICLE", "PREFLIGHT", "TAKEOFF", "HOLD", "SEARCH", "RTL", "OVERRIDE", "DONE")


@dataclass(frozen=True)
class MissionParams:
    """When and how high the swarm flies (seconds of the mission clock, metres above home)."""

    start_s: float = 60.0
    duration_s: float = 3000.0
    takeoff_alt_m: float = 50.0
    cruise_alt_m: float = 100.0
    # UAV k cruises at cruise_alt_m + k * alt_spacing_m: vertical separation, so the 2-D
    # collision rule of the paper never has to be the last line of defence.
    alt_spacing_m: float = 5.0
    airborne_alt_m: float = 20.0
    # A wanted mode or arming not reached after this long (vehicle time) is asked again.
    command_retry_s: float = 10.0
    pheromone_log_period_s: float = 10.0
    # Arm before asking for the takeoff also on an autopilot that does not need it (PX4
    # always does, which its link reports).
    arm_before_takeoff: bool = False
    # DO_CHANGE_SPEED asks per phase before accepting the speed the airframe flies.
    speed_asks: int = 3
    # Arm and take off once pre-arm checks pass (simulation); false: wait for the operator
    # to launch the vehicle and hand it over in one of resume_from.
    auto_takeoff: bool = True
    # Modes from which the companion takes a flying vehicle (at start, or back after someone
    # else changed the mode): by default only GUIDED, so a pilot's or a failsafe's RTL,
    # LOITER or manual mode is never undone.
    resume_from: tuple[str, ...] = ("GUIDED",)
    # The clock every time here counts in. "vehicle": the autopilot's time since its boot
    # (the vehicles of one simulator share it). "utc": the autopilot's UTC (SYSTEM_TIME, from
    # its GPS) less `epoch_utc`: the only one aircraft booted at different times agree on.
    clock: str = "vehicle"
    # With clock "utc": the mission's time zero, ISO 8601 with a UTC offset or Unix seconds;
    # null: the run's time anchor (cap-swarm gives every process of a run the same).
    epoch_utc: Any = None

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"mission.clock must be one of {', '.join(CLOCKS)}")
        if self.epoch_utc is not None:
            if self.clock != "utc":
                raise ValueError("mission.epoch_utc: only with mission.clock: utc")
            # Kept as ISO text, so the resolved config every log carries reads as a date.
            object.__setattr__(self, "epoch_utc",
                               timebase.iso_utc(timebase.epoch_unix_s(self.epoch_utc)))
        if not self.duration_s > 0:
            raise ValueError("mission.duration_s must be > 0")
        if not self.takeoff_alt_m > self.airborne_alt_m:
            raise ValueError("mission.takeoff_alt_m must be above mission.airborne_alt_m")
        if not (self.command_retry_s > 0 and self.pheromone_log_period_s > 0):
            raise ValueError("mission: retry and log periods must be > 0")
        known = {"GUIDED", "LOITER", "CIRCLE", "RTL", "AUTO", "TAKEOFF"}
        if not self.resume_from or not set(self.resume_from) <= known:
            raise ValueError(f"mission.resume_from: a list of modes among {sorted(known)}")

    @property
    def epoch_unix_s(self) -> float | None:
        """Unix seconds of `epoch_utc` (None: not given)."""
        return None if self.epoch_utc is None else timebase.epoch_unix_s(self.epoch_utc)

    def utc_epoch_s(self, time_anchor_ns: int | None) -> float | None:
        """Unix seconds the mission clock counts from (None: the vehicle clock): `epoch_utc`,
        else the run's time anchor. ValueError when neither is given, or when both are and
        disagree (log_time, anchor + mission time, would not be the autopilots' UTC)."""
        if self.clock != "utc":
            return None
        epoch_s = self.epoch_unix_s
        if epoch_s is None:
            if time_anchor_ns is None:
                raise ValueError("mission.clock utc needs mission.epoch_utc (the time every "
                                 "aircraft counts mission.start_s from) or a run time anchor "
                                 "(--time-anchor-unix-ns)")
            return time_anchor_ns / 1e9
        if time_anchor_ns is not None and time_anchor_ns != round(epoch_s * 1e9):
            raise ValueError(f"the run time anchor {time_anchor_ns} ns is not mission.epoch_utc "
                             f"{self.epoch_utc} ({round(epoch_s * 1e9)} ns)")
        return epoch_s

    def cruise_alt_for(self, uav_id: int) -> float:
        return self.cruise_alt_m + uav_id * self.alt_spacing_m

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


@dataclass(frozen=True)
class Telemetry:
    """The vehicle's state in the swarm's ENU frame, stamped with the vehicle clock."""

    t_s: float
    pos_enu_m: tuple[float, float]
    alt_m: float  # above home
    vel_enu_m_s: tuple[float, float]


@dataclass(frozen=True)
class VehicleStatus:
    """What the autopilot reports, in the companion's terms (the link adapter translates)."""

    connected: bool = False
    # The companion's name for what the autopilot does: TAKEOFF, GUIDED (PX4's Hold, where
    # a reposition flies), RTL, ...
    mode: str = ""
    armed: bool = False
    prearm_ok: bool = False
    # HEARTBEAT says a fixed-wing ArduPilot or PX4 autopilot: the only ones whose TAKEOFF,
    # GUIDED (or PX4 Hold) and RTL modes this companion knows how to use.
    fixed_wing_autopilot: bool = True
    flavour: str = "ardupilot"
    # PX4 arms first and takes off by a command, then ends its takeoff itself in Hold; it
    # must not be switched before (a runway takeoff cut short sinks back). ArduPlane arms in
    # TAKEOFF mode and climbs in it until told otherwise.
    arm_before_takeoff: bool = False
    takeoff_ends_itself: bool = False
    # The autopilot's guidance, from its parameters (ArduPlane WP_LOITER_RAD, PX4
    # NAV_LOITER_RAD): the decision rule follows the radius it really circles a target at.
    loiter_radius_m: float | None = None
    # Its bank limit (ArduPlane ROLL_LIMIT_DEG, PX4 FW_R_LIM): no circle is tighter than the
    # turn it allows at the swarm's speed.
    bank_limit_deg: float | None = None
    # The link has read what it reads at connection (parameters): the flight may start.
    ready: bool = True
    # The autopilot says it is in a failsafe (HEARTBEAT system_status CRITICAL or EMERGENCY
    # while armed), whatever its mode: PX4 holds in a failsafe's delay in the very mode
    # (AUTO.LOITER) a reposition flies, and a reposition would take the vehicle back.
    failsafe: bool = False
    # The companion's own arm and mode commands the autopilot accepted (its COMMAND_ACK),
    # counted on this link, and the autopilot's HEARTBEATs since the latest of each (with
    # the mode it asked for): a command that took and was undone before any HEARTBEAT
    # showed it is then told from one that did not take.
    arms_accepted: int = 0
    beats_since_arm: int = 0
    modes_accepted: int = 0
    mode_accepted: str = ""
    beats_since_mode: int = 0


@dataclass(frozen=True)
class Command:
    """A high-level vehicle command; the MAVLink adapter encodes it for the autopilot."""

    kind: str  # "set_mode" | "arm" | "goto" | "speed" | "none" (a refusal to note)
    mode: str = ""
    target_enu_m: tuple[float, float] = (0.0, 0.0)
    alt_m: float = 0.0
    speed_m_s: float = 0.0
    reason: str = ""


@dataclass
class StepOutput:
    commands: list[Command] = field(default_factory=list)
    hellos: list[wire.Hello] = field(default_factory=list)
    records: list[tuple[str, dict[str, Any]]] = field(default_factory=list)


def hello_records(batch: HelloBatch, whole_map: bool) -> list[wire.Hello]:
    """Wire records of a hello batch."""
    return [
        wire.Hello(
            uav_id=int(batch.uav_id[i]), seq=int(batch.seq[i]), t_s=float(batch.t_s[i]),
            pos_enu_m=(float(batch.pos_enu_m[i, 0]), float(batch.pos_enu_m[i, 1])),
            alt_m=0.0, heading_deg=float(batch.course_deg[i]),
            speed_m_s=float(batch.speed_m_s[i]),
            next_wp_enu_m=(float(batch.next_wp_enu_m[i, 0]), float(batch.next_wp_enu_m[i, 1])),
            patch_center=(int(batch.patch_center[i, 0]), int(batch.patch_center[i, 1])),
            patch=np.ascontiguousarray(batch.patch[i], dtype=np.float32), whole_map=whole_map,
        )
        for i in range(len(batch.uav_id))
    ]


def hello_batch(hellos: list[wire.Hello]) -> HelloBatch:
    """A hello batch of wire records (all patches of one shape)."""
    return HelloBatch(
        uav_id=np.array([h.uav_id for h in hellos], np.int64),
        seq=np.array([h.seq for h in hellos], np.int64),
        t_s=np.array([h.t_s for h in hellos], np.float64),
        pos_enu_m=np.array([h.pos_enu_m for h in hellos], np.float64).reshape(-1, 2),
        course_deg=np.array([h.heading_deg for h in hellos], np.float64),
        speed_m_s=np.array([h.speed_m_s for h in hellos], np.float64),
        next_wp_enu_m=np.array([h.next_wp_enu_m for h in hellos], np.float64).reshape(-1, 2),
        patch_center=np.array([h.patch_center for h in hellos], np.int64).reshape(-1, 2),
        patch=np.stack([h.patch for h in hellos]).astype(np.float32),
    )


def _list(a: np.ndarray) -> list:
    return np.asarray(a).tolist()


def warm_up(swarm: SwarmParams, model: Model, speed_m_s: float, n_uavs: int) -> None:
    """Run every compiled kernel of the search once on a throw-away UAV, so that loading
    them happens at start-up, not in the first seconds of a mission (where 20 companions
    doing it at once would stall a simulator on the same machine)."""
    ag = Agents(swarm, model, speed_m_s, max(n_uavs, 2), np.array([0]),
                np.array([np.uint64(1)]), np.array([[100.0, 100.0]]))
    pos, vel = np.array([[150.0, 150.0]]), np.array([[0.0, speed_m_s]])
    ag.tick(1.0, pos, vel)
    ag.tick(2.0, pos, vel)  # the first tick only counts; the second steps the map
    core_radio.in_range((0.0, 0.0), (1.0, 1.0), 1000.0)  # every received hello asks it
    batch = ag.compose(np.array([0]), 1.0, pos, np.array([0.0]), np.array([speed_m_s]))
    ag.receive(np.array([0]), dataclasses.replace(batch, uav_id=np.array([1])))
    ag.decide(2.0, pos, np.array([0.0]))
    ag.move(pos + 120.0)
    heading_deg_of(vel)  # the course of every telemetry step


class Companion:
    """The companion of UAV `uav_id` in a swarm of `n_uavs` (ids 0..n_uavs-1)."""

    def __init__(
        self, swarm: SwarmParams, model: Model, speed_m_s: float, n_uavs: int, uav_id: int,
        run_key: np.uint64, mission: MissionParams, radio: RadioModel | None = None,
    ) -> None:
        if not 0 <= uav_id < n_uavs:
            raise ValueError(f"uav_id must be in [0, {n_uavs}), got {uav_id}")
        self.swarm, self.model, self.speed_m_s = swarm, model, speed_m_s
        self.n_uavs, self.uav_id, self.run_key = n_uavs, uav_id, np.uint64(run_key)
        self.mission = mission
        self.radio = radio
        self.phase = "WAIT_VEHICLE"
        self.agents: Agents | None = None
        self._delay: DelayLine[wire.Hello] = DelayLine()
        self._pending: list[wire.Hello] = []
        self._last_ask: dict[str, float] = {}
        self._last_tick = -math.inf
        self._last_grid_log = -math.inf
        self._hold_point: tuple[float, float] | None = None
        self._speed_asks, self._speed_given_up = 0, False
        self._last_tel: Telemetry | None = None
        self._newest_t_s = -math.inf  # the newest telemetry time stepped on
        # The seq a new search core starts its hellos at: after a reboot the seq goes on, so
        # that receivers do not take the hellos of this companion's session for replays.
        self._next_hello_seq = 0
        self._last_coast_hello_s = -math.inf
        # The newest stamp of a hello heard from the swarm (-inf: none yet): while coasting,
        # how far the swarm's clock is known to have moved.
        self._swarm_heard_t_s = -math.inf
        self._own_mode_seen = self._armed_seen = False
        # The vehicle's mode at the latest step, and when the phase began: in a phase that
        # asks for a mode, any mode but that one and the one it began in is someone else's.
        self._mode_now = ""
        self._entry_mode = ""
        # The autopilot's count of accepted arm and mode commands at the latest step, and
        # when the phase began: only those accepted in the phase count for it.
        self._accepted_now = self._entry_accepted = (0, 0)
        self._at_takeoff_alt_s = math.inf
        self._loiter_radius_m = DEFAULT_LOITER_RADIUS_M
        self._bank_limit_deg: float | None = None  # unreported: DEFAULT_BANK_LIMIT_DEG
        self.counts = {"hello_rx": 0, "hello_dropped_range": 0, "hello_dropped_loss": 0,
                       "hello_rejected": 0, "decisions": 0, "escapes": 0, "entries": 0}
        self.cruise_alt_m = mission.cruise_alt_for(uav_id)

    # --- inputs ---------------------------------------------------------------------------

    def hear(self, hello: wire.Hello, own_pos_enu_m: tuple[float, float] | None,
             loss_draw: float, now_s: float) -> str:
        """A decoded hello from the network at vehicle time `now_s`. Outside the search it is
        ignored ('idle'): the batch swarm hears nothing before its start either. With a
        simulated radio it is dropped unless it would have reached this UAV ('range',
        'loss') and held for the radio's delay; survivors are applied at the first step at
        or after their arrival ('queued')."""
        fate = self.screen(hello.pos_enu_m, own_pos_enu_m)
        if fate is not None:
            return fate
        arrival = now_s
        if self.radio is not None and self.radio.enabled:
            if not self.radio.deliver(own_pos_enu_m, hello, loss_draw):
                self.counts["hello_dropped_loss"] += 1
                return "loss"
            arrival = self.radio.arrival_s(now_s)
        self._delay.push(hello, arrival)
        self._swarm_heard_t_s = max(self._swarm_heard_t_s, hello.t_s)
        return "queued"

    def screen(self, sender_pos_enu_m: tuple[float, float],
               own_pos_enu_m: tuple[float, float] | None) -> str | None:
        """The fate of a hello sent from `sender_pos_enu_m` that is settled by where it came
        from ('idle' outside the search, 'range' beyond a simulated radio's Tx), so that the
        rest of it need not even be decoded; None when it depends on the hello itself."""
        if self.phase != "SEARCH" or own_pos_enu_m is None:
            return "idle"
        if (self.radio is not None and self.radio.enabled
                and not self.radio.in_range(own_pos_enu_m, sender_pos_enu_m)):
            self.counts["hello_dropped_range"] += 1
            return "range"
        return None

    def step(self, tel: Telemetry, status: VehicleStatus) -> StepOutput:
        """Advance on new telemetry: flight flow, then (in SEARCH) the CAP behaviour."""
        out = StepOutput()
        if status.loiter_radius_m is not None:
            self._loiter_radius_m = status.loiter_radius_m
        if status.bank_limit_deg is not None:
            self._bank_limit_deg = status.bank_limit_deg
        self._mode_now = status.mode
        self._accepted_now = (status.arms_accepted, status.modes_accepted)
        if clock_went_back(tel.t_s, self._newest_t_s):
            self._clock_restarted(tel, status, out)
        self._newest_t_s = max(self._newest_t_s, tel.t_s)
        self._flight_flow(tel, status, out)
        if self.phase == "SEARCH":
            self._search(tel, out)
        return out

    # --- flight flow ----------------------------------------------------------------------

    def _ask(self, key: str, t_s: float, command: Command, out: StepOutput) -> None:
        """Issue a command, again only after the retry interval if it did not take."""
        if t_s - self._last_ask.get(key, -math.inf) >= self.mission.command_retry_s:
            self._last_ask[key] = t_s
            out.commands.append(command)

    def _enter(self, phase: str, tel: Telemetry, out: StepOutput, why: str) -> None:
        out.records.append(("events", {"t_s": tel.t_s, "event": "phase", "from": self.phase,
                                       "to": phase, "why": why}))
        self.phase = phase
        self._last_ask.clear()
        # Whether the phase's own mode (GUIDED, TAKEOFF, RTL) and arming were seen: a change
        # away from them afterwards was made by someone else.
        self._own_mode_seen = self._armed_seen = False
        self._entry_mode = self._mode_now
        self._entry_accepted = self._accepted_now
        self._speed_asks, self._speed_given_up = 0, False

    def _clock_restarted(self, tel: Telemetry, st: VehicleStatus, out: StepOutput) -> None:
        """The vehicle clock went back: the autopilot rebooted (on the UTC mission clock a
        reboot never shows here). Everything timed on its last boot is dropped: retry times,
        which would hold every command back for as long as that boot had run, the search's
        map and neighbour table, and hellos waiting for their time. Before it armed the
        vehicle the flight starts over; armed, the companion stands aside, since its mission
        clock restarted with the autopilot's; disarmed after it had armed it, it is done."""
        out.records.append(("events", {"t_s": tel.t_s, "event": "autopilot rebooted",
                                       "from_t_s": self._newest_t_s}))
        self._newest_t_s = -math.inf
        self._last_ask.clear()
        self._last_grid_log = self._last_coast_hello_s = self._swarm_heard_t_s = -math.inf
        self._at_takeoff_alt_s = math.inf
        if self.agents is not None:
            self._next_hello_seq = int(self.agents.hello_seq[0])
        self.agents, self._last_tel = None, None
        self._delay, self._pending = DelayLine(), []
        if self.phase in ("WAIT_VEHICLE", "DONE"):
            return
        if st.armed:
            if self.phase != "OVERRIDE":
                self._enter("OVERRIDE", tel, out, "the autopilot rebooted in flight")
        elif self.phase == "PREFLIGHT" or (self.phase == "TAKEOFF" and not self._armed_seen):
            self._enter("WAIT_VEHICLE", tel, out, "the autopilot rebooted")
        else:  # it had armed it: a disarmed autopilot is never armed again
            self._enter("DONE", tel, out, "the autopilot rebooted, disarmed")

    def _mode_changed_by_others(self, st: VehicleStatus, own: tuple[str, ...]) -> bool:
        """Whether the vehicle's mode was set by someone else (a pilot, a ground station,
        a failsafe) in a phase that asks for one of `own`: once one of those was seen, or
        the autopilot accepted the companion's command for one of them and still shows
        another mode BEATS_TO_SHOW_A_COMMAND heartbeats later, any other mode was; before,
        any mode but the one the phase began in was, since the companion asks for nothing
        else."""
        if st.mode in own:
            return False
        took = (st.modes_accepted > self._entry_accepted[1] and st.mode_accepted in own
                and st.beats_since_mode >= BEATS_TO_SHOW_A_COMMAND)
        return self._own_mode_seen or took or st.mode != self._entry_mode

    def _disarmed_by_others(self, st: VehicleStatus) -> bool:
        """Whether the vehicle was disarmed by someone else after the companion armed it:
        it was seen armed, or the autopilot accepted the companion's arm command in this
        phase and shows it disarmed BEATS_TO_SHOW_A_COMMAND heartbeats later."""
        took = (st.arms_accepted > self._entry_accepted[0]
                and st.beats_since_arm >= BEATS_TO_SHOW_A_COMMAND)
        return not st.armed and (self._armed_seen or took)

    def _flight_flow(self, tel: Telemetry, st: VehicleStatus, out: StepOutput) -> None:
        m = self.mission
        airborne = st.armed and tel.alt_m >= m.airborne_alt_m
        if self.phase == "WAIT_VEHICLE" and st.connected and not st.fixed_wing_autopilot:
            self._ask("refuse", tel.t_s, Command("none", reason="not a fixed-wing ArduPilot "
                                                 "or PX4 autopilot"), out)
            return
        if self.phase == "WAIT_VEHICLE" and st.connected and st.ready:
            if airborne:
                self._take_over_or_wait(tel, st, out, "vehicle already airborne")
            else:
                self._enter("PREFLIGHT", tel, out, "autopilot heartbeat")
        if self.phase == "PREFLIGHT" and not m.auto_takeoff:
            if airborne:  # launched by its operator
                self._take_over_or_wait(tel, st, out, "vehicle airborne")
        elif self.phase == "PREFLIGHT" and st.prearm_ok:
            self._enter("TAKEOFF", tel, out, "pre-arm checks passed")
        if self.phase == "TAKEOFF":
            # Disarmed, or taken out of its takeoff, by someone else: never armed again.
            # Airborne, the takeoff may end in GUIDED (PX4 ends it in Hold by itself).
            own = ("TAKEOFF", "GUIDED") if airborne else ("TAKEOFF",)
            taken = self._disarmed_by_others(st) or self._mode_changed_by_others(st, own)
            self._armed_seen |= st.armed
            self._own_mode_seen |= st.mode == "TAKEOFF" and st.armed
            if taken:
                self._enter("OVERRIDE", tel, out, f"takeoff stopped by the autopilot or its "
                            f"operator ({st.mode}, {'armed' if st.armed else 'disarmed'})")
                return
            climbing_out = airborne and st.takeoff_ends_itself and st.mode == "TAKEOFF"
            if climbing_out and tel.t_s - self._takeoff_alt_since(tel) < TAKEOFF_GRACE_S:
                pass  # any mode change now would cut the takeoff short (PX4 ends it)
            elif airborne:
                self._enter("HOLD", tel, out, "airborne" if not st.takeoff_ends_itself
                            else f"takeoff complete ({st.mode}, {tel.alt_m:.0f} m)")
                self._hold_point = tel.pos_enu_m
            elif not (st.takeoff_ends_itself and st.mode == "TAKEOFF" and st.armed):
                mode_step = (st.mode == "TAKEOFF",
                             Command("set_mode", mode="TAKEOFF", alt_m=m.takeoff_alt_m))
                arm_step = (st.armed, Command("arm", reason="takeoff"))
                first_arm = m.arm_before_takeoff or st.arm_before_takeoff
                steps = (arm_step, mode_step) if first_arm else (mode_step, arm_step)
                for done, command in steps:
                    if not done:
                        self._ask(command.kind, tel.t_s, command, out)
                        break
        if (self.phase in ("HOLD", "SEARCH") and st.armed
                and tel.alt_m < 0.5 * m.airborne_alt_m):
            # Armed but on the ground again (a takeoff that failed, as PX4's does when cut
            # short): take off again rather than "search" on the runway.
            self._enter("TAKEOFF", tel, out, f"back on the ground ({tel.alt_m:.0f} m)")
            return
        if self.phase in ("HOLD", "SEARCH"):
            if st.failsafe:
                # Whatever the mode: the autopilot acts (or is about to) on a failsafe of its
                # own, and a command now could cancel it (PX4 counts one as a takeover).
                self._enter("OVERRIDE", tel, out, f"the autopilot reports a failsafe (in "
                            f"{st.mode})")
                return
            if st.mode == "GUIDED":
                self._own_mode_seen = True
            elif self._mode_changed_by_others(st, ("GUIDED",)):
                # Someone else changed the mode (a pilot, a ground station, a failsafe): the
                # companion stops commanding until the vehicle is handed back in GUIDED.
                self._enter("OVERRIDE", tel, out, f"mode changed to {st.mode} by the "
                            "autopilot or its operator")
                return
        if self.phase == "OVERRIDE":
            if st.mode in m.resume_from and airborne and not st.failsafe:
                self._enter("HOLD" if tel.t_s < m.start_s else "SEARCH", tel, out,
                            f"handed back in {st.mode}")
            elif not st.armed:
                self._enter("DONE", tel, out, "disarmed")
            return
        if self.phase == "HOLD":
            if tel.t_s >= m.start_s:
                self._enter("SEARCH" if tel.t_s < m.end_s else "RTL", tel, out, "mission clock")
            else:
                if self._hold_point is None:
                    self._hold_point = tel.pos_enu_m
                if st.mode != "GUIDED":
                    self._ask("mode", tel.t_s, Command("set_mode", mode="GUIDED"), out)
                self._ask("hold", tel.t_s, Command("goto", target_enu_m=self._hold_point,
                                                   alt_m=self.cruise_alt_m,
                                                   reason="hold"), out)
                self._ask_speed(tel, out)
        if self.phase == "SEARCH" and tel.t_s >= m.end_s:
            self._enter("RTL", tel, out, "mission complete")
        if self.phase == "SEARCH":
            if st.mode != "GUIDED":
                self._ask("mode", tel.t_s, Command("set_mode", mode="GUIDED"), out)
            self._ask_speed(tel, out)
        if self.phase == "RTL":
            if not st.armed:
                self._enter("DONE", tel, out, "disarmed")
            elif st.mode == "RTL":
                self._own_mode_seen = True
            elif self._mode_changed_by_others(st, ("RTL",)):
                self._enter("OVERRIDE", tel, out, f"mode changed to {st.mode} by the "
                            "autopilot or its operator")
            else:
                self._ask("mode", tel.t_s, Command("set_mode", mode="RTL"), out)

    def _takeoff_alt_since(self, tel: Telemetry) -> float:
        """Vehicle time since when the vehicle has been at its takeoff altitude (inf while
        below it): an autopilot that ends its takeoff itself gets TAKEOFF_GRACE_S there."""
        if tel.alt_m < self.mission.takeoff_alt_m - 1.0:
            self._at_takeoff_alt_s = math.inf
        elif self._at_takeoff_alt_s == math.inf:
            self._at_takeoff_alt_s = tel.t_s
        return self._at_takeoff_alt_s if self._at_takeoff_alt_s != math.inf else tel.t_s

    def _take_over_or_wait(self, tel: Telemetry, st: VehicleStatus, out: StepOutput,
                           why: str) -> None:
        """A flying vehicle the companion did not launch: flown from a mode it may take it
        from (mission.resume_from), otherwise left alone until handed over in one."""
        if st.mode in self.mission.resume_from:
            self._enter("HOLD", tel, out, f"{why} in {st.mode}: rejoining")
        else:
            self._enter("OVERRIDE", tel, out, f"{why} in {st.mode}: waiting to be handed "
                        f"over in {' or '.join(self.mission.resume_from)}")

    def _ask_speed(self, tel: Telemetry, out: StepOutput) -> None:
        """The swarm flies at the configured speed, whatever the autopilot's cruise airspeed
        is: asked for (DO_CHANGE_SPEED) while the ground speed is off by more than 2 m/s, at
        most `speed_asks` times a phase: an airframe that cannot fly it (wind, limits) is
        left at what it flies, and that is reported once."""
        ground = math.hypot(*tel.vel_enu_m_s)
        if abs(ground - self.speed_m_s) <= 2.0:
            return
        if self._speed_asks >= self.mission.speed_asks:
            if not self._speed_given_up:
                self._speed_given_up = True
                out.records.append(("events", {
                    "t_s": tel.t_s, "event": "speed not reached", "wanted_m_s": self.speed_m_s,
                    "ground_speed_m_s": round(ground, 2), "asks": self._speed_asks}))
            return
        before = len(out.commands)
        self._ask("speed", tel.t_s, Command("speed", speed_m_s=self.speed_m_s,
                                            reason="swarm speed"), out)
        self._speed_asks += len(out.commands) - before

    # --- the search -----------------------------------------------------------------------

    def _goto(self, t_s: float, target: np.ndarray, reason: str, out: StepOutput) -> None:
        out.commands.append(Command("goto", target_enu_m=(float(target[0]), float(target[1])),
                                    alt_m=self.cruise_alt_m, reason=reason))

    def _search(self, tel: Telemetry, out: StepOutput) -> None:
        pos = np.array([tel.pos_enu_m], dtype=np.float64)
        vel = np.array([tel.vel_enu_m_s], dtype=np.float64)
        # Course and ground speed as the batch simulator derives them from the velocity.
        course = heading_deg_of(vel)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        sw = self.swarm
        if self.agents is None:
            # The decision rule follows the radius the autopilot really circles a target at.
            self.agents = Agents(sw, self.model, self.speed_m_s, self.n_uavs,
                                 np.array([self.uav_id]), np.array([self.run_key]), pos,
                                 loiter_radius_m=self._loiter_radius_m,
                                 bank_limit_deg=self._bank_limit_deg)
            self.agents.hello_seq[:] = self._next_hello_seq
            self._last_tick = math.floor(tel.t_s / sw.pheromone.step_s) - 1
            out.records.append(("events", {
                "t_s": tel.t_s, "event": "search_start", "pos_enu_m": list(tel.pos_enu_m),
                "loiter_radius_m": self._loiter_radius_m,
                "bank_limit_deg": self._bank_limit_deg,
                "circled_radius_m": self.agents.loiter_radius_m, "reach_m": self.agents.reach_m,
                "hop_cells": self.agents.rules.hop_cells}))
            entered = np.nonzero(self.agents.entries)[0]  # the start cell, if on the map
        else:
            entered = self.agents.move(pos)
        ag = self.agents
        if entered.size:
            self.counts["entries"] += 1
            out.records.append(("cells", {"t_s": tel.t_s, "cell": _list(ag.cell[0])}))
        self._tick_until(tel.t_s, pos, vel, course, speed, out)
        self._last_tel = tel
        self._pending.extend(self._delay.pop_due(tel.t_s))
        if self._pending:
            self._apply_hellos(tel.t_s, out)
        self._decide(tel, pos, course, vel, out)
        if tel.t_s - self._last_grid_log >= self.mission.pheromone_log_period_s:
            self._last_grid_log = tel.t_s
            out.records.append(("pheromone", {"t_s": tel.t_s, "map": self.pheromone_map()}))

    def _tick_until(self, t_s: float, pos: np.ndarray, vel: np.ndarray, course: np.ndarray,
                    speed: np.ndarray, out: StepOutput) -> None:
        """One tick per whole pheromone step crossed since the last one (normally one): map
        dynamics, the collision rule, and a hello when one is due."""
        ag = self.agents
        assert ag is not None
        sw = self.swarm
        tick = math.floor(t_s / sw.pheromone.step_s)
        while self._last_tick < tick:
            self._last_tick += 1
            t_tick = self._last_tick * sw.pheromone.step_s
            escaped = ag.tick(t_tick, pos, vel)
            if escaped.size:
                self.counts["escapes"] += 1
                self._goto(t_s, ag.waypoint[0], "collision escape", out)
                out.records.append(("events", {"t_s": t_s, "event": "escape",
                                               "waypoint_enu_m": _list(ag.waypoint[0])}))
            if ag.hello_rows().size:
                batch = ag.compose(np.array([0]), t_tick, pos, course, speed)
                out.hellos.extend(hello_records(batch, sw.hello.patch_cells == 0))

    def coast(self, t_s: float) -> StepOutput:
        """No position since the last step (the autopilot's link is down) and the runtime
        estimates vehicle time `t_s`: hellos keep their period, stamped with what is known
        (the last position and its time, so no neighbour takes a guess for a newer report,
        and none expires this UAV early by a forward-dated one); the map's clock and the
        decisions wait for a real position."""
        out = StepOutput()
        tel = self._last_tel
        if self.phase != "SEARCH" or self.agents is None or tel is None:
            return out
        period = self.swarm.hello.period_s
        if self.n_uavs > 1:
            # The estimate runs on at the rate the vehicle clock last ran at, also while a
            # simulator holds its clock (pacing) and every vehicle of it stands still: then
            # the swarm's own hellos stop advancing too. So a companion coasts no further
            # than it has heard the swarm's time move (a link cut alone stops nobody else's
            # hellos). One that has heard nobody yet (a hold at the search start, before the
            # first hellos) sends one coasting hello: none in range is missing the rest.
            # Only a swarm of one coasts on its estimate alone.
            t_s = min(t_s, max(self._swarm_heard_t_s, tel.t_s) + period)
        if t_s - max(tel.t_s, self._last_coast_hello_s) < period:
            return out
        self._last_coast_hello_s = t_s
        pos = np.array([tel.pos_enu_m], dtype=np.float64)
        vel = np.array([tel.vel_enu_m_s], dtype=np.float64)
        batch = self.agents.compose(np.array([0]), tel.t_s, pos, heading_deg_of(vel),
                                    np.hypot(vel[:, 0], vel[:, 1]))
        out.hellos.extend(hello_records(batch, self.swarm.hello.patch_cells == 0))
        return out

    def _apply_hellos(self, t_s: float, out: StepOutput) -> None:
        ag = self.agents
        assert ag is not None
        size = self.swarm.hello.patch_cells
        want = pheromone.interior(ag.maps).shape[-2:] if size == 0 else (size, size)
        usable = []
        for h in self._pending:
            if h.patch.shape != want:
                self.counts["hello_rejected"] += 1
                out.records.append(("events", {"t_s": t_s, "event": "hello_rejected",
                                               "from": h.uav_id, "why": "patch shape "
                                               f"{h.patch.shape}, expected {want}"}))
                continue
            usable.append(h)
        self._pending.clear()
        if not usable:
            return
        ok = ag.receive(np.zeros(len(usable), np.int64), hello_batch(usable))
        self.counts["hello_rx"] += int(ok.sum())
        self.counts["hello_rejected"] += int((~ok).sum())

    def _decide(self, tel: Telemetry, pos: np.ndarray, course: np.ndarray, vel: np.ndarray,
                out: StepOutput) -> None:
        ag = self.agents
        assert ag is not None
        # Inputs as they are before the decision, for the record.
        decisions_before = int(ag.decisions[0])
        chaos_before = int(ag.chaos_index[0])
        _, dec = ag.decide(tel.t_s, pos, course, vel)
        if dec is None:
            return
        self.counts["decisions"] += 1
        inputs = decision_log.inputs(ag, 0, tel.t_s, pos[0], float(course[0]),
                                     self._loiter_radius_m, self._bank_limit_deg,
                                     decisions_before, chaos_before)
        out.records.append(("decision", decision_log.written(
            tel.t_s, dec, 0, decision_log.map_window(ag, 0, dec), inputs)))
        self._goto(tel.t_s, dec.next_wp_enu_m[0], "cap decision", out)

    # --- what the runtime shows ----------------------------------------------------------

    def pheromone_map(self) -> np.ndarray | None:
        """This UAV's own map of the search area (rows south to north, a view: copy to
        keep); None before the search starts."""
        return None if self.agents is None else pheromone.interior(self.agents.maps)[0]

    def waypoint_enu_m(self) -> tuple[float, float] | None:
        if self.agents is None:
            return None
        return float(self.agents.waypoint[0, 0]), float(self.agents.waypoint[0, 1])
