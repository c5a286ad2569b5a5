"""One physics step of the batch's vehicles in one compiled pass: guidance (L1 loiter or line
tracking), the bank it asks for, the airframe's step and the new course.

The same row functions as `sim_vehicle.guidance.loiter_accel` / `waypoint_accel`,
`guidance.bank_from_accel`, `dynamics.step` and `mobility.heading_deg_of` (what sim-vehicle
and the live companion run), so a vehicle flies here exactly as there; fused, the batch pays
one call per step instead of a dozen.
"""

from __future__ import annotations

import numba
import numpy as np

from cap_companion.core.mobility import course_deg_one
from sim_vehicle import dynamics, guidance


class Flight:
    """The constants of a batch's vehicles (airframe, guidance, step), bound once."""

    def __init__(self, airframe: dynamics.AirframeParams, params: guidance.GuidanceParams,
                 loiter: bool, loiter_radius_m: float, dt_s: float) -> None:
        self.loiter = loiter
        self.loiter_radius_m = float(loiter_radius_m)
        self.turn_accel_m_s2 = airframe.turn_accel_limit_m_s2
        self.loiter_gains = guidance.loiter_gains(params)
        self.waypoint_gains = guidance.waypoint_gains(params)
        self.step_constants = dynamics.step_constants(dt_s, airframe)

    def step(self, state: dynamics.VehicleState, target_enu_m: np.ndarray,
             origin_enu_m: np.ndarray, airspeed_cmd_m_s: np.ndarray, alt_cmd_m: np.ndarray,
             vel_enu_m_s: np.ndarray, ground_speed_m_s: np.ndarray, course_deg: np.ndarray
             ) -> None:
        """Every vehicle flies one step toward `target_enu_m` (circled at the loiter radius
        clockwise, or tracked from `origin_enu_m`), in place: `state`'s arrays, and
        `vel_enu_m_s` (the ground velocity, read for guidance and rewritten),
        `ground_speed_m_s` and `course_deg`. All arrays C-contiguous float64, one row per
        vehicle, as the batch world keeps them."""
        _fly_kernel(*self.kernel_args(state, target_enu_m, origin_enu_m, airspeed_cmd_m_s,
                                      alt_cmd_m, vel_enu_m_s, ground_speed_m_s, course_deg))

    def kernel_args(self, state: dynamics.VehicleState, target_enu_m: np.ndarray,
                    origin_enu_m: np.ndarray, airspeed_cmd_m_s: np.ndarray,
                    alt_cmd_m: np.ndarray, vel_enu_m_s: np.ndarray,
                    ground_speed_m_s: np.ndarray, course_deg: np.ndarray) -> tuple:
        """What `step` passes to its kernel (`fly_step` takes them bound once)."""
        return (self.loiter, state.pos_enu_m, state.alt_m, state.heading_rad,
                state.airspeed_m_s, state.bank_rad, state.climb_m_s, target_enu_m,
                origin_enu_m, self.loiter_radius_m, self.turn_accel_m_s2,
                *self.loiter_gains, *self.waypoint_gains, airspeed_cmd_m_s, alt_cmd_m,
                *self.step_constants, vel_enu_m_s, ground_speed_m_s, course_deg)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def fly_step(args: tuple) -> None:
    """`Flight.step` for compiled callers, on `Flight.kernel_args`."""
    _fly_kernel(*args)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _fly_kernel(loiter, pos, alt, heading, airspeed, bank, climb, target, origin, radius_m,
                turn_accel, l1_per_speed, k_cross, k_vel, k_l1, wp_l1_per_speed, wp_k_l1,
                airspeed_cmd, alt_cmd, dt, bank_lim, blend, dv_max, v_min, v_max, alt_tau,
                sink_max, climb_max, wind_e, wind_n, vel, speed, course_deg) -> None:
    for i in range(alt.shape[0]):
        if loiter:
            accel = guidance.loiter_accel_row(
                i, pos, heading, vel, target[i, 0], target[i, 1], radius_m, airspeed[i],
                turn_accel, 1.0, l1_per_speed, k_cross, k_vel, k_l1)
        else:
            accel = guidance.waypoint_accel_row(
                i, pos, heading, vel, origin[i, 0], origin[i, 1], target[i, 0], target[i, 1],
                wp_l1_per_speed, wp_k_l1)
        dynamics.step_row(i, pos, alt, heading, airspeed, bank, climb,
                          guidance.bank_one(accel, bank_lim), airspeed_cmd[i], alt_cmd[i], dt,
                          bank_lim, blend, dv_max, v_min, v_max, alt_tau, sink_max, climb_max,
                          wind_e, wind_n, pos, alt, heading, airspeed, bank, climb, vel, speed)
        course_deg[i] = course_deg_one(vel[i, 0], vel[i, 1])
