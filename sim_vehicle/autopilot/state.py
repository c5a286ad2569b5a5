"""The state every part of the autopilot shares: per-vehicle arrays, derived settings,
events, and the navigation set-ups (park, track a line, loiter, RTL) the modes build on."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, FLAVOURS, Mode
from swarm_shared.geo import GeoOrigin

from .. import dynamics
from ..dynamics import G_M_S2, AirframeParams
from ..guidance import GuidanceParams
from ..params import ParamTable
from .failsafe import FenceBox
from .geofence import Geofence
from .mission_items import MissionItem
from .outcomes import Event, Landed, Severity

# Navigation kinds: what the lateral controller does for a vehicle this step.
NAV_PARKED = 0  # on the ground, not moving
NAV_ROLL = 1  # takeoff ground roll, wings level
NAV_LEVEL = 2  # wings level, heading held
NAV_TRACK = 3  # follow the line origin -> target
NAV_LOITER = 4  # hold a circle
NAV_CLIMB = 5  # takeoff climb-out: level below TKOFF_LVL_ALT, then head for the loiter point
NAV_SINK = 6  # PX4: a takeoff cut short by a mode change; wings level, sinking to the ground
NAV_TAXI = 7  # PX4: a takeoff to an altitude it is already at; rolls on, never rotates


def isa_eas2tas_squared(alt_amsl_m: np.ndarray) -> np.ndarray:
    """(true / equivalent airspeed)^2 = sea-level / local air density in the ISA
    troposphere: how much wider a turn at the same bank is at that altitude."""
    h = np.clip(alt_amsl_m, -500.0, 11_000.0)
    return (1.0 - 2.25577e-5 * h) ** -4.2559


class AutopilotState:
    """Per-vehicle arrays of N simulated fixed-wing vehicles and the helpers every part of
    the autopilot uses; `Autopilot` adds modes, takeoff, missions, failsafe and the step."""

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
        # Each vehicle's boot clock starts here (BootMixin.boot_age_s); a reboot moves it.
        self.booted_at_s = np.zeros(n)
        # The EKF origin (GPS_GLOBAL_ORIGIN), set at each vehicle's GPS fix (navigation.step)
        # to where home is then; it never moves until a reboot. Meaningless while not set.
        self.ekf_origin_set = np.zeros(n, dtype=bool)
        self.ekf_origin_enu_m = home.copy()
        self.ekf_origin_alt_amsl_m = self.home_alt_amsl_m.copy()
        # ... and its latitude and longitude (deg), worked out when it is set.
        self.ekf_origin_lat_lon_deg: tuple[np.ndarray, np.ndarray] = (np.zeros(n),
                                                                       np.zeros(n))
        self.state = dynamics.initial_state(home, heading_rad, 0.0, 0.0)
        self.bank_command_rad = np.zeros(n)  # the last step's bank demand (nav_roll)
        self.prev_state = self.state

        # ArduPlane boots into MANUAL (its INITIAL_MODE); the recorded PX4 plane stood
        # disarmed in Hold (AUTO.LOITER: no RC, so no manual mode to be in).
        self.boot_mode = Mode.LOITER if flavour == FLAVOUR_PX4 else Mode.MANUAL
        self.mode = np.full(n, int(self.boot_mode), dtype=np.int64)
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
        # Geofence: uploaded zones per vehicle (none until a fence upload).
        self.geofences: list[Geofence] = [Geofence(()) for _ in range(n)]
        self._has_zones = np.zeros(n, dtype=bool)
        self._any_zones = False  # _has_zones.any(), kept by set_geofence for the step
        self.fence_breached = np.zeros(n, dtype=bool)
        self.fence_breach_count = np.zeros(n, dtype=np.int64)
        self.fence_breach_t_s = np.zeros(n)  # vehicle's boot clock, s
        # Parameters changed by a command for the running boot only, not stored: name ->
        # the stored value a reboot brings back (ArduPilot's DO_FENCE_ENABLE changes the
        # fence's runtime state, not FENCE_ENABLE in storage).
        self.unsaved: list[dict[str, float]] = [{} for _ in range(n)]
        # Battery (battery.py): the pack's draw and what the monitor integrated of it.
        self.batt_current_a = np.zeros(n)
        self.batt_voltage_v = params.array("SIM_BATT_VOLTAGE").copy()  # full, at rest
        self.batt_consumed_mah = np.zeros(n)  # drawn from the pack since it was full
        self.batt_energy_wh = np.zeros(n)
        # What the pack had given when this boot's monitor began: a monitor integrates the
        # current from its own boot, so after a reboot it reads 0 mAh used while the pack
        # stays as drawn (and its voltage with it).
        self.batt_monitor_zero_mah = np.zeros(n)
        self.batt_monitor_zero_wh = np.zeros(n)
        self.batt_low_since_s = np.full(n, np.nan)  # voltage below BATT_LOW_VOLT since
        self.batt_crt_since_s = np.full(n, np.nan)
        # ArduPilot: 0 none, 1 low, 2 critical; PX4: its warning, 3 emergency too (latched).
        self.batt_failsafe = np.zeros(n, dtype=np.int64)
        # PX4: a battery failsafe action holds (Hold for COM_FAIL_ACT_T, then Return) until a
        # mode change takes over, and when its Hold ends (NaN: no Hold running).
        self.batt_fs_active = np.zeros(n, dtype=bool)
        self.batt_fs_due_s = np.full(n, np.nan)
        # Rank (battery.ACTION_PRIORITY) of the last battery action run; none yet: any.
        self.batt_action_rank = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
        self._batt_thresholds_cache: tuple[int, tuple[bool, bool]] | None = None
        self.stat_flying_s = np.zeros(n)  # flight statistics (stats.py)
        self.stat_run_s = np.zeros(n)
        for i in range(n):
            self.count_boot(i)
        self._events: list[Event] = []

    def count_boot(self, i: int) -> None:
        """ArduPilot's AP_Stats::init: each boot adds one to STAT_BOOTCNT and saves it."""
        self.params.keep(i, "STAT_BOOTCNT", self.params.value("STAT_BOOTCNT", i) + 1)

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
        """(N,) radius each vehicle loiters at: requested, on ArduPlane grown with altitude as
        its L1 controller does, never below its minimum turn radius V^2 / (g tan(bank
        limit)) at the current airspeed."""
        requested = np.where(np.isnan(self.radius_override_m),
                             self.params.array("WP_LOITER_RAD"), self.radius_override_m)
        radius = np.abs(requested)
        if self.flavour != FLAVOUR_PX4:
            # AP_L1_Control::loiter_radius with NAVL1_LIM_BANK 0 (the default): the radius
            # times EAS2TAS squared, so that the bank it takes stays the same in thinner air.
            # Recorded at 684 m AMSL: 84.9 m for WP_LOITER_RAD 80 (wp_dist less the
            # cross-track error of NAV_CONTROLLER_OUTPUT); the ISA gives 85.5 m.
            radius = radius * isa_eas2tas_squared(self.home_alt_amsl_m + self.state.alt_m)
        v = np.maximum(self.state.airspeed_m_s, self._base_airframe.airspeed_min_m_s)
        min_turn = v * v / (G_M_S2 * np.tan(self._roll_limit_rad()))
        return np.maximum(radius, min_turn)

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

    def current_target_enu_m(self, i: int) -> np.ndarray:
        """Where vehicle i is going: the end of its line, its loiter centre, or here."""
        if self.nav[i] == NAV_TRACK:
            return self.target_enu_m[i].copy()
        if self.nav[i] in (NAV_LOITER, NAV_CLIMB):
            return self.center_enu_m[i].copy()
        return self.state.pos_enu_m[i].copy()

    def position_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) ENU metres and (N,) altitude above home of where each vehicle navigates
        to (what POSITION_TARGET_GLOBAL_INT reports): the end of its line, its loiter centre
        (in a takeoff the climb-out point at the takeoff altitude), else where it is."""
        nav = self.nav
        takeoff = (nav == NAV_ROLL) | (nav == NAV_CLIMB)
        to_centre = takeoff | (nav == NAV_LOITER)
        pos = np.where((nav == NAV_TRACK)[:, None], self.target_enu_m,
                       np.where(to_centre[:, None], self.center_enu_m, self.state.pos_enu_m))
        return pos, np.where(takeoff, self.takeoff_alt_m, self.alt_target_m)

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

    def _rtl(self, i: int) -> None:
        rtl_alt = self.params.value("RTL_ALTITUDE", i)
        alt = float(self.state.alt_m[i]) if rtl_alt < 0 else rtl_alt
        radius = self.params.value("RTL_RADIUS", i)
        self._loiter(i, self.home_enu_m[i].copy(), alt,
                     radius_m=radius if radius != 0 else math.nan)
        self.arrival_pending[i] = True
