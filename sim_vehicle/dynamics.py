"""Batched fixed-wing point-mass kinematics: one numpy step advances every vehicle.

Frames and conventions: local ENU metres (x east, y north), compass heading in radians
(0 = north, clockwise positive), bank positive = right wing down = turning right.
The model is the coordinated turn the autopilot's guidance expects: turn rate = g tan(bank)/V,
bank follows its command through a first-order lag and never exceeds the bank limit, airspeed
changes at a bounded rate, altitude is held through a climb-rate-limited loop, and an optional
constant wind drifts the ground track.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numba
import numpy as np

G_M_S2 = 9.80665


@dataclass(frozen=True)
class AirframeParams:
    """Performance limits of the simulated airframe (one set shared by a batch)."""

    bank_limit_deg: float = 45.0
    bank_time_constant_s: float = 0.5
    airspeed_min_m_s: float = 12.0
    airspeed_max_m_s: float = 45.0
    airspeed_rate_m_s2: float = 2.0
    climb_rate_max_m_s: float = 5.0
    sink_rate_max_m_s: float = 4.0
    altitude_time_constant_s: float = 3.0
    wind_enu_m_s: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not 0.0 < self.bank_limit_deg < 90.0:
            raise ValueError("airframe.bank_limit_deg must be in (0, 90)")
        if not 0.0 < self.airspeed_min_m_s <= self.airspeed_max_m_s:
            raise ValueError("airframe: need 0 < airspeed_min_m_s <= airspeed_max_m_s")
        for name in ("bank_time_constant_s", "airspeed_rate_m_s2", "climb_rate_max_m_s",
                     "sink_rate_max_m_s", "altitude_time_constant_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"airframe.{name} must be positive")

    @property
    def bank_limit_rad(self) -> float:
        return math.radians(self.bank_limit_deg)

    @property
    def turn_accel_limit_m_s2(self) -> float:
        """Largest lateral acceleration of a coordinated turn, g tan(bank_max)."""
        return G_M_S2 * math.tan(self.bank_limit_rad)

    def min_turn_radius_m(self, airspeed_m_s: np.ndarray | float) -> np.ndarray:
        """Tightest coordinated-turn radius V^2 / (g tan(bank_max))."""
        v = np.asarray(airspeed_m_s, dtype=np.float64)
        return v * v / self.turn_accel_limit_m_s2


@dataclass(frozen=True)
class VehicleState:
    """State of B vehicles; every field has a leading axis of length B."""

    pos_enu_m: np.ndarray  # (B, 2)
    alt_m: np.ndarray  # (B,) above home
    heading_rad: np.ndarray  # (B,) compass, of the airspeed vector
    airspeed_m_s: np.ndarray  # (B,)
    bank_rad: np.ndarray  # (B,)
    climb_m_s: np.ndarray  # (B,)

    @property
    def n(self) -> int:
        return int(self.alt_m.shape[0])

    def ground_velocity_m_s(self, params: AirframeParams) -> np.ndarray:
        """(B, 2) east/north ground velocity: air velocity plus wind."""
        return self.ground_motion(params)[0]

    def ground_motion(self, params: AirframeParams) -> tuple[np.ndarray, np.ndarray]:
        """((B, 2) ground velocity, (B,) ground speed), in one pass."""
        vel, speed = np.empty((self.n, 2)), np.empty(self.n)
        _ground_velocity_kernel(_f64(self.airspeed_m_s), _f64(self.heading_rad),
                                float(params.wind_enu_m_s[0]), float(params.wind_enu_m_s[1]),
                                vel, speed)
        return vel, speed

    def course_rad(self, params: AirframeParams) -> np.ndarray:
        """(B,) compass course over ground."""
        return course_rad_of(self.ground_velocity_m_s(params))

    def select(self, index: np.ndarray) -> VehicleState:
        """The vehicles at `index` (fancy or boolean)."""
        return VehicleState(*(np.asarray(getattr(self, f))[index] for f in _FIELDS))

    def with_updates(self, index: np.ndarray, other: VehicleState) -> VehicleState:
        """A copy where the vehicles at `index` take the values of `other`."""
        out = {}
        for f in _FIELDS:
            arr = np.array(getattr(self, f), copy=True)
            arr[index] = getattr(other, f)
            out[f] = arr
        return VehicleState(**out)


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _ground_velocity_kernel(airspeed: np.ndarray, heading: np.ndarray, wind_e: float,
                            wind_n: float, out: np.ndarray, speed: np.ndarray) -> None:
    for i in range(airspeed.shape[0]):
        out[i, 0], out[i, 1], speed[i] = ground_motion_one(airspeed[i], heading[i], wind_e,
                                                           wind_n)


@numba.njit(cache=True, nogil=True, inline="always")
def ground_motion_one(airspeed_m_s: float, heading_rad: float, wind_e_m_s: float,
                      wind_n_m_s: float) -> tuple[float, float, float]:
    """(east, north ground velocity, ground speed) of one vehicle: air velocity plus wind."""
    vx = airspeed_m_s * math.sin(heading_rad) + wind_e_m_s
    vy = airspeed_m_s * math.cos(heading_rad) + wind_n_m_s
    return vx, vy, math.hypot(vx, vy)


def _per_vehicle(a: np.ndarray | float, n: int) -> np.ndarray:
    if isinstance(a, np.ndarray) and a.shape == (n,) and a.dtype == np.float64 \
            and a.flags.c_contiguous:
        return a
    return np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float64), (n,)))


def course_rad_of(vel_enu_m_s: np.ndarray) -> np.ndarray:
    """(B,) compass course in [0, 2 pi) of (B, 2) east/north velocities (0 when at rest)."""
    v = np.asarray(vel_enu_m_s, dtype=np.float64)
    return np.mod(np.arctan2(v[:, 0], v[:, 1]), 2.0 * math.pi)


_FIELDS = ("pos_enu_m", "alt_m", "heading_rad", "airspeed_m_s", "bank_rad", "climb_m_s")


def initial_state(
    pos_enu_m: np.ndarray, heading_rad: np.ndarray, airspeed_m_s: np.ndarray | float,
    alt_m: np.ndarray | float = 0.0,
) -> VehicleState:
    """Wings-level vehicles at the given positions, headings and airspeeds."""
    pos = np.array(pos_enu_m, dtype=np.float64).reshape(-1, 2)
    n = pos.shape[0]
    return VehicleState(
        pos_enu_m=pos,
        alt_m=np.broadcast_to(np.asarray(alt_m, dtype=np.float64), (n,)).copy(),
        heading_rad=np.broadcast_to(np.asarray(heading_rad, dtype=np.float64), (n,)).copy(),
        airspeed_m_s=np.broadcast_to(np.asarray(airspeed_m_s, dtype=np.float64), (n,)).copy(),
        bank_rad=np.zeros(n),
        climb_m_s=np.zeros(n),
    )


@dataclass(frozen=True)
class VehicleCommand:
    """Set-points for B vehicles, produced by guidance or an autopilot."""

    bank_rad: np.ndarray  # (B,)
    airspeed_m_s: np.ndarray  # (B,)
    alt_m: np.ndarray  # (B,)


def step(
    state: VehicleState, command: VehicleCommand, dt_s: float, params: AirframeParams,
    out: VehicleState | None = None,
    motion: tuple[np.ndarray, np.ndarray] | None = None,
) -> VehicleState:
    """Advance every vehicle by dt_s seconds. The new state goes into fresh arrays, or into
    `out`'s (C-contiguous float64, as `initial_state` makes them), which may be `state`'s
    own: each vehicle's new values are computed from its old ones before they are stored.
    `motion`: (B, 2) and (B,) arrays that also receive the new state's ground velocity and
    ground speed (`VehicleState.ground_motion`), from the same pass."""
    n = state.n
    if out is None:
        out = VehicleState(np.empty((n, 2)), *(np.empty(n) for _ in range(5)))
    if motion is None:
        motion = (np.empty((n, 2)), np.empty(n))
    if not all(a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable
               for a in (*(getattr(out, f) for f in _FIELDS), *motion)):
        raise ValueError("dynamics.step: out and motion need writeable C-contiguous float64 "
                         "arrays")
    _step_kernel(
        _f64(state.pos_enu_m), _f64(state.alt_m), _f64(state.heading_rad),
        _f64(state.airspeed_m_s), _f64(state.bank_rad), _f64(state.climb_m_s),
        _per_vehicle(command.bank_rad, n), _per_vehicle(command.airspeed_m_s, n),
        _per_vehicle(command.alt_m, n), *step_constants(dt_s, params),
        *(getattr(out, f) for f in _FIELDS), *motion)
    return out


def step_constants(dt_s: float, params: AirframeParams) -> tuple[float, ...]:
    """The scalars `step_row` takes after the commands: dt, bank limit, bank blend, airspeed
    change limit, airspeed range, altitude loop, wind."""
    # Exact discretisation of the lag: stable for any dt.
    blend = 1.0 - math.exp(-dt_s / params.bank_time_constant_s)
    return (float(dt_s), params.bank_limit_rad, blend, params.airspeed_rate_m_s2 * dt_s,
            params.airspeed_min_m_s, params.airspeed_max_m_s, params.altitude_time_constant_s,
            params.sink_rate_max_m_s, params.climb_rate_max_m_s,
            float(params.wind_enu_m_s[0]), float(params.wind_enu_m_s[1]))


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _step_kernel(pos, alt, heading, airspeed, bank, climb, cmd_bank, cmd_airspeed, cmd_alt,
                 dt, bank_lim, blend, dv_max, v_min, v_max, alt_tau, sink_max, climb_max,
                 wind_e, wind_n, o_pos, o_alt, o_heading, o_airspeed, o_bank, o_climb,
                 o_vel, o_speed) -> None:
    for i in range(alt.shape[0]):
        step_row(i, pos, alt, heading, airspeed, bank, climb, cmd_bank[i], cmd_airspeed[i],
                 cmd_alt[i], dt, bank_lim, blend, dv_max, v_min, v_max, alt_tau, sink_max,
                 climb_max, wind_e, wind_n, o_pos, o_alt, o_heading, o_airspeed, o_bank,
                 o_climb, o_vel, o_speed)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def step_row(i, pos, alt, heading, airspeed, bank, climb, bank_cmd_rad, airspeed_cmd_m_s,
             alt_cmd_m, dt, bank_lim, blend, dv_max, v_min, v_max, alt_tau, sink_max,
             climb_max, wind_e, wind_n, o_pos, o_alt, o_heading, o_airspeed, o_bank, o_climb,
             o_vel, o_speed) -> None:
    """Vehicle i advanced by dt from the state arrays into the o_ arrays (which may be the
    same: every old value is read before its new one is stored). The turn uses the mean
    bank and speed over the step, and the arc is integrated exactly (chord of the turn
    along the mean heading)."""
    b_cmd = min(max(bank_cmd_rad, -bank_lim), bank_lim)
    b = bank[i] + (b_cmd - bank[i]) * blend
    v_cmd = min(max(airspeed_cmd_m_s, v_min), v_max)
    v = airspeed[i] + min(max(v_cmd - airspeed[i], -dv_max), dv_max)
    b_mid = 0.5 * (bank[i] + b)
    v_mid = max(0.5 * (airspeed[i] + v), 0.1)  # no turn-rate blow-up at zero speed
    dpsi = G_M_S2 * math.tan(b_mid) / v_mid * dt
    half = 0.5 * dpsi
    chord = v_mid * dt * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
    psi_mid = heading[i] + half
    o_pos[i, 0] = pos[i, 0] + chord * math.sin(psi_mid) + wind_e * dt
    o_pos[i, 1] = pos[i, 1] + chord * math.cos(psi_mid) + wind_n * dt
    o_heading[i] = (heading[i] + dpsi) % (2.0 * math.pi)
    # Altitude: a rate-limited first-order loop that never steps past its target.
    err = alt_cmd_m - alt[i]
    rate = min(max(err / alt_tau, -sink_max), climb_max)
    dz = err if abs(rate * dt) > abs(err) else rate * dt
    o_alt[i] = alt[i] + dz
    o_climb[i] = dz / dt if dt > 0 else 0.0
    o_airspeed[i] = v
    o_bank[i] = b
    o_vel[i, 0], o_vel[i, 1], o_speed[i] = ground_motion_one(v, o_heading[i], wind_e, wind_n)


def with_wind(params: AirframeParams, wind_enu_m_s: tuple[float, float]) -> AirframeParams:
    """The same airframe in a different constant wind."""
    return replace(params, wind_enu_m_s=(float(wind_enu_m_s[0]), float(wind_enu_m_s[1])))
