"""Batched lateral guidance in the style of ArduPilot's L1 controller: track a line to a
waypoint, or hold a loiter circle; both return a bank-angle command for `dynamics.step`.

Signs: lateral acceleration and bank are positive to the right (clockwise turn).
L1 distance = damping * period * V / pi (81 m at 20 m/s with period 17 s, damping 0.75);
lateral demand a = 4 damping^2 V^2 / L1 * sin(eta), eta the angle from the velocity to the
L1 point. The loiter radius is never below the minimum turn radius at the current speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .dynamics import G_M_S2, AirframeParams, VehicleState

_HALF_PI = 0.5 * math.pi
_MAX_SIN_NU1 = math.sqrt(0.5)  # ArduPilot caps the cross-track capture angle at 45 deg
_MIN_SPEED_M_S = 0.1


@dataclass(frozen=True)
class GuidanceParams:
    l1_period_s: float = 17.0
    l1_damping: float = 0.75
    # ArduPlane 4.7's WP_LOITER_RAD (and PX4's NAV_LOITER_RAD) default: batch vehicles
    # circle targets as the live autopilots do.
    loiter_radius_m: float = 80.0
    # A waypoint counts as reached within this distance or once its finish line is crossed.
    waypoint_radius_m: float = 50.0

    def __post_init__(self) -> None:
        for name in ("l1_period_s", "l1_damping", "loiter_radius_m", "waypoint_radius_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"guidance.{name} must be positive")

    def l1_distance_m(self, groundspeed_m_s: np.ndarray) -> np.ndarray:
        return self.l1_damping * self.l1_period_s * np.asarray(groundspeed_m_s) / math.pi


def _dot(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    return u[..., 0] * w[..., 0] + u[..., 1] * w[..., 1]


def bank_from_accel(lat_accel_m_s2: np.ndarray, airframe: AirframeParams) -> np.ndarray:
    """Coordinated-turn bank for a lateral acceleration, within the bank limit."""
    accel = np.asarray(lat_accel_m_s2, dtype=np.float64)
    out = np.empty(accel.shape)  # the input's shape, 0-d for a scalar, as before
    _bank_kernel(np.ascontiguousarray(accel).reshape(-1), airframe.bank_limit_rad,
                 out.reshape(-1))
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _bank_kernel(accel: np.ndarray, bank_limit_rad: float, out: np.ndarray) -> None:
    for i in range(accel.shape[0]):
        out[i] = bank_one(accel[i], bank_limit_rad)


@numba.njit(cache=True, nogil=True, inline="always")
def bank_one(lat_accel_m_s2: float, bank_limit_rad: float) -> float:
    """One vehicle's coordinated-turn bank for a lateral acceleration, within the limit."""
    return max(min(math.atan(lat_accel_m_s2 / G_M_S2), bank_limit_rad), -bank_limit_rad)


def _vel(state: VehicleState, airframe: AirframeParams, vel: np.ndarray | None) -> np.ndarray:
    if vel is None:
        vel = state.ground_velocity_m_s(airframe)
    return np.ascontiguousarray(vel, dtype=np.float64)


def _rows(a: np.ndarray | float, n: int, width: int = 0) -> np.ndarray:
    shape = (n,) if width == 0 else (n, width)
    if (isinstance(a, np.ndarray) and a.shape == shape and a.dtype == np.float64
            and a.flags.c_contiguous):
        return a  # the batch's per-step case: no broadcast and no copy
    if np.ndim(a) == 0:
        return np.full(shape, float(a))  # 5x faster than broadcast_to and a copy
    return np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=np.float64), shape))


def waypoint_accel(
    state: VehicleState, origin_enu_m: np.ndarray, target_enu_m: np.ndarray,
    params: GuidanceParams, airframe: AirframeParams,
    ground_velocity_m_s: np.ndarray | None = None,
) -> np.ndarray:
    """Lateral acceleration (B,) to track the line origin -> target. `ground_velocity_m_s`
    may pass the state's ground velocity when the caller has it already."""
    n = state.n
    out = np.empty(n)
    _waypoint_kernel(np.ascontiguousarray(state.pos_enu_m, dtype=np.float64),
                     np.ascontiguousarray(state.heading_rad, dtype=np.float64),
                     _vel(state, airframe, ground_velocity_m_s), _rows(origin_enu_m, n, 2),
                     _rows(target_enu_m, n, 2), *waypoint_gains(params), out)
    return out


def waypoint_gains(params: GuidanceParams) -> tuple[float, float]:
    """(L1 distance per m/s of ground speed, lateral gain) of `waypoint_accel_row`."""
    return params.l1_damping * params.l1_period_s / math.pi, 4.0 * params.l1_damping**2


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _ground(vel: np.ndarray, heading: np.ndarray, i: int) -> tuple[float, float, float]:
    """Ground velocity of vehicle i and its speed; nearly stopped, a token speed along the
    heading so that angles stay defined."""
    vx, vy = vel[i, 0], vel[i, 1]
    speed = math.sqrt(vx * vx + vy * vy)
    if speed < _MIN_SPEED_M_S:
        vx, vy = math.sin(heading[i]) * _MIN_SPEED_M_S, math.cos(heading[i]) * _MIN_SPEED_M_S
        speed = _MIN_SPEED_M_S
    return vx, vy, speed


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _angle_to(vx: float, vy: float, wx: float, wy: float) -> float:
    """Clockwise angle from vector v to vector w."""
    return math.atan2(vy * wx - vx * wy, vx * wx + vy * wy)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _waypoint_kernel(pos: np.ndarray, heading: np.ndarray, vel: np.ndarray, origin: np.ndarray,
                     target: np.ndarray, l1_per_speed: float, k_l1: float,
                     out: np.ndarray) -> None:
    for i in range(pos.shape[0]):
        out[i] = waypoint_accel_row(i, pos, heading, vel, origin[i, 0], origin[i, 1],
                                    target[i, 0], target[i, 1], l1_per_speed, k_l1)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def waypoint_accel_row(i: int, pos: np.ndarray, heading: np.ndarray, vel: np.ndarray,
                       origin_x: float, origin_y: float, target_x: float, target_y: float,
                       l1_per_speed: float, k_l1: float) -> float:
    """Lateral acceleration of vehicle i tracking the line origin -> target: ArduPilot's
    update_waypoint (L1)."""
    vx, vy, speed = _ground(vel, heading, i)
    l1 = max(l1_per_speed * speed, 1.0)
    sx, sy = target_x - origin_x, target_y - origin_y
    seg_len = math.sqrt(sx * sx + sy * sy)
    if seg_len > 1e-6:
        tx, ty = sx / seg_len, sy / seg_len
    else:
        # No segment: head for the target, or straight on when on top of it.
        ax, ay = target_x - pos[i, 0], target_y - pos[i, 1]
        a = math.sqrt(ax * ax + ay * ay)
        tx, ty = (ax / a, ay / a) if a > 1e-6 else (vx / speed, vy / speed)
    fx, fy = pos[i, 0] - origin_x, pos[i, 1] - origin_y
    origin_dist = math.sqrt(fx * fx + fy * fy)
    along = fx * tx + fy * ty
    if origin_dist > l1 and along < -_MAX_SIN_NU1 * max(origin_dist, 1.0):
        # Far behind the origin: fly to the origin first.
        nu = _angle_to(vx, vy, origin_x - pos[i, 0], origin_y - pos[i, 1])
    elif along > seg_len + 3.0 * speed:
        # Well past the target: turn back to it.
        nu = _angle_to(vx, vy, target_x - pos[i, 0], target_y - pos[i, 1])
    else:
        # On the segment: track-angle error (nu2) plus cross-track capture (nu1).
        nu2 = _angle_to(vx, vy, tx, ty)
        sin_nu1 = min(max((fy * tx - fx * ty) / l1, -_MAX_SIN_NU1), _MAX_SIN_NU1)
        nu = nu2 + math.asin(sin_nu1)
    nu = min(max(nu, -_HALF_PI), _HALF_PI)
    return k_l1 * speed * speed / l1 * math.sin(nu)


def effective_loiter_radius_m(
    radius_m: np.ndarray | float, airspeed_m_s: np.ndarray, airframe: AirframeParams
) -> np.ndarray:
    """Requested loiter radius, raised to the minimum turn radius at that speed."""
    v = np.ascontiguousarray(airspeed_m_s, dtype=np.float64)
    out = np.empty(v.shape)
    _effective_radius_kernel(_rows(radius_m, v.size).reshape(-1), v.reshape(-1),
                             airframe.turn_accel_limit_m_s2, out.reshape(-1))
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _effective_radius_kernel(radius, airspeed, turn_accel, out) -> None:
    for i in range(airspeed.shape[0]):
        out[i] = effective_radius_one(radius[i], airspeed[i], turn_accel)


@numba.njit(cache=True, nogil=True)
def effective_radius_one(radius_m: float, airspeed_m_s: float, turn_accel_m_s2: float) -> float:
    """One vehicle's loiter radius: never below its minimum turn radius V^2 / (g tan(bank))."""
    return max(radius_m, airspeed_m_s * airspeed_m_s / turn_accel_m_s2)


def loiter_accel(
    state: VehicleState, center_enu_m: np.ndarray, radius_m: np.ndarray | float,
    direction: np.ndarray | int, params: GuidanceParams, airframe: AirframeParams,
    ground_velocity_m_s: np.ndarray | None = None,
) -> np.ndarray:
    """Lateral acceleration (B,) to capture and hold a circle; direction +1 clockwise, -1 not.
    `radius_m` is raised to the minimum turn radius (`effective_loiter_radius_m`).
    `ground_velocity_m_s` may pass the state's ground velocity when the caller has it."""
    n = state.n
    out = np.empty(n)
    _loiter_kernel(np.ascontiguousarray(state.pos_enu_m, dtype=np.float64),
                   np.ascontiguousarray(state.heading_rad, dtype=np.float64),
                   _vel(state, airframe, ground_velocity_m_s), _rows(center_enu_m, n, 2),
                   _rows(radius_m, n), _rows(state.airspeed_m_s, n),
                   airframe.turn_accel_limit_m_s2, _rows(direction, n), *loiter_gains(params),
                   out)
    return out


def loiter_gains(params: GuidanceParams) -> tuple[float, float, float, float]:
    """(L1 distance per m/s of ground speed, cross-track, radial-speed and L1 gains) of
    `loiter_accel_row`."""
    omega = 2.0 * math.pi / params.l1_period_s
    return (params.l1_damping * params.l1_period_s / math.pi, omega * omega,
            2.0 * params.l1_damping * omega, 4.0 * params.l1_damping**2)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _loiter_kernel(pos: np.ndarray, heading: np.ndarray, vel: np.ndarray, center: np.ndarray,
                   radius_req: np.ndarray, airspeed: np.ndarray, turn_accel: float,
                   direction: np.ndarray, l1_per_speed: float, k_cross: float, k_vel: float,
                   k_l1: float, out: np.ndarray) -> None:
    for i in range(pos.shape[0]):
        out[i] = loiter_accel_row(i, pos, heading, vel, center[i, 0], center[i, 1],
                                  radius_req[i], airspeed[i], turn_accel, direction[i],
                                  l1_per_speed, k_cross, k_vel, k_l1)


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def loiter_accel_row(i: int, pos: np.ndarray, heading: np.ndarray, vel: np.ndarray,
                     center_x: float, center_y: float, radius_req_m: float,
                     airspeed_m_s: float, turn_accel: float, d: float, l1_per_speed: float,
                     k_cross: float, k_vel: float, k_l1: float) -> float:
    """Lateral acceleration of vehicle i capturing and holding a circle (d: +1 clockwise,
    -1 not): ArduPilot's update_loiter, L1 capture toward the centre from outside, or PD on
    the circle plus the centripetal term, whichever turns less."""
    radius = effective_radius_one(radius_req_m, airspeed_m_s, turn_accel)
    vx, vy, speed = _ground(vel, heading, i)
    l1 = max(l1_per_speed * speed, 1.0)
    ox, oy = pos[i, 0] - center_x, pos[i, 1] - center_y
    dist = math.sqrt(ox * ox + oy * oy)
    if dist > 1e-6:
        rx, ry = ox / dist, oy / dist
    else:
        rx, ry = vx / speed, vy / speed  # on the centre: along the velocity, as ArduPilot
    nu_cap = min(max(_angle_to(vx, vy, -rx, -ry), -_HALF_PI), _HALF_PI)
    accel_capture = k_l1 * speed * speed / l1 * math.sin(nu_cap)
    radial_error = dist - radius
    radial_speed = vx * rx + vy * ry
    tangent_speed = (vx * ry - vy * rx) * d
    pd = radial_error * k_cross + radial_speed * k_vel
    if radial_speed > 0.0 and tangent_speed < 0.0:
        pd = max(pd, 0.0)  # flying out the wrong way round: never turn further wrong
    centripetal = tangent_speed * tangent_speed / max(0.5 * radius, radius + radial_error)
    accel_circle = d * (pd + centripetal)
    if radial_error > 0.0 and d * accel_capture < d * accel_circle:
        return accel_capture
    return accel_circle


def waypoint_reached(
    pos_enu_m: np.ndarray, origin_enu_m: np.ndarray, target_enu_m: np.ndarray, radius_m: float
) -> np.ndarray:
    """(B,) inside the waypoint radius, or past the line through the target normal to the track."""
    to_target = target_enu_m - pos_enu_m
    close = np.hypot(to_target[:, 0], to_target[:, 1]) <= radius_m
    track = target_enu_m - origin_enu_m
    passed = _dot(track, to_target) < 0.0
    return close | passed
