"""The authors' UAV kinematics, for `vehicle_guidance: authors` in the batch world.

Follows `uav_swarm.face`, `turn`, `move` and `rk4_py` of the authors' CAP_mobility_model/
pheromone.py (our reading, not their code): a point mass at constant speed v whose turn
rate is bounded by `turn_deg_per_m` x v (3 deg per metre flown: 60 deg/s at 20 m/s, 120 at
40 m/s, a 19 m radius at any speed). When it faces its waypoint, it needs
steps = ceil(|delta| / (3 v dt)) steps for the heading error delta; it turns delta / steps
in this step and flies the next steps - 1 straight, then faces again. A turn step moves
along the exact circular arc (their RK4 of the same constant-rate turn agrees to far below
a metre). Wind and altitude are not modelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from cap_companion.core.collision import velocity_enu_m_s


@dataclass(frozen=True)
class PointMassParams:
    """Turn-rate bound per metre flown (the authors' `__boundv`: +-3 deg per metre)."""

    turn_deg_per_m: float = 3.0

    def __post_init__(self) -> None:
        if not self.turn_deg_per_m > 0:
            raise ValueError("point_mass.turn_deg_per_m must be > 0")


@dataclass(frozen=True)
class PointMassState:
    """B point masses; the fields the batch world reads match sim_vehicle's VehicleState."""

    pos_enu_m: np.ndarray  # (B, 2)
    heading_deg: np.ndarray  # (B,) compass
    speed_m_s: np.ndarray  # (B,)
    straight_steps: np.ndarray  # (B,) int: steps left to fly straight before facing again
    alt_m: np.ndarray  # (B,) unused, kept 0

    def ground_velocity_m_s(self, _airframe: object = None) -> np.ndarray:
        return velocity_enu_m_s(self.heading_deg, self.speed_m_s)

    def ground_motion(self, _airframe: object = None) -> tuple[np.ndarray, np.ndarray]:
        """((B, 2) ground velocity, (B,) ground speed), as VehicleState.ground_motion."""
        vel = self.ground_velocity_m_s()
        return vel, np.hypot(vel[:, 0], vel[:, 1])


def initial_state(pos_enu_m: np.ndarray, heading_deg: float, speed_m_s: float) -> PointMassState:
    pos = np.array(pos_enu_m, dtype=np.float64).reshape(-1, 2)
    b = pos.shape[0]
    return PointMassState(pos, np.full(b, float(heading_deg)), np.full(b, float(speed_m_s)),
                          np.zeros(b, np.int64), np.zeros(b))


def step(state: PointMassState, waypoint_enu_m: np.ndarray, dt_s: float,
         params: PointMassParams, face_now: np.ndarray | None = None) -> PointMassState:
    """Advance every point mass by dt toward its waypoint (B, 2). Rows of `face_now` face
    it at once, whatever their straight-flight countdown (an escape or border waypoint)."""
    pos = np.ascontiguousarray(state.pos_enu_m, dtype=np.float64)
    b = pos.shape[0]
    face = (np.zeros(b, np.bool_) if face_now is None
            else np.ascontiguousarray(face_now, dtype=np.bool_))
    new_pos, heading, straight = np.empty((b, 2)), np.empty(b), np.empty(b, np.int64)
    _step_kernel(pos, np.ascontiguousarray(state.heading_deg, dtype=np.float64),
                 np.ascontiguousarray(state.speed_m_s, dtype=np.float64),
                 np.ascontiguousarray(state.straight_steps, dtype=np.int64),
                 np.ascontiguousarray(waypoint_enu_m, dtype=np.float64), float(dt_s),
                 float(params.turn_deg_per_m), face, new_pos, heading, straight)
    return PointMassState(new_pos, heading, state.speed_m_s, straight, state.alt_m)


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _step_kernel(pos, heading, speed, straight_steps, waypoint, dt, turn_deg_per_m, face_now,
                 out_pos, out_heading, out_straight) -> None:
    # Compiled, with the C library's atan2, sin and cos: numpy's own SIMD versions of those
    # differ between CPUs (AVX-512 or not), and with them the runs' results.
    for i in range(pos.shape[0]):
        h, v = heading[i], speed[i]
        bearing = math.atan2(waypoint[i, 0] - pos[i, 0],
                             waypoint[i, 1] - pos[i, 1]) * (180.0 / math.pi)
        delta = (bearing - h + 180.0) % 360.0 - 180.0
        face = straight_steps[i] <= 0 or face_now[i]
        steps = 1.0 if delta == 0.0 else math.ceil(abs(delta) / (turn_deg_per_m * v * dt))
        turn = delta / steps if face else 0.0
        out_straight[i] = int(steps) - 1 if face else straight_steps[i] - 1
        # Exact arc of a constant-rate turn (compass heading: x = sin, y = cos).
        h0 = h * (math.pi / 180.0)
        h1 = (h + turn) * (math.pi / 180.0)
        dist = v * dt
        if abs(turn) > 1e-9:
            r = dist / (h1 - h0)
            dx, dy = r * (math.cos(h0) - math.cos(h1)), r * (math.sin(h1) - math.sin(h0))
        else:
            dx, dy = dist * math.sin(h0), dist * math.cos(h0)
        out_pos[i, 0], out_pos[i, 1] = pos[i, 0] + dx, pos[i, 1] + dy
        out_heading[i] = (h + turn) % 360.0
