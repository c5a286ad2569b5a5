"""Collision avoidance by trajectory modification: the one rule every harness applies.

Each UAV extrapolates itself and every neighbour it heard from (advertised position, heading
and speed, aged to now) along straight lines and finds the closest point of approach (CPA)
within a short horizon. A neighbour still closing and predicted closer than the buffer is a
conflict. The UAV then flies to a temporary escape waypoint 45 deg off its track, to the side
away from its conflicts (each weighted by how deep it cuts into the buffer, by which side of
our track it lies at CPA); head-on, with no side to choose, it turns right, as the rules of
the air say, so two UAVs meeting head-on both turn right and separate.
Only hello information is used, so the batch simulator and the live companion see the same.
(The authors' code applies a similar 200 m rule against a single neighbour picked by ID
order; we weight all conflicts so the order of the table never matters.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .grid import GridSpec, keep_on_map_m

# Below this sine of the angle between the track and "away", a conflict counts as head-on.
_HEAD_ON_SINE = 0.1


COLLISION_RULES = ("cpa", "authors")


@dataclass(frozen=True)
class CollisionParams:
    buffer_m: float = 200.0
    horizon_s: float = 2.0
    enabled: bool = True
    # "cpa": the rule above. "authors": the authors' `airspace` test (see
    # `authors_escape_waypoints`), projecting `horizon_s` ahead, escape legs of `escape_leg_m`.
    rule: str = "cpa"
    escape_leg_m: float = 60.0

    def __post_init__(self) -> None:
        if self.rule not in COLLISION_RULES:
            raise ValueError(f"collision.rule must be one of {', '.join(COLLISION_RULES)}")
        if not self.escape_leg_m > 0:
            raise ValueError("collision.escape_leg_m must be > 0")
        if not self.buffer_m > 0:
            raise ValueError("collision.buffer_m must be > 0")
        if not self.horizon_s >= 0:
            raise ValueError("collision.horizon_s must be >= 0")


def velocity_enu_m_s(heading_deg: np.ndarray, speed_m_s: np.ndarray) -> np.ndarray:
    """(..., 2) ENU velocity from compass heading and speed."""
    h, s = np.broadcast_arrays(np.asarray(heading_deg, dtype=np.float64),
                               np.asarray(speed_m_s, dtype=np.float64))
    out = np.empty((*h.shape, 2))
    _velocity_kernel(np.ascontiguousarray(h).reshape(-1), np.ascontiguousarray(s).reshape(-1),
                     out.reshape(-1, 2))
    return out


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _velocity_kernel(heading_deg: np.ndarray, speed_m_s: np.ndarray, out: np.ndarray) -> None:
    for i in range(heading_deg.shape[0]):
        out[i, 0], out[i, 1] = velocity_one(heading_deg[i], speed_m_s[i])


@numba.njit(cache=True, nogil=True)
def velocity_one(heading_deg: float, speed_m_s: float) -> tuple[float, float]:
    """East and north velocity of one UAV from its compass heading and speed."""
    h = math.radians(heading_deg)
    return speed_m_s * math.sin(h), speed_m_s * math.cos(h)


def escape_waypoints(
    own_pos_enu_m: np.ndarray, own_vel_enu_m_s: np.ndarray,
    nbr_pos_enu_m: np.ndarray, nbr_vel_enu_m_s: np.ndarray, nbr_age_s: np.ndarray,
    nbr_valid: np.ndarray, escape_distance_m: float, params: CollisionParams,
    grid: GridSpec | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(conflict (B,), escape waypoint (B, 2)) for B UAVs against their M-slot tables.

    Only valid table entries are examined, so slots never heard may hold anything. With
    `grid`, escape waypoints are kept on the map (`grid.keep_on_map_m`).
    """
    own = np.ascontiguousarray(own_pos_enu_m, dtype=np.float64)
    escape = own.copy()
    conflict = np.zeros(own.shape[0], dtype=np.bool_)
    if not params.enabled:
        return conflict, escape
    _escape_kernel(
        own, np.ascontiguousarray(own_vel_enu_m_s, dtype=np.float64),
        np.ascontiguousarray(nbr_pos_enu_m, dtype=np.float64),
        np.ascontiguousarray(nbr_vel_enu_m_s, dtype=np.float64),
        np.ascontiguousarray(nbr_age_s, dtype=np.float64),
        np.ascontiguousarray(nbr_valid, dtype=np.bool_),
        float(params.buffer_m), float(params.horizon_s), float(escape_distance_m),
        conflict, escape)
    if grid is not None:
        escape = keep_on_map_m(escape, grid)
    return conflict, escape


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _escape_kernel(own: np.ndarray, own_vel: np.ndarray, nbr_pos: np.ndarray,
                   nbr_vel: np.ndarray, age: np.ndarray, valid: np.ndarray, buffer_m: float,
                   horizon_s: float, escape_m: float, conflict: np.ndarray,
                   escape: np.ndarray) -> None:
    # Called every second for every UAV of a batch against every table slot: a loop here
    # replaces some forty array passes.
    for b in range(valid.shape[0]):
        hit, ex, ey = escape_one(own[b, 0], own[b, 1], own_vel[b, 0], own_vel[b, 1],
                                 nbr_pos[b], nbr_vel[b], age[b], valid[b], buffer_m,
                                 horizon_s, escape_m)
        if hit:
            conflict[b] = True
            escape[b, 0], escape[b, 1] = ex, ey


@numba.njit(cache=True, boundscheck=False, nogil=True, inline="always")
def escape_one(x_m: float, y_m: float, vx: float, vy: float, nbr_pos: np.ndarray,
               nbr_vel: np.ndarray, age: np.ndarray, valid: np.ndarray, buffer_m: float,
               horizon_s: float, escape_m: float) -> tuple[bool, float, float]:
    """The rule for one UAV at (x_m, y_m) flying (vx, vy) against its table's slots (M, 2)
    positions and velocities, (M,) ages and validity: (conflict, escape waypoint), the
    waypoint not yet kept on the map."""
    speed = np.sqrt(vx * vx + vy * vy)
    dx, dy = vx / max(speed, 1e-9), vy / max(speed, 1e-9)
    rx, ry = dy, -dx  # right of the track
    push = 0.0
    hit = False
    for j in range(valid.shape[0]):
        if not valid[j]:
            continue
        wx, wy = nbr_vel[j, 0], nbr_vel[j, 1]
        px = nbr_pos[j, 0] + wx * age[j] - x_m
        py = nbr_pos[j, 1] + wy * age[j] - y_m
        qx, qy = wx - vx, wy - vy
        closing = -(px * qx + py * qy)
        if closing <= 0.0:
            continue  # separating already: no conflict, however close
        t_cpa = min(max(closing / max(qx * qx + qy * qy, 1e-9), 0.0), horizon_s)
        mx, my = px + qx * t_cpa, py + qy * t_cpa
        d = np.sqrt(mx * mx + my * my)
        if d >= buffer_m:
            continue
        # Steer away sideways: the part of "away from the neighbour at CPA" across our
        # track; with (almost) none, as head-on, the rule of the air: turn right.
        across = (-mx * rx - my * ry) / max(d, 1e-9)
        side = 1.0 if abs(across) < _HEAD_ON_SINE else (1.0 if across > 0.0 else -1.0)
        push += side * (buffer_m - d) / buffer_m
        hit = True
    if not hit:
        return False, x_m, y_m
    # Turn 45 deg to the side with the larger weighted push; right on an exact balance.
    turn = -1.0 if push < 0.0 else 1.0
    ex, ey = dx + turn * rx, dy + turn * ry
    norm = np.sqrt(ex * ex + ey * ey)
    if speed < 1e-9:
        ex, ey, norm = rx, ry, 1.0
    return True, x_m + escape_m * ex / max(norm, 1e-9), y_m + escape_m * ey / max(norm, 1e-9)


def authors_escape_waypoints(
    own_pos_enu_m: np.ndarray, own_vel_enu_m_s: np.ndarray,
    nbr_pos_enu_m: np.ndarray, nbr_vel_enu_m_s: np.ndarray, nbr_valid: np.ndarray,
    params: CollisionParams,
) -> tuple[np.ndarray, np.ndarray]:
    """(conflict (B,), escape waypoint (B, 2)) by the rule of the authors' pheromone.py
    (`uav_swarm.airspace`): both the UAV and each neighbour are projected `horizon_s` ahead
    on straight lines (the neighbour from its advertised position, not aged; theirs turns
    at its advertised rate, which a hello here does not carry); a projected distance below
    sqrt(2) x `buffer_m` (their test: squared distance < 2 buffer^2) is a conflict. The
    escape waypoint is the UAV's position plus `escape_leg_m` along "away from the
    neighbour's projection" plus `escape_leg_m` along its own track; against several
    conflicts the last one in table order wins (their "closest" is never updated). Not
    kept on the map, as theirs."""
    own = np.ascontiguousarray(own_pos_enu_m, dtype=np.float64)
    escape = own.copy()
    conflict = np.zeros(own.shape[0], dtype=np.bool_)
    if not params.enabled:
        return conflict, escape
    _authors_kernel(own, np.ascontiguousarray(own_vel_enu_m_s, dtype=np.float64),
                    np.ascontiguousarray(nbr_pos_enu_m, dtype=np.float64),
                    np.ascontiguousarray(nbr_vel_enu_m_s, dtype=np.float64),
                    np.ascontiguousarray(nbr_valid, dtype=np.bool_),
                    2.0 * float(params.buffer_m) ** 2, float(params.horizon_s),
                    float(params.escape_leg_m), conflict, escape)
    return conflict, escape


@numba.njit(cache=True, boundscheck=False, nogil=True)
def _authors_kernel(own: np.ndarray, own_vel: np.ndarray, nbr_pos: np.ndarray,
                    nbr_vel: np.ndarray, valid: np.ndarray, limit_m2: float, ahead_s: float,
                    leg_m: float, conflict: np.ndarray, escape: np.ndarray) -> None:
    # Every UAV against every table slot every second, as the CPA kernel above.
    n, m = valid.shape
    for b in range(n):
        nx = own[b, 0] + own_vel[b, 0] * ahead_s
        ny = own[b, 1] + own_vel[b, 1] * ahead_s
        tx, ty = nx - own[b, 0], ny - own[b, 1]
        track = np.sqrt(tx * tx + ty * ty)
        for j in range(m):
            if not valid[b, j]:
                continue
            ox = nbr_pos[b, j, 0] + nbr_vel[b, j, 0] * ahead_s
            oy = nbr_pos[b, j, 1] + nbr_vel[b, j, 1] * ahead_s
            ax, ay = nx - ox, ny - oy
            d2 = ax * ax + ay * ay
            if not d2 < limit_m2:
                continue
            away = np.sqrt(d2)
            # Their vectors are assumed non-zero; a coincident projection or a UAV standing
            # still contributes no leg instead of a division by zero.
            ex = leg_m * ax / away if away > 0.0 else 0.0
            ey = leg_m * ay / away if away > 0.0 else 0.0
            if track > 0.0:
                ex += leg_m * tx / track
                ey += leg_m * ty / track
            conflict[b] = True
            escape[b, 0] = own[b, 0] + ex
            escape[b, 1] = own[b, 1] + ey
