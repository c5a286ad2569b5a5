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

from dataclasses import dataclass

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
    pos, heading, v = state.pos_enu_m, state.heading_deg, state.speed_m_s
    d = np.asarray(waypoint_enu_m, dtype=np.float64) - pos
    bearing = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    delta = np.mod(bearing - heading + 180.0, 360.0) - 180.0
    face = state.straight_steps <= 0
    if face_now is not None:
        face = face | face_now
    max_turn_deg = params.turn_deg_per_m * v * dt_s
    steps = np.where(delta == 0.0, 1.0, np.ceil(np.abs(delta) / max_turn_deg))
    turn = np.where(face, delta / steps, 0.0)
    straight = np.where(face, steps.astype(np.int64) - 1, state.straight_steps - 1)
    # Exact arc of a constant-rate turn (compass heading: x = sin, y = cos).
    h0 = np.radians(heading)
    h1 = np.radians(heading + turn)
    dist = v * dt_s
    arc = np.abs(turn) > 1e-9
    r = np.where(arc, dist / np.where(arc, h1 - h0, 1.0), 0.0)
    dx = np.where(arc, r * (np.cos(h0) - np.cos(h1)), dist * np.sin(h0))
    dy = np.where(arc, r * (np.sin(h1) - np.sin(h0)), dist * np.cos(h0))
    new_pos = pos + np.stack([dx, dy], axis=-1)
    return PointMassState(new_pos, np.mod(heading + turn, 360.0), v, straight, state.alt_m)
