"""Autopilot parameters of the simulated vehicles: names, ranges, per-vehicle values.

Names, defaults, units and types follow ArduPlane 4.7 where ArduPlane has the parameter
(AIRSPEED_CRUISE, ROLL_LIMIT_DEG, WP_LOITER_RAD, TKOFF_ALT, RTL_ALTITUDE, FS_LONG_TIMEOUT,
MAV_SYSID, MAV_GCS_SYSID, MAV1_* ...); names ArduPilot used before 4.7 (SYSID_THISMAV,
SYSID_MYGCS, SR0_*) are aliases that read and write the same value. The simulator's own
knobs start with SIM_. Every parameter here changes the simulation (or, like MAV_SYSID,
reports a fixed fact of it): there are no decorative entries. Values are floats in numpy
arrays with one entry per vehicle so the batched autopilot reads a whole column at once;
a `sim`-scope parameter (speedup, wind) is one value shared by every vehicle of the
process, so setting it on any vehicle sets it on all of them.

The PX4 flavour offers PX4's names instead (NAV_LOITER_RAD, NAV_ACC_RAD, MIS_TAKEOFF_ALT,
RTL_RETURN_ALT, NAV_DLL_ACT, COM_DL_LOSS_T, FW_AIRSPD_*, FW_R_LIM, GF_ACTION, MAV_SYS_ID,
and the battery failsafe's BAT_*_THR, COM_LOW_BAT_ACT, COM_FAIL_ACT_T, which are PX4's own)
with PX4's defaults and types (INT32 or REAL32 only): each but PX4's own is a view onto the
same columns the ArduPlane names drive (NAV_LOITER_RAD reads and writes the WP_LOITER_RAD
column, which the guidance flies), so both flavours fly one autopilot. On the wire a vehicle
offers only its flavour's names (`offers`); at start-up (--defaults, --param) either
flavour's names are accepted.

Pure: no I/O. The MAVLink adapter maps PARAM_SET / PARAM_REQUEST_* onto `ParamTable`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from . import battery
from .dynamics import AirframeParams
from .guidance import GuidanceParams

# MAV_PARAM_TYPE numbering, so the adapter can report values without a lookup table.
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

FLAVOUR_ARDUPILOT = "ardupilot"
FLAVOUR_PX4 = "px4"

SCOPE_VEHICLE = "vehicle"
SCOPE_SIM = "sim"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its valid range, whether it must be an integer, and what it does."""

    name: str
    default: float
    min_value: float
    max_value: float
    mav_type: int
    units: str
    description: str
    scope: str = SCOPE_VEHICLE
    aliases: tuple[str, ...] = ()  # older names of the same value
    readonly: str = ""  # non-empty: why it cannot be changed (a set to its value is a no-op)
    target: str = ""  # PX4 names: the column (ArduPlane name) this one is a view of

    @property
    def integer(self) -> bool:
        return self.mav_type != MAV_PARAM_TYPE_REAL32


def _f(name: str, default: float, lo: float, hi: float, units: str, text: str,
       scope: str = SCOPE_VEHICLE) -> ParamSpec:
    return ParamSpec(name, default, lo, hi, MAV_PARAM_TYPE_REAL32, units, text, scope)


def _i(name: str, default: float, lo: float, hi: float, units: str, text: str,
       mav_type: int = MAV_PARAM_TYPE_INT16, aliases: tuple[str, ...] = (),
       readonly: str = "") -> ParamSpec:
    return ParamSpec(name, default, lo, hi, mav_type, units, text, aliases=aliases,
                     readonly=readonly)


# Stream groups as ArduPilot 4.7 names them (MAVn_, n = 1 for the first MAVLink port,
# SERIAL0; SR0_ before 4.7); rates in simulated Hz.
STREAM_GROUPS = ("MAV1_EXT_STAT", "MAV1_POSITION", "MAV1_EXTRA1", "MAV1_EXTRA2",
                 "MAV1_EXTRA3")
# MAV_SYSID is the vehicle's system id, fixed by --instance: ArduPilot, too, only applies a
# new value after a reboot, which a simulated vehicle does not have.
SYSID_FIXED = "the system id is fixed by --instance (ArduPilot applies it after a reboot)"
STATS_KEPT = "the autopilot keeps it (flight statistics)"

SPECS: tuple[ParamSpec, ...] = (
    _i("MAV_SYSID", 1, 1, 255, "", "this vehicle's MAVLink system id", aliases=(
        "SYSID_THISMAV",), readonly=SYSID_FIXED),
    _i("MAV_GCS_SYSID", 255, 1, 255, "",
       "system id of the ground station: only its HEARTBEATs feed the GCS failsafe",
       aliases=("SYSID_MYGCS",)),
    _f("AIRSPEED_CRUISE", 22.0, 12.0, 45.0, "m/s", "cruise airspeed target"),
    _i("AIRSPEED_MIN", 9, 5, 100, "m/s",
       "lowest airspeed DO_CHANGE_SPEED may ask for (the airframe flies no slower than 12)"),
    _i("AIRSPEED_MAX", 22, 5, 100, "m/s",
       "highest airspeed DO_CHANGE_SPEED may ask for (the airframe flies no faster than 45)"),
    _f("ROLL_LIMIT_DEG", 65.0, 10.0, 80.0, "deg", "bank angle limit of the autopilot"),
    _i("WP_LOITER_RAD", 80, -5000, 5000, "m",
       "loiter radius, negative = counter-clockwise; never below the minimum turn radius"),
    _i("WP_RADIUS", 50, 1, 1000, "m", "waypoint acceptance radius"),
    _i("ARMING_CHECK", 1, 0, 0x7FFFFFFF, "",
       "pre-arm checks: 0 = none (arm at once, even during --boot-s or outside the fence), "
       "any other value = all", MAV_PARAM_TYPE_INT32),
    _i("TKOFF_ALT", 50, 5, 1000, "m", "TAKEOFF mode target altitude above home"),
    _i("TKOFF_DIST", 200, 10, 5000, "m",
       "distance ahead of the takeoff point where TAKEOFF mode loiters"),
    _i("TKOFF_LVL_ALT", 10, 0, 50, "m", "wings held level below this altitude on takeoff"),
    _f("RTL_ALTITUDE", 100.0, -1.0, 5000.0, "m",
       "RTL altitude above home, -1 = keep the current altitude"),
    _i("RTL_RADIUS", 0, -5000, 5000, "m", "loiter radius at home, 0 = WP_LOITER_RAD"),
    _i("RTL_AUTOLAND", 0, 0, 3, "",
       "0 = loiter at home after RTL; landing (1-3) is not simulated", MAV_PARAM_TYPE_INT8),
    _i("FS_GCS_ENABL", 0, 0, 1, "",
       "1 = link-loss failsafe on missing HEARTBEAT from MAV_GCS_SYSID", MAV_PARAM_TYPE_INT8),
    _f("FS_LONG_TIMEOUT", 5.0, 1.0, 300.0, "s", "simulated seconds without HEARTBEAT"),
    _i("FS_LONG_ACTN", 1, 0, 2, "",
       "failsafe action: 0 continue, 1 RTL, 2 LOITER (ArduPlane's 2 is GLIDE)",
       MAV_PARAM_TYPE_INT8),
    _f("SIM_FS_WALL_S", 2.5, 0.0, 60.0, "s",
       "also require this many wall seconds without HEARTBEAT, so a GCS beating at 1 Hz "
       "of wall time does not trip the failsafe at high speedup"),
    _i("TERRAIN_ENABLE", 1, 0, 1, "",
       "terrain data in use: SYS_STATUS marks terrain present and enabled, and unhealthy "
       "(no terrain data is simulated), as ArduPlane without its terrain tiles",
       MAV_PARAM_TYPE_INT8),
    _i("FENCE_ENABLE", 0, 0, 1, "",
       "geofence on/off (the --fence-origin rectangle and uploaded zones)",
       MAV_PARAM_TYPE_INT8),
    _i("FENCE_ACTION", 1, 0, 1, "", "on breach: 0 report only, 1 RTL", MAV_PARAM_TYPE_INT8),
    _f("FENCE_MARGIN", 100.0, 0.0, 10000.0, "m", "fence = search rectangle grown by this"),
    # The battery monitor and its failsafe (autopilot/battery.py), ArduPlane's names,
    # defaults and types; thresholds of 0 are off.
    _i("BATT_CAPACITY", 3300, 0, 1000000, "mAh",
       "pack capacity the monitor counts down from (0: no remaining percentage)",
       MAV_PARAM_TYPE_INT32),
    _f("BATT_LOW_VOLT", 0.0, 0.0, 100.0, "V",
       "low battery: the voltage below this for BATT_LOW_TIMER seconds"),
    _f("BATT_CRT_VOLT", 0.0, 0.0, 100.0, "V",
       "critical battery: the voltage below this for BATT_LOW_TIMER seconds"),
    _f("BATT_LOW_MAH", 0.0, 0.0, 1000000.0, "mAh",
       "low battery: less than this left of BATT_CAPACITY"),
    _f("BATT_CRT_MAH", 0.0, 0.0, 1000000.0, "mAh",
       "critical battery: less than this left of BATT_CAPACITY"),
    _i("BATT_LOW_TIMER", 10, 0, 120, "s", "how long the voltage must stay below a threshold",
       MAV_PARAM_TYPE_INT8),
    _i("BATT_FS_LOW_ACT", 0, 0, 7, "",
       "low-battery action: 0 none, 1 RTL, 2 Land, 7 AUTOLAND or RTL (2 and 7 fly RTL: "
       "no landing is simulated)", MAV_PARAM_TYPE_INT8),
    _i("BATT_FS_CRT_ACT", 0, 0, 7, "",
       "critical-battery action: as BATT_FS_LOW_ACT", MAV_PARAM_TYPE_INT8),
    # Flight statistics (autopilot/stats.py), as ArduPilot's AP_Stats saves them; no
    # storage between runs, so they count this run.
    _i("STAT_FLTTIME", 0, 0, 2**31 - 1, "s", "seconds flying, saved every 31 s",
       MAV_PARAM_TYPE_INT32, readonly=STATS_KEPT),
    _i("STAT_RUNTIME", 0, 0, 2**31 - 1, "s", "seconds since boot, saved every 31 s",
       MAV_PARAM_TYPE_INT32, readonly=STATS_KEPT),
    _i("STAT_BOOTCNT", 0, 0, 32767, "", "boots of the autopilot, this one included",
       readonly=STATS_KEPT),
    # The simulated pack (sim_vehicle/battery.py), SITL's names.
    # (65 V at most: BATTERY_STATUS carries a pack's voltage in one uint16 of mV.)
    _f("SIM_BATT_VOLTAGE", 12.6, 1.0, 65.0, "V", "simulated pack's voltage when full"),
    _f("SIM_BATT_CAP_AH", 0.0, 0.0, 1000.0, "Ah",
       "simulated pack's capacity; 0: unlimited, it stays full (SITL's default)"),
    _f("SIM_BATT_RES_OHM", 0.035, 0.0, 10.0, "Ohm", "simulated pack's internal resistance"),
    _i("MAV1_EXT_STAT", 2, 0, 50, "Hz",
       "SYS_STATUS, GPS_RAW_INT, MISSION_CURRENT, FENCE_STATUS", aliases=("SR0_EXT_STAT",)),
    _i("MAV1_POSITION", 4, 0, 50, "Hz", "GLOBAL_POSITION_INT", aliases=("SR0_POSITION",)),
    _i("MAV1_EXTRA1", 4, 0, 50, "Hz", "ATTITUDE, AHRS2", aliases=("SR0_EXTRA1",)),
    _i("MAV1_EXTRA2", 2, 0, 50, "Hz", "VFR_HUD", aliases=("SR0_EXTRA2",)),
    _i("MAV1_EXTRA3", 1, 0, 50, "Hz",
       "SYSTEM_TIME, EXTENDED_SYS_STATE, HOME_POSITION, WIND, BATTERY_STATUS",
       aliases=("SR0_EXTRA3",)),
    _f("SIM_SPEEDUP", 1.0, 0.1, 1000.0, "", "simulated seconds per wall second", SCOPE_SIM),
    _f("SIM_WIND_SPD", 0.0, 0.0, 30.0, "m/s", "constant wind speed", SCOPE_SIM),
    _f("SIM_WIND_DIR", 0.0, 0.0, 360.0, "deg", "direction the wind blows from", SCOPE_SIM),
)

# --- PX4 flavour ------------------------------------------------------------------------------
# PX4's own parameters for what the simulator simulates, with PX4's defaults (v1.15) and
# types. Ranges are PX4's, narrowed where the simulator cannot follow (airspeeds within the
# airframe's 12..45 m/s, actions that are not simulated are refused).


def _px4(name: str, default: float, lo: float, hi: float, mav_type: int, units: str,
         text: str, target: str, readonly: str = "") -> ParamSpec:
    return ParamSpec(name, default, lo, hi, mav_type, units, text, readonly=readonly,
                     target=target)


# NAV_DLL_ACT (PX4): 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm. The
# simulator flies 0-2 with its link-loss failsafe: FS_GCS_ENABL on/off plus FS_LONG_ACTN
# (1 RTL, 2 LOITER = PX4's Hold).
_DLL_TO_ACTN = {1: 2.0, 2: 1.0}
# GF_ACTION (PX4): 0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land, onto FENCE_ACTION
# (-1 none, 0 report, 1 RTL, 2 LOITER; -1 and 2 are reached only through GF_ACTION).
_GF_TO_FENCE = {0: -1.0, 1: 0.0, 2: 2.0, 3: 1.0}
_FENCE_TO_GF = {v: float(k) for k, v in _GF_TO_FENCE.items()}

_SIM_KNOBS = tuple(s for s in SPECS if s.name in (
    "SIM_FS_WALL_S", "SIM_SPEEDUP", "SIM_WIND_SPD", "SIM_WIND_DIR", "SIM_BATT_VOLTAGE",
    "SIM_BATT_CAP_AH", "SIM_BATT_RES_OHM"))
PX4_SPECS: tuple[ParamSpec, ...] = (
    _px4("MAV_SYS_ID", 1, 1, 255, MAV_PARAM_TYPE_INT32, "", "this vehicle's system id",
         "MAV_SYSID", readonly="the system id is fixed by --instance (PX4 applies it after "
         "a reboot)"),
    _px4("NAV_LOITER_RAD", 80.0, 25.0, 1000.0, MAV_PARAM_TYPE_REAL32, "m",
         "loiter radius of Hold, Return and missions (never below the minimum turn radius)",
         "WP_LOITER_RAD"),
    _px4("NAV_ACC_RAD", 10.0, 0.05, 200.0, MAV_PARAM_TYPE_REAL32, "m",
         "waypoint acceptance radius", "WP_RADIUS"),
    _px4("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0, MAV_PARAM_TYPE_REAL32, "m",
         "takeoff altitude above home when NAV_TAKEOFF gives none, and the least one",
         "TKOFF_ALT"),
    _px4("RTL_RETURN_ALT", 60.0, 0.0, 150.0, MAV_PARAM_TYPE_REAL32, "m",
         "Return altitude above home", "RTL_ALTITUDE"),
    _px4("NAV_DLL_ACT", 0, 0, 6, MAV_PARAM_TYPE_INT32, "",
         "data link loss action: 0 disabled, 1 Hold, 2 Return (3 Land, 5 Terminate, "
         "6 Disarm are not simulated)", "FS_GCS_ENABL"),
    _px4("COM_DL_LOSS_T", 10, 5, 300, MAV_PARAM_TYPE_INT32, "s",
         "simulated seconds without a GCS HEARTBEAT before the data link loss action",
         "FS_LONG_TIMEOUT"),
    _px4("FW_AIRSPD_TRIM", 15.0, 12.0, 40.0, MAV_PARAM_TYPE_REAL32, "m/s",
         "cruise (trim) airspeed", "AIRSPEED_CRUISE"),
    _px4("FW_AIRSPD_MIN", 10.0, 0.5, 40.0, MAV_PARAM_TYPE_REAL32, "m/s",
         "lowest airspeed DO_CHANGE_SPEED may ask for (the airframe flies no slower than 12)",
         "AIRSPEED_MIN"),
    _px4("FW_AIRSPD_MAX", 20.0, 0.5, 40.0, MAV_PARAM_TYPE_REAL32, "m/s",
         "highest airspeed DO_CHANGE_SPEED may ask for", "AIRSPEED_MAX"),
    _px4("FW_R_LIM", 50.0, 35.0, 65.0, MAV_PARAM_TYPE_REAL32, "deg", "roll (bank) limit",
         "ROLL_LIMIT_DEG"),
    _px4("GF_ACTION", 2, 0, 5, MAV_PARAM_TYPE_INT32, "",
         "geofence breach action: 0 none, 1 warning, 2 Hold, 3 Return (4 Terminate, 5 Land "
         "are not simulated)", "FENCE_ACTION"),
    # The battery failsafe (autopilot/battery.py), PX4's own: no ArduPlane column to view.
    _px4("BAT_LOW_THR", 0.15, 0.12, 0.5, MAV_PARAM_TYPE_REAL32, "",
         "low battery: less than this fraction of the pack left", ""),
    _px4("BAT_CRIT_THR", 0.07, 0.05, 0.5, MAV_PARAM_TYPE_REAL32, "",
         "critical battery: less than this fraction left", ""),
    _px4("BAT_EMERGEN_THR", 0.05, 0.03, 0.5, MAV_PARAM_TYPE_REAL32, "",
         "emergency battery: less than this fraction left", ""),
    _px4("COM_LOW_BAT_ACT", 0, 0, 3, MAV_PARAM_TYPE_INT32, "",
         "battery failsafe: 0 warning, 2 Land, 3 Return at critical and Land at emergency "
         "(1 Return, deprecated; Land is flown as Return: no landing is simulated)", ""),
    _px4("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, MAV_PARAM_TYPE_REAL32, "s",
         "failsafe action delay: Hold this long first (0: act at once)", ""),
    *_SIM_KNOBS,
)
# PX4's parameters that drive no ArduPlane column have columns of their own.
_PX4_OWN = tuple(s for s in PX4_SPECS if not s.target and s not in _SIM_KNOBS)
_PX4_BY_NAME = {s.name: s for s in PX4_SPECS}

_PX4_CONSTRAINTS: dict[str, Callable[[float], str | None]] = {
    "NAV_DLL_ACT": lambda v: None if v in (0, 1, 2) else
    "only 0 (disabled), 1 (Hold) and 2 (Return) are simulated",
    "GF_ACTION": lambda v: None if v in (0, 1, 2, 3) else
    "only 0 (none), 1 (warning), 2 (Hold) and 3 (Return) are simulated",
}

_BY_NAME = {s.name: s for s in SPECS}
_BY_NAME.update({alias: s for s in SPECS for alias in s.aliases})
ALIASES = {alias: s.name for s in SPECS for alias in s.aliases}

_BATT_ACTIONS = ("only 0 (none), 1 (RTL), 2 (Land) and 7 (AUTOLAND or RTL) are simulated "
                 "(2 and 7 as RTL); 3 Terminate, 4-6 parachute and QuadPlane landings are not")
_CONSTRAINTS = {
    "RTL_AUTOLAND": lambda v: "landing is not simulated: after RTL the vehicle loiters at home"
    if v else None,
    "BATT_FS_LOW_ACT": lambda v: None if v in (0, 1, 2, 7) else _BATT_ACTIONS,
    "BATT_FS_CRT_ACT": lambda v: None if v in (0, 1, 2, 7) else _BATT_ACTIONS,
}


class ParamError(ValueError):
    """A rejected parameter change; the message names the parameter and the problem."""


class ParamTable:
    """Current parameter values of N vehicles, one float64 column per parameter.

    `constraints` adds checks beyond the static range (for example FENCE_ENABLE=1 needs a
    fence rectangle): each callable gets the proposed value and returns an error text or
    None. `flavour` decides the names a vehicle offers (`names`, `offers`, `index_of`) and
    the defaults: the PX4 flavour starts from PX4's defaults of the PX4 names, then
    `defaults` (of either flavour's names) apply.
    """

    def __init__(
        self, n_vehicles: int, defaults: Mapping[str, float] | None = None,
        constraints: Mapping[str, Callable[[float], str | None]] | None = None,
        sysids: Sequence[int] | None = None, flavour: str = FLAVOUR_ARDUPILOT,
    ) -> None:
        if n_vehicles < 1:
            raise ValueError("ParamTable needs at least one vehicle")
        self.n = n_vehicles
        self.flavour = flavour
        specs = PX4_SPECS if flavour == FLAVOUR_PX4 else SPECS
        self.names: tuple[str, ...] = tuple(s.name for s in specs)  # aliases are not listed
        self._index = {name: k for k, name in enumerate(self.names)}
        if flavour != FLAVOUR_PX4:
            self._index.update({alias: self._index[name] for alias, name in ALIASES.items()})
        self._constraints = {**_CONSTRAINTS, **_PX4_CONSTRAINTS, **(constraints or {})}
        self._values = {s.name: np.full(n_vehicles, float(s.default))
                        for s in (*SPECS, *_PX4_OWN)}
        if sysids is not None:
            self._values["MAV_SYSID"][:] = np.asarray(sysids, dtype=np.float64)
        for alias, name in ALIASES.items():  # the same array under both names
            self._values[alias] = self._values[name]
        self.version = 0  # bumped on every change, so readers can cache derived values
        if flavour == FLAVOUR_PX4:
            for spec in PX4_SPECS:
                if spec.target and not spec.readonly:
                    self._store(spec, float(spec.default), range(n_vehicles))
        for name, value in (defaults or {}).items():
            spec = self.spec(name)
            checked = self._check(spec, value)
            if spec.readonly:
                self._check_readonly(spec, checked, range(n_vehicles))
            else:
                self._store(spec, checked, range(n_vehicles))

    # --- lookup ------------------------------------------------------------------------

    @property
    def count(self) -> int:
        return len(self.names)

    def spec(self, name: str) -> ParamSpec:
        """The parameter of either flavour called `name` (what start-up settings take)."""
        key = name.upper() if isinstance(name, str) else name
        spec = _BY_NAME.get(key) or _PX4_BY_NAME.get(key)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}")
        return spec

    def offers(self, name: str) -> bool:
        """Whether this flavour's vehicle knows `name` on the wire (ArduPilot: its names and
        their old aliases; PX4: PX4's names)."""
        return name.upper() in self._index

    def wire_spec(self, name: str) -> ParamSpec:
        """`spec` for a name this flavour offers; other names are unknown parameters."""
        if not self.offers(name):
            raise ParamError(f"unknown parameter {name!r}")
        return self.spec(name)

    def index_of(self, name: str) -> int | None:
        """List index of a parameter this flavour offers (an alias gives the index of the
        name it stands for); None for any other name."""
        return self._index.get(name.upper())

    def name_at(self, index: int) -> str | None:
        return self.names[index] if 0 <= index < len(self.names) else None

    def array(self, name: str) -> np.ndarray:
        """The (N,) column of a parameter (or alias); callers must not modify it."""
        return self._values[name]

    def value(self, name: str, vehicle: int) -> float:
        name = name.upper()
        px4 = _PX4_BY_NAME.get(name)
        if px4 is not None and px4.target:
            return self._px4_value(px4, vehicle)
        return float(self._values[name][vehicle])

    def _px4_value(self, spec: ParamSpec, i: int) -> float:
        column = float(self._values[spec.target][i])
        if spec.name == "NAV_DLL_ACT":
            if self._values["FS_GCS_ENABL"][i] < 0.5:
                return 0.0
            return {2.0: 1.0, 1.0: 2.0}.get(float(self._values["FS_LONG_ACTN"][i]), 0.0)
        if spec.name == "GF_ACTION":
            return _FENCE_TO_GF.get(column, 1.0)
        return column

    def _store(self, spec: ParamSpec, v: float, vehicles: Iterable[int]) -> None:
        """Write a checked value into the column(s) `spec` drives."""
        rows = list(vehicles)
        if spec.name == "NAV_DLL_ACT":
            self._values["FS_GCS_ENABL"][rows] = 1.0 if v else 0.0
            if v:
                self._values["FS_LONG_ACTN"][rows] = _DLL_TO_ACTN[int(v)]
        elif spec.name == "GF_ACTION":
            self._values["FENCE_ACTION"][rows] = _GF_TO_FENCE[int(v)]
        else:
            self._values[spec.target or spec.name][rows] = v

    # --- changes -----------------------------------------------------------------------

    def _check(self, spec: ParamSpec, value: float) -> float:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ParamError(f"{spec.name}={value!r} is not a number") from None
        if not math.isfinite(v):
            raise ParamError(f"{spec.name}={v} is not a finite number")
        if spec.integer:
            if abs(v - round(v)) > 1e-6:
                raise ParamError(f"{spec.name}={v:g} must be an integer")
            v = float(round(v))
        if not spec.min_value <= v <= spec.max_value:
            raise ParamError(
                f"{spec.name}={v:g} out of range [{spec.min_value:g}, {spec.max_value:g}]"
            )
        check = self._constraints.get(spec.name)
        problem = check(v) if check else None
        if problem:
            raise ParamError(f"{spec.name}={v:g} rejected: {problem}")
        return v

    def _check_readonly(self, spec: ParamSpec, v: float, vehicles: Iterable[int]) -> None:
        for i in vehicles:
            if v != self._values[spec.target or spec.name][i]:
                raise ParamError(f"{spec.name}={v:g} rejected: {spec.readonly}")

    def keep(self, vehicle: int, name: str, value: float) -> None:
        """Store a value the autopilot keeps itself in a parameter its clients may only read
        (a flight statistic): no range or read-only check."""
        self._values[self.spec(name).name][vehicle] = float(value)
        self.version += 1

    def set(self, vehicle: int, name: str, value: float) -> float:
        """Set a parameter of one vehicle (all vehicles for sim scope); returns the stored
        value. Raises ParamError, leaving every value unchanged, if the value is invalid."""
        spec = self.spec(name)
        v = self._check(spec, value)
        if spec.readonly:
            self._check_readonly(spec, v, (vehicle,))
            return v
        self._store(spec, v, range(self.n) if spec.scope == SCOPE_SIM else (vehicle,))
        self.version += 1
        return v


def airframe_parameters(airframe: AirframeParams, guidance: GuidanceParams,
                        cruise_m_s: float) -> dict[str, float]:
    """The parameters that make a simulated vehicle fly `airframe` with `guidance` at
    `cruise_m_s`: what a launcher writes to the --defaults file, so that the live swarm
    flies the airframe the batch simulator flies (its bank limit, loiter radius, speeds)
    rather than ArduPlane's defaults."""
    return {
        "ROLL_LIMIT_DEG": float(airframe.bank_limit_deg),
        "WP_LOITER_RAD": float(round(guidance.loiter_radius_m)),
        "AIRSPEED_CRUISE": float(cruise_m_s),
        "AIRSPEED_MIN": float(math.ceil(airframe.airspeed_min_m_s)),
        "AIRSPEED_MAX": float(math.floor(airframe.airspeed_max_m_s)),
    }


def pack_parameters(flight_s: float, cruise_m_s: float, reserve: float = 0.3
                    ) -> dict[str, float]:
    """A simulated pack (and the monitor's BATT_CAPACITY) that lasts `flight_s` of level
    flight at `cruise_m_s` with `reserve` of its charge left: what a launcher writes beside
    the airframe, so that a flight longer than the default BATT_CAPACITY of 3300 mAh lasts
    (about 23 minutes at 20 m/s) reports a percentage that means something and a pack
    that discharges."""
    full_v = _BY_NAME["SIM_BATT_VOLTAGE"].default
    rest_v = battery.resting_voltage_v(np.array([0.5]), full_v)
    current_a, _ = battery.draw(battery.flight_power_w(np.array([cruise_m_s]), np.zeros(1)),
                                rest_v, _BY_NAME["SIM_BATT_RES_OHM"].default)
    capacity_ah = math.ceil(10.0 * float(current_a[0]) * flight_s / 3600.0
                            / (1.0 - reserve)) / 10.0
    return {"SIM_BATT_CAP_AH": capacity_ah, "BATT_CAPACITY": 1000.0 * capacity_ah}


def parm_text(values: Mapping[str, float], comment: str) -> str:
    """ArduPilot .parm text (NAME VALUE lines) of `values`."""
    lines = [f"# {line}" for line in comment.splitlines()]
    lines += [f"{name} {value:g}" for name, value in values.items()]
    return "\n".join(lines) + "\n"
