"""Batched fixed-wing autopilot: modes, arming, takeoff, missions, RTL, geofence, failsafe.

One `Autopilot` flies every vehicle of a simulator process. Continuous behaviour (guidance
and kinematics) is one numpy step for all vehicles; discrete behaviour (a mode change, a
waypoint reached, a failsafe) is handled per vehicle only for the few vehicles where it
happens. Commands come in as method calls in local ENU metres and altitudes above home; the
MAVLink adapter converts frames and answers with the returned `Outcome`. Things worth telling
a ground station come out as `Event`s (drained by the adapter into STATUSTEXT and logs).

Behaviour follows ArduPlane where that is simple to state:
  - TAKEOFF: ground roll to rotation speed, climb wings-level below TKOFF_LVL_ALT, head for a
    point TKOFF_DIST ahead, finish at TKOFF_ALT - 2 m (or at that distance), loiter there.
  - GUIDED: on entry loiter where the vehicle is; a reposition makes it fly to the target and
    loiter there until the next one (loiter navigation all the way, as ArduPlane).
  - AUTO: item 0 is home (ArduPilot flavour; PX4 starts at 0); DO_* items run at once; at the
    end ArduPilot flavour switches to RTL, PX4 flavour loiters.
  - RTL: fly home at RTL_ALTITUDE, loiter there.  LOITER / CIRCLE: loiter where entered.
  - MANUAL: no sticks in a simulator, so wings level at the current altitude.
  - A vehicle on the ground stays parked unless TAKEOFF mode or an AUTO NAV_TAKEOFF item
    makes it roll.

Time comes in as arguments (simulated t via `step`, wall time for the failsafe floor), so
the same inputs give the same flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import IntEnum

import numpy as np

from cap_companion.core.grid import GeoOrigin
from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, FLAVOURS, Mode, mode_name

from . import dynamics, guidance
from .dynamics import G_M_S2, AirframeParams, VehicleCommand, VehicleState
from .guidance import GuidanceParams
from .params import ParamTable


class Landed(IntEnum):
    """MAV_LANDED_STATE numbering."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3


class Result(IntEnum):
    """MAV_RESULT numbering."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    # MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME (newer than some pymavlink dialects, which
    # still call 9 ENUM_END): PX4's answer to a location command in a frame it refuses.
    UNSUPPORTED_MAV_FRAME = 9


class Severity(IntEnum):
    """MAV_SEVERITY numbering."""

    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True)
class Outcome:
    result: Result
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.result == Result.ACCEPTED


ACCEPTED = Outcome(Result.ACCEPTED)


@dataclass(frozen=True)
class Event:
    """Something that happened to one vehicle; `statustext` ones are worth a STATUSTEXT."""

    t_s: float
    vehicle: int
    kind: str
    text: str
    severity: Severity = Severity.INFO
    statustext: bool = True
    data: dict = field(default_factory=dict)


# MAV_CMD numbers of the mission items the simulator flies.
CMD_NAV_WAYPOINT = 16
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_LOITER_TURNS = 18
CMD_NAV_LOITER_TIME = 19
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_TAKEOFF = 22
CMD_NAV_LOITER_TO_ALT = 31
CMD_DO_JUMP = 177
CMD_DO_CHANGE_SPEED = 178
NAV_COMMANDS = frozenset({CMD_NAV_WAYPOINT, CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TURNS,
                          CMD_NAV_LOITER_TIME, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF,
                          CMD_NAV_LOITER_TO_ALT})
MISSION_COMMANDS = NAV_COMMANDS | {CMD_DO_JUMP, CMD_DO_CHANGE_SPEED}
_LOITER_COMMANDS = frozenset({CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TURNS, CMD_NAV_LOITER_TIME,
                              CMD_NAV_LOITER_TO_ALT})
_MAX_DO_CHAIN = 64  # DO_JUMP loops with no NAV item in between must not hang the sim


@dataclass(frozen=True)
class MissionItem:
    """A mission item as uploaded (raw MISSION_ITEM_INT fields, kept for download) plus its
    position resolved by the adapter: ENU metres and altitude above home, or None for
    DO_* items and for lat/lon 0/0 ("here")."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = 0
    pos_enu_m: tuple[float, float] | None = None
    alt_rel_m: float | None = None


@dataclass(frozen=True)
class FenceBox:
    """The search rectangle in ENU metres; the fence is this grown by FENCE_MARGIN."""

    x_min_m: float
    y_min_m: float
    x_max_m: float
    y_max_m: float

    def contains(self, pos_enu_m: np.ndarray, margin_m: np.ndarray | float) -> np.ndarray:
        pos = np.asarray(pos_enu_m, dtype=np.float64)
        m = np.asarray(margin_m, dtype=np.float64)
        x, y = pos[..., 0], pos[..., 1]
        return ((x >= self.x_min_m - m) & (x <= self.x_max_m + m)
                & (y >= self.y_min_m - m) & (y <= self.y_max_m + m))


# Navigation kinds: what the lateral controller does for a vehicle this step.
NAV_PARKED = 0  # on the ground, not moving
NAV_ROLL = 1  # takeoff ground roll, wings level
NAV_LEVEL = 2  # wings level, heading held
NAV_TRACK = 3  # follow the line origin -> target
NAV_LOITER = 4  # hold a circle
NAV_CLIMB = 5  # takeoff climb-out: level below TKOFF_LVL_ALT, then head for the loiter point
NAV_SINK = 6  # PX4: a takeoff cut short by a mode change; wings level, sinking to the ground
NAV_TAXI = 7  # PX4: a takeoff to an altitude it is already at; rolls on, never rotates

_FAR_M = 10_000.0  # "straight ahead" point for takeoffs without a distance limit
_ARRIVE_SLACK_M = 10.0
_TAKEOFF_ALT_SLACK_M = 2.0
MIN_TAKEOFF_ALT_M = 10.0
# PX4's fixed-wing takeoff is complete once the altitude exceeds the takeoff altitude; the
# simulated altitude loop approaches its target without overshoot, so allow this much.
PX4_TAKEOFF_ALT_SLACK_M = 1.0
TAXI_SPEED_M_S = 8.0  # the real PX4 rolled at 6-9 m/s on the runway after a failed takeoff


class Autopilot:
    """Modes and navigation of N simulated fixed-wing vehicles."""

    def __init__(
        self, params: ParamTable, geo: GeoOrigin, home_enu_m: np.ndarray,
        home_alt_amsl_m: np.ndarray, heading_rad: np.ndarray | float = 0.0, *,
        airframe: AirframeParams | None = None, guidance_params: GuidanceParams | None = None,
        fence: FenceBox | None = None, flavour: str = FLAVOUR_ARDUPILOT, boot_s: float = 3.0,
    ) -> None:
        if flavour not in FLAVOURS:
            raise ValueError(f"flavour must be one of {FLAVOURS}, not {flavour!r}")
        home = np.array(home_enu_m, dtype=np.float64).reshape(-1, 2)
        n = home.shape[0]
        if params.n != n:
            raise ValueError(f"params are for {params.n} vehicles, homes for {n}")
        self.n = n
        self.params = params
        self.geo = geo
        self.fence = fence
        self.flavour = flavour
        self.boot_s = float(boot_s)
        self._base_airframe = airframe or AirframeParams()
        self.guidance = guidance_params or GuidanceParams()
        self._airframe_cache: tuple[int, AirframeParams] | None = None
        self.t_s = 0.0
        self.last_dt_s = 0.0

        self.home_enu_m = home.copy()
        self.home_alt_amsl_m = np.broadcast_to(
            np.asarray(home_alt_amsl_m, dtype=np.float64), (n,)).copy()
        self.state = dynamics.initial_state(home, heading_rad, 0.0, 0.0)
        self.prev_state = self.state

        self.mode = np.full(n, int(Mode.MANUAL), dtype=np.int64)
        self.armed = np.zeros(n, dtype=bool)
        self.landed = np.full(n, int(Landed.ON_GROUND), dtype=np.int64)
        self.nav = np.full(n, NAV_PARKED, dtype=np.int64)
        self.origin_enu_m = home.copy()
        self.target_enu_m = home.copy()
        self.center_enu_m = home.copy()
        self.radius_override_m = np.full(n, np.nan)  # signed; NaN = WP_LOITER_RAD
        self.loiter_dir = np.zeros(n)  # +1 cw, -1 ccw, 0 = sign of the radius
        self.alt_target_m = np.zeros(n)
        self.airspeed_override_m_s = np.full(n, np.nan)
        self.accept_radius_m = np.full(n, np.nan)  # NaN = WP_RADIUS
        # Loiter holds of AUTO items: duration (NaN = forever), start once on the circle.
        self.hold_s = np.full(n, np.nan)
        self.hold_start_s = np.full(n, np.nan)
        self.hold_needs_alt = np.zeros(n, dtype=bool)
        self.arrival_pending = np.zeros(n, dtype=bool)  # GUIDED / RTL: say when on the circle
        # Takeoff.
        self.takeoff_start_m = home.copy()
        self.takeoff_alt_m = np.zeros(n)
        self.takeoff_dist_m = np.zeros(n)
        self.takeoff_alt_request_m = np.full(n, np.nan)  # NAV_TAKEOFF command, NaN = TKOFF_ALT
        # Missions.
        self.missions: list[list[MissionItem]] = [[] for _ in range(n)]
        self.mission_seq = np.zeros(n, dtype=np.int64)
        self.mission_complete = np.zeros(n, dtype=bool)
        self.last_wp_enu_m = home.copy()
        self._jumps: list[dict[int, int]] = [{} for _ in range(n)]
        # Link-loss failsafe.
        self.last_hb_t_s = np.full(n, -np.inf)
        self.last_hb_wall_s = np.full(n, -np.inf)
        self.fs_active = np.zeros(n, dtype=bool)
        self.fs_pending = np.zeros(n, dtype=bool)
        # Geofence.
        self.fence_breached = np.zeros(n, dtype=bool)
        self.fence_breach_count = np.zeros(n, dtype=np.int64)
        self.fence_breach_t_s = np.zeros(n)
        self._events: list[Event] = []

    # --- derived settings ----------------------------------------------------------------

    @property
    def airframe(self) -> AirframeParams:
        """The airframe in the current SIM_WIND_* wind, able to bank as far as the largest
        ROLL_LIMIT_DEG (each vehicle's own limit is applied to its command); cached per
        parameter version."""
        version = self.params.version
        if self._airframe_cache is None or self._airframe_cache[0] != version:
            speed = self.params.value("SIM_WIND_SPD", 0)
            from_rad = math.radians(self.params.value("SIM_WIND_DIR", 0))
            # The wind blows *from* SIM_WIND_DIR, so it pushes toward the opposite bearing.
            wind = (-speed * math.sin(from_rad), -speed * math.cos(from_rad))
            bank = float(np.max(self.params.array("ROLL_LIMIT_DEG")))
            airframe = replace(dynamics.with_wind(self._base_airframe, wind),
                               bank_limit_deg=bank)
            self._airframe_cache = (version, airframe)
        return self._airframe_cache[1]

    def _roll_limit_rad(self) -> np.ndarray:
        return np.radians(self.params.array("ROLL_LIMIT_DEG"))

    def loiter_radius_m(self) -> np.ndarray:
        """(N,) radius each vehicle loiters at: requested, never below its minimum turn
        radius V^2 / (g tan(bank limit)) at the current airspeed."""
        requested = np.where(np.isnan(self.radius_override_m),
                             self.params.array("WP_LOITER_RAD"), self.radius_override_m)
        v = np.maximum(self.state.airspeed_m_s, self._base_airframe.airspeed_min_m_s)
        min_turn = v * v / (G_M_S2 * np.tan(self._roll_limit_rad()))
        return np.maximum(np.abs(requested), min_turn)

    def _loiter_direction(self) -> np.ndarray:
        requested = np.where(np.isnan(self.radius_override_m),
                             self.params.array("WP_LOITER_RAD"), self.radius_override_m)
        by_sign = np.where(requested < 0, -1.0, 1.0)
        return np.where(self.loiter_dir != 0, self.loiter_dir, by_sign)

    def airspeed_target_m_s(self) -> np.ndarray:
        return np.where(np.isnan(self.airspeed_override_m_s),
                        self.params.array("AIRSPEED_CRUISE"), self.airspeed_override_m_s)

    def _on_ground(self, i: int) -> bool:
        return self.landed[i] == Landed.ON_GROUND or self.nav[i] == NAV_ROLL

    def fence_enabled(self) -> np.ndarray:
        if self.fence is None:
            return np.zeros(self.n, dtype=bool)
        return self.params.array("FENCE_ENABLE") > 0.5

    def inside_fence(self, pos_enu_m: np.ndarray, vehicle: int) -> bool:
        if self.fence is None or not self.fence_enabled()[vehicle]:
            return True
        margin = self.params.value("FENCE_MARGIN", vehicle)
        return bool(self.fence.contains(np.asarray(pos_enu_m), margin))

    def current_target_enu_m(self, i: int) -> np.ndarray:
        """Where vehicle i is going: the end of its line, its loiter centre, or here."""
        if self.nav[i] == NAV_TRACK:
            return self.target_enu_m[i].copy()
        if self.nav[i] in (NAV_LOITER, NAV_CLIMB):
            return self.center_enu_m[i].copy()
        return self.state.pos_enu_m[i].copy()

    def prearm_ok(self) -> np.ndarray:
        """(N,) pre-arm checks pass (the SYS_STATUS PREARM_CHECK health bit); ARMING_CHECK
        0 skips them."""
        ok = np.full(self.n, self.t_s >= self.boot_s)
        if self.fence is not None:
            ok &= ~self.fence_enabled() | self.fence.contains(
                self.state.pos_enu_m, self.params.array("FENCE_MARGIN"))
        return ok | (self.params.array("ARMING_CHECK") == 0)

    def prearm_failures(self, i: int) -> list[str]:
        problems: list[str] = []
        if self.params.value("ARMING_CHECK", i) == 0:
            return problems
        if self.t_s < self.boot_s:
            problems.append("waiting for GPS and AHRS to settle")
        if not self.inside_fence(self.state.pos_enu_m[i], i):
            problems.append("vehicle outside the fence")
        return problems

    # --- events ---------------------------------------------------------------------------

    def _event(self, i: int, kind: str, text: str, severity: Severity = Severity.INFO,
               statustext: bool = True, **data: object) -> None:
        self._events.append(Event(self.t_s, int(i), kind, text, severity, statustext, data))

    def drain_events(self) -> list[Event]:
        events, self._events = self._events, []
        return events

    # --- navigation set-ups ---------------------------------------------------------------

    def _park(self, i: int) -> None:
        self.nav[i] = NAV_PARKED
        self.landed[i] = Landed.ON_GROUND
        self.alt_target_m[i] = 0.0

    def _track(self, i: int, target: np.ndarray, alt_m: float,
               origin: np.ndarray | None = None, accept_m: float = math.nan) -> None:
        self.nav[i] = NAV_TRACK
        self.origin_enu_m[i] = self.state.pos_enu_m[i] if origin is None else origin
        self.target_enu_m[i] = target
        self.alt_target_m[i] = alt_m
        self.accept_radius_m[i] = accept_m

    def _loiter(self, i: int, center: np.ndarray, alt_m: float,
                radius_m: float = math.nan, direction: float = 0.0,
                hold_s: float = math.nan, hold_needs_alt: bool = False) -> None:
        """Hold a circle. From outside it the loiter controller first flies at the centre
        (L1 capture) and turns onto the circle near it, which is how ArduPlane flies to a
        GUIDED point, home in RTL and AUTO loiter items (update_loiter all the way)."""
        self.nav[i] = NAV_LOITER
        self.center_enu_m[i] = center
        self.alt_target_m[i] = alt_m
        self.radius_override_m[i] = radius_m
        self.loiter_dir[i] = direction
        self.hold_s[i] = hold_s
        self.hold_start_s[i] = math.nan
        self.hold_needs_alt[i] = hold_needs_alt
        self.arrival_pending[i] = False

    def _planned_radius_m(self, i: int) -> float:
        """Loiter radius at the speed the vehicle will fly (not the one it has now)."""
        requested = self.radius_override_m[i]
        if math.isnan(requested):
            requested = self.params.value("WP_LOITER_RAD", i)
        v = max(float(self.airspeed_target_m_s()[i]), float(self.state.airspeed_m_s[i]))
        limit = math.radians(self.params.value("ROLL_LIMIT_DEG", i))
        return max(abs(requested), v * v / (G_M_S2 * math.tan(limit)))

    def _loiter_here(self, i: int) -> None:
        self._loiter(i, self.state.pos_enu_m[i].copy(), float(self.state.alt_m[i]))

    def _start_takeoff(self, i: int, alt_m: float, dist_m: float) -> None:
        """Begin a takeoff: ground roll if on the ground, else a climb-out from here."""
        pos = self.state.pos_enu_m[i].copy()
        heading = float(self.state.heading_rad[i])
        self.takeoff_start_m[i] = pos
        self.takeoff_alt_m[i] = alt_m
        self.takeoff_dist_m[i] = dist_m
        ahead = min(dist_m, _FAR_M)
        self.center_enu_m[i] = pos + ahead * np.array([math.sin(heading), math.cos(heading)])
        self.radius_override_m[i] = math.nan
        self.loiter_dir[i] = 0.0
        if self.flavour == FLAVOUR_PX4 and alt_m <= float(self.state.alt_m[i]):
            self._px4_takeoff_already_high(i)
            return
        if self.landed[i] == Landed.ON_GROUND:
            self.nav[i] = NAV_ROLL
            self.landed[i] = Landed.TAKEOFF
            self.alt_target_m[i] = 0.0
            self._event(i, "takeoff", f"Takeoff to {alt_m:.0f}m heading "
                        f"{math.degrees(heading) % 360:.0f} deg", alt_m=alt_m)
        else:
            self.nav[i] = NAV_CLIMB
            self.alt_target_m[i] = alt_m
            self._event(i, "takeoff", f"Climbing to {alt_m:.0f}m then loitering", alt_m=alt_m)

    def _px4_takeoff_already_high(self, i: int) -> None:
        """PX4 clamps a takeoff altitude below the vehicle to where it is ("Already higher
        than takeoff altitude"): on the runway the plane rolls on without ever climbing (as
        the real one did), in the air the takeoff is complete at once."""
        self._event(i, "takeoff", "Already higher than takeoff altitude", Severity.WARNING)
        self.takeoff_alt_m[i] = float(self.state.alt_m[i])
        if self.landed[i] == Landed.ON_GROUND:
            self.nav[i] = NAV_TAXI
            self.alt_target_m[i] = 0.0
            return
        self._takeoff_complete(i)

    def _fail_takeoff(self, i: int) -> None:
        """PX4: a mode change before the takeoff is complete. The real plane (SIH airframe,
        runway takeoff cut at 20 m by a switch to Hold) lost speed and sank back onto the
        runway at about 4 m/s; here it flies on wings level at minimum speed, sinks at the
        airframe's sink limit and is parked once down. Commands for the new mode are taken
        but not flown until a new takeoff."""
        self.landed[i] = Landed.IN_AIR
        self.nav[i] = NAV_SINK
        self.alt_target_m[i] = 0.0
        self.fs_pending[i] = False
        self.takeoff_alt_request_m[i] = math.nan
        self._event(i, "takeoff_failed", "Takeoff interrupted before it completed: sinking "
                    f"from {self.state.alt_m[i]:.0f}m", Severity.WARNING)

    def _rtl(self, i: int) -> None:
        rtl_alt = self.params.value("RTL_ALTITUDE", i)
        alt = float(self.state.alt_m[i]) if rtl_alt < 0 else rtl_alt
        radius = self.params.value("RTL_RADIUS", i)
        self._loiter(i, self.home_enu_m[i].copy(), alt,
                     radius_m=radius if radius != 0 else math.nan)
        self.arrival_pending[i] = True

    # --- modes ----------------------------------------------------------------------------

    def _enter(self, i: int, mode: Mode, reason: str) -> None:
        """Switch vehicle i to `mode` (already validated) and set up its navigation."""
        changed = self.mode[i] != mode
        self.mode[i] = mode
        if changed:
            self._event(i, "mode", f"Mode {mode.name}", statustext=False,
                        mode=int(mode), name=mode.name, reason=reason)
        self.hold_s[i] = math.nan
        if self._on_ground(i):
            self._enter_on_ground(i, mode)
            return
        if self.nav[i] == NAV_SINK and mode != Mode.TAKEOFF:
            return  # a failed PX4 takeoff: still sinking, whatever the mode
        if self.flavour == FLAVOUR_PX4 and self.landed[i] == Landed.TAKEOFF and changed:
            self._fail_takeoff(i)
            return
        if self.landed[i] == Landed.TAKEOFF:
            self.landed[i] = Landed.IN_AIR  # a mode change ends the takeoff climb
            self.fs_pending[i] = False
        alt_now = float(self.state.alt_m[i])
        if mode == Mode.MANUAL:
            self.nav[i] = NAV_LEVEL
            self.alt_target_m[i] = alt_now
        elif mode in (Mode.CIRCLE, Mode.LOITER, Mode.GUIDED):
            self._loiter_here(i)
        elif mode == Mode.RTL:
            self._rtl(i)
        elif mode == Mode.TAKEOFF:
            alt = self._takeoff_alt(i)
            if alt_now >= alt and self.flavour != FLAVOUR_PX4:
                self._event(i, "takeoff", "Above TKOFF alt - loitering")
                self._loiter_here(i)
            else:
                self._start_takeoff(i, alt, self.params.value("TKOFF_DIST", i))
        elif mode == Mode.AUTO:
            self._resume_mission(i)

    def _enter_on_ground(self, i: int, mode: Mode) -> None:
        self._park(i)
        if not self.armed[i]:
            return
        if mode == Mode.TAKEOFF:
            self._start_takeoff(i, self._takeoff_alt(i), self.params.value("TKOFF_DIST", i))
        elif mode == Mode.AUTO:
            self._resume_mission(i)

    def _takeoff_alt(self, i: int) -> float:
        request = self.takeoff_alt_request_m[i]
        if not math.isnan(request):
            return float(request)
        alt = self.params.value("TKOFF_ALT", i)
        # PX4's MIS_TAKEOFF_ALT (2.5 m by default) is a multicopter's height: the simulated
        # plane climbs at least MIN_TAKEOFF_ALT_M, as for a low NAV_TAKEOFF.
        return max(alt, MIN_TAKEOFF_ALT_M) if self.flavour == FLAVOUR_PX4 else alt

    def set_mode(self, i: int, mode: Mode, reason: str = "GCS") -> Outcome:
        if mode == Mode.AUTO and not self._has_mission(i):
            return Outcome(Result.FAILED, "AUTO: mission is empty")
        if mode != Mode.TAKEOFF:
            self.takeoff_alt_request_m[i] = math.nan
        if self.mode[i] == mode:
            return ACCEPTED
        self._enter(i, mode, reason)
        return ACCEPTED

    # --- arming ---------------------------------------------------------------------------

    def arm(self, i: int, force: bool = False) -> Outcome:
        if self.armed[i]:
            return ACCEPTED
        problems = self.prearm_failures(i)
        if problems and not force:
            return Outcome(Result.FAILED, "PreArm: " + problems[0])
        self.armed[i] = True
        # ArduPilot sets home to where the vehicle arms.
        self.home_enu_m[i] = self.state.pos_enu_m[i]
        self._write_home_item(i)
        self._event(i, "armed", "Throttle armed", armed=True)
        self._enter(i, Mode(int(self.mode[i])), "arming")
        return ACCEPTED

    def disarm(self, i: int, force: bool = False) -> Outcome:
        if not self.armed[i]:
            return ACCEPTED
        flying = self.landed[i] != Landed.ON_GROUND and self.nav[i] != NAV_ROLL
        if flying and not force:
            return Outcome(Result.FAILED, "Disarm: vehicle is flying (force with 21196)")
        self.armed[i] = False
        self.fs_active[i] = False
        self.fs_pending[i] = False
        if self.landed[i] != Landed.ON_GROUND:
            if flying:
                self._event(i, "crash", "Disarmed in flight: vehicle down", Severity.CRITICAL)
            self._ground_vehicle(i)
        self._park(i)
        self._event(i, "disarmed", "Throttle disarmed", armed=False)
        return ACCEPTED

    def _ground_vehicle(self, i: int) -> None:
        idx = np.array([i])
        ground = VehicleState(
            pos_enu_m=self.state.pos_enu_m[idx], alt_m=np.zeros(1),
            heading_rad=self.state.heading_rad[idx], airspeed_m_s=np.zeros(1),
            bank_rad=np.zeros(1), climb_m_s=np.zeros(1))
        self.state = self.state.with_updates(idx, ground)

    # --- guided commands ------------------------------------------------------------------

    def _check_target(self, i: int, pos_enu_m: np.ndarray, alt_rel_m: float) -> Outcome | None:
        pos = np.asarray(pos_enu_m, dtype=np.float64)
        if pos.shape != (2,) or not np.all(np.isfinite(pos)):
            return Outcome(Result.DENIED, "target position is not finite")
        if not math.isnan(alt_rel_m) and alt_rel_m < 0:
            return Outcome(Result.DENIED, f"target altitude {alt_rel_m:.0f} m is below home")
        if not self.inside_fence(pos, i):
            return Outcome(Result.DENIED, "target is outside the fence")
        return None

    def reposition(self, i: int, pos_enu_m: np.ndarray, alt_rel_m: float = math.nan,
                   radius_m: float = math.nan, ccw: bool = False,
                   change_mode: bool = False) -> Outcome:
        """MAV_CMD_DO_REPOSITION: fly to a point and loiter there (GUIDED)."""
        problem = self._check_target(i, pos_enu_m, alt_rel_m)
        if problem:
            return problem
        if self.flavour == FLAVOUR_PX4:
            in_hold = self.mode[i] in (Mode.LOITER, Mode.GUIDED, Mode.CIRCLE)
            if not (change_mode or in_hold):
                return Outcome(Result.DENIED, "reposition needs the CHANGE_MODE flag")
        elif not (change_mode or self.mode[i] == Mode.GUIDED):
            return Outcome(Result.FAILED,
                           "reposition outside GUIDED needs the CHANGE_MODE flag (param2=1)")
        radius = radius_m if (not math.isnan(radius_m) and radius_m > 0) else math.nan
        self._goto(i, np.asarray(pos_enu_m, dtype=np.float64), alt_rel_m, radius, ccw)
        return ACCEPTED

    def guided_goto(self, i: int, pos_enu_m: np.ndarray,
                    alt_rel_m: float = math.nan) -> Outcome:
        """MISSION_ITEM_INT with current=2: ArduPilot's guided goto, GUIDED mode only."""
        problem = self._check_target(i, pos_enu_m, alt_rel_m)
        if problem:
            return problem
        if self.mode[i] != Mode.GUIDED:
            return Outcome(Result.FAILED, "guided goto needs GUIDED mode")
        self._goto(i, np.asarray(pos_enu_m, dtype=np.float64), alt_rel_m, math.nan, False)
        return ACCEPTED

    def _goto(self, i: int, pos: np.ndarray, alt_rel_m: float, radius_m: float,
              ccw: bool) -> None:
        if self.mode[i] != Mode.GUIDED:
            self.set_mode(i, Mode.GUIDED)
        alt = float(self.alt_target_m[i]) if math.isnan(alt_rel_m) else alt_rel_m
        direction = -1.0 if ccw else 0.0
        if self._on_ground(i) or self.nav[i] == NAV_SINK:
            self.center_enu_m[i] = pos
            self.radius_override_m[i] = radius_m
            self.loiter_dir[i] = direction
            return
        if self.landed[i] == Landed.TAKEOFF:
            self.landed[i] = Landed.IN_AIR
        self._loiter(i, pos, alt, radius_m, direction)
        self.arrival_pending[i] = True

    def takeoff(self, i: int, alt_rel_m: float = math.nan) -> Outcome:
        """MAV_CMD_NAV_TAKEOFF as PX4 handles it: switch to TAKEOFF (to `alt_rel_m` or
        TKOFF_ALT); the takeoff starts now if armed, else on arming. A plane does not take
        off to a few metres (MAVSDK asks for 2 m by default): below MIN_TAKEOFF_ALT_M it
        climbs to TKOFF_ALT instead. PX4 flavour: an altitude at or below the vehicle's means
        no climb at all (PX4 clamps it to the current altitude; on the runway the real plane
        just rolled on), and the finished takeoff switches to AUTO.LOITER by itself."""
        if not math.isnan(alt_rel_m) and alt_rel_m > 5000.0:
            return Outcome(Result.DENIED, f"takeoff altitude {alt_rel_m:.0f} m out of range")
        already_high = (self.flavour == FLAVOUR_PX4 and not math.isnan(alt_rel_m)
                        and alt_rel_m <= float(self.state.alt_m[i]))
        if not math.isnan(alt_rel_m) and alt_rel_m < MIN_TAKEOFF_ALT_M and not already_high:
            alt_rel_m = math.nan
        if (self.flavour == FLAVOUR_PX4 and not already_high and not math.isnan(alt_rel_m)
                and alt_rel_m < self.params.value("TKOFF_ALT", i)):
            alt_rel_m = math.nan  # PX4: MIS_TAKEOFF_ALT is also the least takeoff altitude
        self.takeoff_alt_request_m[i] = alt_rel_m
        if self.mode[i] == Mode.TAKEOFF:
            self._enter(i, Mode.TAKEOFF, "takeoff command")
        else:
            self.set_mode(i, Mode.TAKEOFF, "takeoff command")
        return ACCEPTED

    def change_altitude(self, i: int, alt_rel_m: float) -> Outcome:
        """New target altitude above home for the current navigation (GUIDED and the like);
        what SET_POSITION_TARGET_GLOBAL_INT and DO_CHANGE_ALTITUDE do on ArduPlane."""
        if not math.isfinite(alt_rel_m) or alt_rel_m < 0:
            return Outcome(Result.DENIED, f"altitude {alt_rel_m:g} m above home is invalid")
        if self._on_ground(i) or self.nav[i] == NAV_SINK:
            return Outcome(Result.FAILED, "altitude change needs a flying vehicle")
        self.alt_target_m[i] = alt_rel_m
        return ACCEPTED

    def change_speed(self, i: int, airspeed_m_s: float) -> Outcome:
        """DO_CHANGE_SPEED: as ArduPlane, only within [AIRSPEED_MIN, AIRSPEED_MAX] (and
        within what the simulated airframe flies)."""
        af = self._base_airframe
        if airspeed_m_s == -1 or airspeed_m_s == -2:
            self.airspeed_override_m_s[i] = math.nan  # -1: no change / -2: back to cruise
            return ACCEPTED
        lo = max(af.airspeed_min_m_s, self.params.value("AIRSPEED_MIN", i))
        hi = min(af.airspeed_max_m_s, self.params.value("AIRSPEED_MAX", i))
        if self.flavour == FLAVOUR_PX4:
            # PX4 takes a speed change in any auto mode (Hold too) and limits the setpoint
            # to FW_AIRSPD_MIN..FW_AIRSPD_MAX instead of refusing it.
            if not math.isfinite(airspeed_m_s) or airspeed_m_s <= 0:
                return Outcome(Result.DENIED, f"airspeed {airspeed_m_s:g} m/s invalid")
            if self.mode[i] not in (Mode.GUIDED, Mode.AUTO, Mode.LOITER, Mode.RTL,
                                    Mode.TAKEOFF):
                return Outcome(Result.FAILED, "speed change only in auto modes")
            self.airspeed_override_m_s[i] = min(max(airspeed_m_s, lo), max(lo, hi))
            return ACCEPTED
        if not (math.isfinite(airspeed_m_s) and lo <= airspeed_m_s <= hi):
            return Outcome(Result.DENIED, f"airspeed {airspeed_m_s:g} m/s outside "
                           f"[{lo:g}, {hi:g}] (AIRSPEED_MIN/AIRSPEED_MAX)")
        if self.mode[i] not in (Mode.GUIDED, Mode.AUTO):
            return Outcome(Result.FAILED, "speed change only in GUIDED or AUTO")
        self.airspeed_override_m_s[i] = airspeed_m_s
        return ACCEPTED

    def set_home(self, i: int, pos_enu_m: np.ndarray | None = None,
                 alt_amsl_m: float | None = None) -> Outcome:
        """MAV_CMD_DO_SET_HOME: here (None) or a given point."""
        if pos_enu_m is None:
            pos = self.state.pos_enu_m[i].copy()
            alt_amsl = self.home_alt_amsl_m[i] + float(self.state.alt_m[i])
        else:
            pos = np.asarray(pos_enu_m, dtype=np.float64)
            if pos.shape != (2,) or not np.all(np.isfinite(pos)):
                return Outcome(Result.DENIED, "home position is not finite")
            alt_amsl = float(alt_amsl_m if alt_amsl_m is not None else self.home_alt_amsl_m[i])
        # Altitudes stay "above home": shift them with the home altitude.
        shift = alt_amsl - self.home_alt_amsl_m[i]
        if shift:
            idx = np.array([i])
            moved = replace(self.state.select(idx), alt_m=self.state.alt_m[idx] - shift)
            self.state = self.state.with_updates(idx, moved)
            self.alt_target_m[i] -= shift
        self.home_enu_m[i] = pos
        self.home_alt_amsl_m[i] = alt_amsl
        self._write_home_item(i)
        if self.mode[i] == Mode.RTL and not self._on_ground(i):
            self._rtl(i)
        self._event(i, "home", "Home set", statustext=False)
        return ACCEPTED

    def heartbeat(self, i: int, wall_s: float) -> None:
        """A GCS or companion HEARTBEAT arrived for vehicle i."""
        self.last_hb_t_s[i] = self.t_s
        self.last_hb_wall_s[i] = wall_s
        if self.fs_active[i]:
            self.fs_active[i] = False
            self.fs_pending[i] = False
            self._event(i, "failsafe_cleared", "Failsafe cleared: GCS heartbeat back")

    # --- missions -------------------------------------------------------------------------

    def _start_index(self) -> int:
        return 1 if self.flavour == FLAVOUR_ARDUPILOT else 0

    def _has_mission(self, i: int) -> bool:
        return len(self.missions[i]) > self._start_index()

    def _home_item(self, i: int) -> MissionItem:
        lat, lon = self.geo.to_lat_lon_deg(self.home_enu_m[i])
        return MissionItem(seq=0, frame=0, command=CMD_NAV_WAYPOINT, autocontinue=1,
                           x=round(float(lat) * 1e7), y=round(float(lon) * 1e7),
                           z=float(self.home_alt_amsl_m[i]),
                           pos_enu_m=(float(self.home_enu_m[i, 0]),
                                      float(self.home_enu_m[i, 1])), alt_rel_m=0.0)

    def _write_home_item(self, i: int) -> None:
        # ArduPilot keeps home in mission slot 0 and rewrites it whenever home changes.
        if self.flavour == FLAVOUR_ARDUPILOT and self.missions[i]:
            self.missions[i][0] = self._home_item(i)

    def mission_for_download(self, i: int) -> list[MissionItem]:
        """The stored mission; ArduPilot flavour always has at least the home item."""
        if self.flavour == FLAVOUR_ARDUPILOT and not self.missions[i]:
            return [self._home_item(i)]
        return list(self.missions[i])

    def set_mission(self, i: int, items: list[MissionItem]) -> None:
        """Replace vehicle i's mission (already validated by the adapter)."""
        self.missions[i] = [replace(it, seq=k) for k, it in enumerate(items)]
        self._write_home_item(i)
        self._jumps[i] = {}
        self.mission_seq[i] = self._start_index()
        self.mission_complete[i] = False
        self._event(i, "mission", f"Mission with {len(items)} items", statustext=False,
                    count=len(items))
        if self.mode[i] == Mode.AUTO:
            if self._has_mission(i):
                self._resume_mission(i)
            else:
                self.set_mode(i, Mode.RTL if self.flavour == FLAVOUR_ARDUPILOT else Mode.LOITER,
                              "mission cleared")

    def set_mission_current(self, i: int, seq: int) -> Outcome:
        items = self.missions[i]
        if self.flavour == FLAVOUR_ARDUPILOT and seq == 0:
            seq = 1  # slot 0 is home, ArduPilot moves on to the first real item
        if not 0 <= seq < len(items):
            return Outcome(Result.DENIED, f"mission item {seq} does not exist "
                           f"({len(items)} items)")
        self.mission_seq[i] = seq
        self.mission_complete[i] = False
        if self.mode[i] == Mode.AUTO:
            self._run_item(i, seq)
        return ACCEPTED

    def start_mission(self, i: int) -> Outcome:
        if not self._has_mission(i):
            return Outcome(Result.FAILED, "AUTO: mission is empty")
        self.mission_complete[i] = False
        self._jumps[i] = {}
        self.mission_seq[i] = self._start_index()
        if self.mode[i] == Mode.AUTO:
            self._resume_mission(i)
            return ACCEPTED
        return self.set_mode(i, Mode.AUTO, "mission start")

    def _resume_mission(self, i: int) -> None:
        start = self._start_index()
        seq = int(self.mission_seq[i])
        if self.mission_complete[i] or not start <= seq < len(self.missions[i]):
            seq = start
            self._jumps[i] = {}
            self.mission_complete[i] = False
        self.last_wp_enu_m[i] = self.state.pos_enu_m[i]
        self._run_item(i, seq)

    def _run_item(self, i: int, idx: int) -> None:
        """Make item idx (after any DO_* items there) the current item of vehicle i."""
        items = self.missions[i]
        for _ in range(_MAX_DO_CHAIN):
            if idx >= len(items):
                self._finish_mission(i)
                return
            item = items[idx]
            if item.command == CMD_DO_JUMP:
                idx = self._jump(i, idx, item)
                continue
            if item.command == CMD_DO_CHANGE_SPEED:
                if item.param2 > 0:
                    af = self._base_airframe
                    self.airspeed_override_m_s[i] = float(np.clip(
                        item.param2, af.airspeed_min_m_s, af.airspeed_max_m_s))
                idx += 1
                continue
            break
        else:
            self._event(i, "mission_error", "Mission: DO_JUMP loop without a NAV item",
                        Severity.WARNING)
            self._enter(i, Mode.RTL, "mission error")
            return
        self.mission_seq[i] = idx
        self._event(i, "mission_current", f"Mission: {idx}", statustext=False, seq=idx)
        self._fly_item(i, item)

    def _jump(self, i: int, idx: int, item: MissionItem) -> int:
        target, repeat = int(item.param1), int(item.param2)
        done = self._jumps[i].get(idx, 0)
        if repeat < 0 or done < repeat:
            self._jumps[i][idx] = done + 1
            return target
        return idx + 1

    def _item_target(self, i: int, item: MissionItem) -> tuple[np.ndarray, float]:
        pos = (np.array(item.pos_enu_m, dtype=np.float64) if item.pos_enu_m is not None
               else self.state.pos_enu_m[i].copy())
        alt = float(item.alt_rel_m) if item.alt_rel_m is not None else float(
            self.alt_target_m[i])
        return pos, alt

    def _fly_item(self, i: int, item: MissionItem) -> None:
        cmd = item.command
        self.hold_s[i] = math.nan
        if cmd == CMD_NAV_TAKEOFF:
            alt = float(item.alt_rel_m) if item.alt_rel_m is not None else self.params.value(
                "TKOFF_ALT", i)
            if self._on_ground(i):
                self._park(i)
                if self.armed[i]:
                    self._start_takeoff(i, alt, math.inf)
            elif float(self.state.alt_m[i]) >= alt - _TAKEOFF_ALT_SLACK_M:
                self._item_done(i)
            else:
                self._start_takeoff(i, alt, math.inf)
            return
        if self._on_ground(i):
            self._park(i)  # no takeoff item: a plane on the ground stays there
            if self.armed[i]:
                self._event(i, "mission_ground", f"AUTO: item {item.seq} is not a NAV_TAKEOFF,"
                            " staying on the ground", Severity.WARNING)
            return
        if cmd == CMD_NAV_WAYPOINT:
            pos, alt = self._item_target(i, item)
            accept = item.param2 if item.param2 > 0 else math.nan
            self._track(i, pos, alt, origin=self.last_wp_enu_m[i].copy(), accept_m=accept)
        elif cmd == CMD_NAV_RETURN_TO_LAUNCH:
            self._rtl(i)
        elif cmd in _LOITER_COMMANDS:
            pos, alt = self._item_target(i, item)
            radius = item.param2 if cmd == CMD_NAV_LOITER_TO_ALT else item.param3
            self._loiter(i, pos, alt, radius_m=radius if radius != 0 else math.nan)
            self._start_hold(i, item)  # counts from the arrival on the circle

    def _start_hold(self, i: int, item: MissionItem) -> None:
        """The loiter of an AUTO loiter item has begun: how long it lasts."""
        cmd = item.command
        if cmd == CMD_NAV_LOITER_TIME:
            self.hold_s[i] = max(item.param1, 0.0)
        elif cmd == CMD_NAV_LOITER_TURNS:
            r = float(self._planned_radius_m(i))
            speed = float(self.airspeed_target_m_s()[i])
            self.hold_s[i] = max(item.param1, 0.0) * 2.0 * math.pi * r / speed
        elif cmd == CMD_NAV_LOITER_TO_ALT:
            self.hold_s[i] = 0.0
            self.hold_needs_alt[i] = True

    def _item_done(self, i: int) -> None:
        seq = int(self.mission_seq[i])
        self._event(i, "mission_item_reached", f"Reached waypoint #{seq}", seq=seq)
        self.last_wp_enu_m[i] = (self.target_enu_m[i].copy() if self.nav[i] == NAV_TRACK
                                 else self.state.pos_enu_m[i].copy())
        self._run_item(i, seq + 1)

    def _finish_mission(self, i: int) -> None:
        self.mission_complete[i] = True
        if self.flavour == FLAVOUR_PX4:
            self._event(i, "mission_complete", "Mission finished, loitering")
            self._enter(i, Mode.LOITER, "mission end")
        else:
            self._event(i, "mission_complete", "Mission complete, changing mode to RTL")
            self._enter(i, Mode.RTL, "mission end")

    # --- the step -------------------------------------------------------------------------

    def step(self, dt_s: float, wall_s: float = math.inf) -> None:
        """Advance every vehicle by dt_s simulated seconds."""
        self._check_failsafe(wall_s)
        self._check_fence()
        self._advance_navigation()
        command = self._command()
        prev = self.state
        new = dynamics.step(prev, command, dt_s, self.airframe)
        self.prev_state = prev
        self.state = self._hold_on_ground(prev, new, dt_s)
        self.t_s += dt_s
        self.last_dt_s = dt_s

    def _check_failsafe(self, wall_s: float) -> None:
        p = self.params
        candidates = ((p.array("FS_GCS_ENABL") > 0.5) & self.armed & ~self.fs_active
                      & (self.landed != Landed.ON_GROUND) & np.isfinite(self.last_hb_t_s))
        if not candidates.any():
            return
        quiet_s = self.t_s - self.last_hb_t_s
        lost = (candidates & (quiet_s >= p.array("FS_LONG_TIMEOUT"))
                & (wall_s - self.last_hb_wall_s >= p.array("SIM_FS_WALL_S")))
        for i in np.flatnonzero(lost):
            self.fs_active[i] = True
            action = int(p.value("FS_LONG_ACTN", i))
            name = {0: "continue", 1: "RTL", 2: "LOITER"}[action]
            if self.landed[i] == Landed.TAKEOFF:
                self.fs_pending[i] = True
                name += " after takeoff"
            self._event(i, "failsafe", f"Failsafe: no GCS heartbeat {quiet_s[i]:.0f}s, {name}",
                        Severity.CRITICAL, action=action, quiet_s=float(quiet_s[i]))
            if not self.fs_pending[i]:
                self._failsafe_action(i)

    def _failsafe_action(self, i: int) -> None:
        action = int(self.params.value("FS_LONG_ACTN", i))
        if action == 1 and self.mode[i] != Mode.RTL:
            self._enter(i, Mode.RTL, "failsafe")
        elif action == 2 and self.mode[i] != Mode.LOITER:
            self._enter(i, Mode.LOITER, "failsafe")

    def _check_fence(self) -> None:
        if self.fence is None:
            return
        active = self.fence_enabled() & self.armed & (self.landed != Landed.ON_GROUND)
        if not (active.any() or self.fence_breached.any()):
            return
        inside = self.fence.contains(self.state.pos_enu_m, self.params.array("FENCE_MARGIN"))
        breach = active & ~inside
        for i in np.flatnonzero(breach & ~self.fence_breached):
            self.fence_breached[i] = True
            self.fence_breach_count[i] += 1
            self.fence_breach_t_s[i] = self.t_s
            # FENCE_ACTION 1 RTL; 2 LOITER and -1 (no action) only via PX4's GF_ACTION
            act = {1: Mode.RTL, 2: Mode.LOITER}.get(int(self.params.value("FENCE_ACTION", i)))
            self._event(i, "fence_breach", "Fence breached" + (f": {act.name}" if act else ""),
                        Severity.CRITICAL, count=int(self.fence_breach_count[i]))
            if act is not None and self.mode[i] != act:
                self._enter(i, act, "fence breach")
        for i in np.flatnonzero(self.fence_breached & ~breach):
            self.fence_breached[i] = False
            self._event(i, "fence_clear", "Fence breach cleared")

    def _advance_navigation(self) -> None:
        st = self.state
        nav = self.nav
        rolling = nav == NAV_ROLL
        if rolling.any():
            rotate = self._base_airframe.airspeed_min_m_s
            for i in np.flatnonzero(rolling & (st.airspeed_m_s >= rotate)):
                self.nav[i] = NAV_CLIMB
                self.alt_target_m[i] = self.takeoff_alt_m[i]
        climbing = nav == NAV_CLIMB
        if climbing.any():
            if self.flavour == FLAVOUR_PX4:  # PX4: altitude only
                done = climbing & (st.alt_m >= self.takeoff_alt_m - PX4_TAKEOFF_ALT_SLACK_M)
            else:
                dist = np.hypot(*(st.pos_enu_m - self.takeoff_start_m).T)
                done = climbing & ((st.alt_m >= self.takeoff_alt_m - _TAKEOFF_ALT_SLACK_M)
                                   | (dist >= self.takeoff_dist_m))
            for i in np.flatnonzero(done):
                self._takeoff_complete(i)
        sinking = self.nav == NAV_SINK
        if sinking.any():
            for i in np.flatnonzero(sinking & (st.alt_m <= 0.0)):
                self._park(i)
                self._event(i, "takeoff_failed", "Takeoff failed: back on the ground",
                            Severity.WARNING)
        tracking = self.nav == NAV_TRACK
        if tracking.any():
            radius = np.where(np.isnan(self.accept_radius_m), self.params.array("WP_RADIUS"),
                              self.accept_radius_m)
            reached = tracking & guidance.waypoint_reached(
                st.pos_enu_m, self.origin_enu_m, self.target_enu_m, radius)
            for i in np.flatnonzero(reached):
                self._reached(i)
        holding = (self.nav == NAV_LOITER) & ~np.isnan(self.hold_s)
        if holding.any():
            self._advance_holds(holding)
        arriving = self.arrival_pending & (self.nav == NAV_LOITER)
        if arriving.any():
            on_circle = arriving & self._on_circle()
            for i in np.flatnonzero(on_circle):
                self.arrival_pending[i] = False
                self._event(i, "reached", "Reached target, loitering", statustext=False,
                            mode=mode_name(self.mode[i]))

    def _on_circle(self) -> np.ndarray:
        r = self.loiter_radius_m()
        dist = np.hypot(*(self.state.pos_enu_m - self.center_enu_m).T)
        return dist <= r + np.maximum(_ARRIVE_SLACK_M, 0.1 * r)

    def _advance_holds(self, holding: np.ndarray) -> None:
        st = self.state
        arrived = holding & np.isnan(self.hold_start_s) & self._on_circle()
        self.hold_start_s[arrived] = self.t_s
        alt_ok = ~self.hold_needs_alt | (np.abs(st.alt_m - self.alt_target_m) < 2.0)
        done = (holding & ~np.isnan(self.hold_start_s)
                & (self.t_s - self.hold_start_s >= self.hold_s) & alt_ok)
        for i in np.flatnonzero(done):
            self.hold_s[i] = math.nan
            if self.mode[i] == Mode.AUTO:
                self._item_done(i)

    def _takeoff_complete(self, i: int) -> None:
        self.landed[i] = Landed.IN_AIR
        self.takeoff_alt_request_m[i] = math.nan
        self._event(i, "takeoff_complete", f"Takeoff complete at {self.state.alt_m[i]:.0f}m")
        if self.mode[i] == Mode.AUTO:
            self.nav[i] = NAV_LEVEL
            self._item_done(i)
        elif self.flavour == FLAVOUR_PX4:
            # PX4's commander switches a finished takeoff to AUTO.LOITER (Hold), which
            # circles the takeoff waypoint (the start of the roll) at the takeoff altitude.
            self.mode[i] = Mode.LOITER
            self._event(i, "mode", "Mode LOITER", statustext=False, mode=int(Mode.LOITER),
                        name="LOITER", reason="takeoff complete")
            self._loiter(i, self.takeoff_start_m[i].copy(), float(self.takeoff_alt_m[i]))
        else:
            self._loiter(i, self.center_enu_m[i].copy(), float(self.takeoff_alt_m[i]))
        if self.fs_pending[i]:
            self.fs_pending[i] = False
            self._failsafe_action(i)

    def _reached(self, i: int) -> None:
        """A tracked line ended: an AUTO waypoint, or the last target of another mode."""
        if self.mode[i] == Mode.AUTO:
            self._item_done(i)
            return
        self._loiter(i, self.target_enu_m[i].copy(), float(self.alt_target_m[i]))

    def _command(self) -> VehicleCommand:
        st = self.state
        af = self.airframe
        nav = self.nav
        lvl_alt = self.params.array("TKOFF_LVL_ALT")
        tracking = nav == NAV_TRACK
        circling = (nav == NAV_LOITER) | ((nav == NAV_CLIMB) & (st.alt_m >= lvl_alt))
        bank = np.zeros(self.n)
        if tracking.any():
            accel = guidance.waypoint_accel(st, self.origin_enu_m, self.target_enu_m,
                                            self.guidance, af)
            bank = np.where(tracking, guidance.bank_from_accel(accel, af), bank)
        if circling.any():
            accel = guidance.loiter_accel(st, self.center_enu_m, self.loiter_radius_m(),
                                          self._loiter_direction(), self.guidance, af)
            bank = np.where(circling, guidance.bank_from_accel(accel, af), bank)
        limit = self._roll_limit_rad()
        bank = np.clip(bank, -limit, limit)
        alt = np.where(nav == NAV_PARKED, 0.0, self.alt_target_m)
        airspeed = self.airspeed_target_m_s()
        sinking = nav == NAV_SINK
        if sinking.any():  # no lift left: the slowest speed, the steepest sink
            airspeed = np.where(sinking, af.airspeed_min_m_s, airspeed)
            alt = np.where(sinking, -1000.0, alt)
        return VehicleCommand(bank_rad=bank, airspeed_m_s=airspeed, alt_m=alt)

    def _hold_on_ground(self, prev: VehicleState, new: VehicleState,
                        dt_s: float) -> VehicleState:
        """Parked vehicles do not move; a ground roll runs on the runway, not in the wind; a
        taxiing vehicle rolls at TAXI_SPEED_M_S; a sinking one stops at the ground."""
        nav = self.nav
        parked = nav == NAV_PARKED
        rolling = nav == NAV_ROLL
        taxiing = nav == NAV_TAXI
        sinking = nav == NAV_SINK
        if not (parked.any() or rolling.any() or taxiing.any() or sinking.any()):
            return new
        ground = parked | rolling | taxiing
        wind = np.asarray(self.airframe.wind_enu_m_s) * dt_s
        pos = np.where(parked[:, None], prev.pos_enu_m,
                       new.pos_enu_m - np.where(rolling[:, None], wind, 0.0))
        airspeed = np.where(parked, 0.0, new.airspeed_m_s)
        if taxiing.any():
            step = TAXI_SPEED_M_S * dt_s * np.stack(
                [np.sin(prev.heading_rad), np.cos(prev.heading_rad)], axis=-1)
            pos = np.where(taxiing[:, None], prev.pos_enu_m + step, pos)
            airspeed = np.where(taxiing, TAXI_SPEED_M_S, airspeed)
        alt = np.where(ground, 0.0, new.alt_m)
        climb = np.where(ground, 0.0, new.climb_m_s)
        if sinking.any():
            down = sinking & (alt <= 0.0)
            alt = np.where(down, 0.0, alt)
            climb = np.where(down, 0.0, climb)
        return VehicleState(
            pos_enu_m=pos,
            alt_m=alt,
            heading_rad=np.where(ground, prev.heading_rad, new.heading_rad),
            airspeed_m_s=airspeed,
            bank_rad=np.where(ground, 0.0, new.bank_rad),
            climb_m_s=climb,
        )

    # --- views for telemetry --------------------------------------------------------------

    def mode_names(self) -> list[str]:
        return [mode_name(m) for m in self.mode]

    def mission_state(self, i: int) -> int:
        """MISSION_STATE numbering: 1 none, 2 not started, 3 active, 5 complete."""
        if not self._has_mission(i):
            return 1
        if self.mission_complete[i]:
            return 5
        return 3 if self.mode[i] == Mode.AUTO else 2


__all__ = [
    "ACCEPTED", "CMD_DO_CHANGE_SPEED", "CMD_DO_JUMP", "CMD_NAV_LOITER_TIME",
    "CMD_NAV_LOITER_TO_ALT", "CMD_NAV_LOITER_TURNS", "CMD_NAV_LOITER_UNLIM",
    "CMD_NAV_RETURN_TO_LAUNCH", "CMD_NAV_TAKEOFF", "CMD_NAV_WAYPOINT", "FLAVOUR_ARDUPILOT",
    "FLAVOUR_PX4", "MISSION_COMMANDS", "NAV_COMMANDS", "Autopilot", "Event", "FenceBox",
    "Landed", "MissionItem", "Mode", "Outcome", "Result", "Severity",
]
