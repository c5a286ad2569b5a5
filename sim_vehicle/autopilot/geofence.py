"""Uploaded geofence zones: inclusion and exclusion polygons and circles, in local ENU metres.

Pure geometry, no I/O. The mission protocol (MISSION_TYPE_FENCE) brings the zones in as
MAV_CMD_NAV_FENCE_* items; `parse_fence` groups the vertices into polygons and resolves every
position with the autopilot's GeoOrigin (a tangent plane: exact enough for fences of tens of
kilometres), and `Geofence.breached` says, for many positions at once, whether each is outside
the fence.

How zones combine is where the two autopilots differ (read from AC_PolyFence_loader and PX4's
Geofence::isInsidePolygonOrCircle):
  - ArduPilot: inside *every* inclusion zone (their intersection; FENCE_OPTIONS bit
    INCLUSION_UNION turns it into a union) and outside every exclusion zone.
  - PX4: inside *at least one* inclusion zone (if there is any) and outside every exclusion.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from swarm_shared.geo import GeoOrigin

# MAV_CMD numbers of fence items
CMD_FENCE_RETURN_POINT = 5000
CMD_FENCE_POLYGON_INCLUSION = 5001
CMD_FENCE_POLYGON_EXCLUSION = 5002
CMD_FENCE_CIRCLE_INCLUSION = 5003
CMD_FENCE_CIRCLE_EXCLUSION = 5004
POLYGON_COMMANDS = frozenset({CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_POLYGON_EXCLUSION})
CIRCLE_COMMANDS = frozenset({CMD_FENCE_CIRCLE_INCLUSION, CMD_FENCE_CIRCLE_EXCLUSION})
FENCE_COMMANDS = POLYGON_COMMANDS | CIRCLE_COMMANDS | {CMD_FENCE_RETURN_POINT}
INCLUSION_COMMANDS = frozenset({CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_CIRCLE_INCLUSION})

MAX_POLYGON_VERTICES = 100  # ArduPilot's AC_PolyFence_loader limit per polygon


class FenceError(ValueError):
    """A fence item list that is not a valid fence; the message names the item."""

    def __init__(self, seq: int, reason: str, field_name: str = "") -> None:
        super().__init__(f"fence item {seq}: {reason}")
        self.seq = seq
        self.field_name = field_name  # "param1", "x", "y", "command", "frame" or ""


@dataclass(frozen=True)
class FenceVertex:
    """One fence item as uploaded: command, param1 (vertex count or radius), lat/lon in 1e-7
    degrees, and its position resolved to ENU metres."""

    seq: int
    command: int
    frame: int
    param1: float
    x: int
    y: int
    pos_enu_m: tuple[float, float]


@dataclass(frozen=True)
class Polygon:
    vertices_enu_m: np.ndarray  # (K, 2), K >= 3, in order round the edge
    inclusion: bool

    def contains(self, pos_enu_m: np.ndarray) -> np.ndarray:
        """(N,) whether each of the (N, 2) positions is inside (even-odd ray casting)."""
        x, y = pos_enu_m[:, 0:1], pos_enu_m[:, 1:2]
        xa, ya = self.vertices_enu_m[:, 0], self.vertices_enu_m[:, 1]
        xb, yb = np.roll(xa, -1), np.roll(ya, -1)
        straddles = (ya > y) != (yb > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = xa + (y - ya) * (xb - xa) / (yb - ya)
        crossings = straddles & (x < x_cross)
        return (np.count_nonzero(crossings, axis=1) % 2) == 1


@dataclass(frozen=True)
class Circle:
    center_enu_m: np.ndarray  # (2,)
    radius_m: float
    inclusion: bool

    def contains(self, pos_enu_m: np.ndarray) -> np.ndarray:
        return np.hypot(*(pos_enu_m - self.center_enu_m).T) <= self.radius_m


@dataclass(frozen=True)
class Geofence:
    """The zones of one vehicle's uploaded fence, and the items they came from (for
    download)."""

    zones: tuple[Polygon | Circle, ...]
    items: tuple[FenceVertex, ...] = ()
    return_point_enu_m: tuple[float, float] | None = None
    union: bool = False  # inside any inclusion zone suffices (PX4; ArduPilot's option)
    _inclusions: tuple[Polygon | Circle, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_inclusions", tuple(z for z in self.zones if z.inclusion))

    @property
    def empty(self) -> bool:
        return not self.zones

    def breached(self, pos_enu_m: np.ndarray) -> np.ndarray:
        """(N,) whether each (N, 2) position is outside the fence (no zones: never)."""
        pos = np.asarray(pos_enu_m, dtype=np.float64).reshape(-1, 2)
        out = np.zeros(pos.shape[0], dtype=bool)
        for zone in self.zones:
            if not zone.inclusion:
                out |= zone.contains(pos)
        if self._inclusions:
            inside = [zone.contains(pos) for zone in self._inclusions]
            ok = np.any(inside, axis=0) if self.union else np.all(inside, axis=0)
            out |= ~ok
        return out


def parse_fence(items: Sequence[tuple[int, int, int, float, int, int]], geo: GeoOrigin,
                union: bool) -> Geofence:
    """Fence items `(seq, command, frame, param1, x, y)` (lat/lon in 1e-7 degrees, in upload
    order) into a Geofence, or FenceError naming the first bad item. A polygon is `param1`
    consecutive vertex items of one command; a circle is one item with radius `param1`."""
    vertices: list[FenceVertex] = []
    for seq, command, frame, param1, x, y in items:
        if command not in FENCE_COMMANDS:
            raise FenceError(seq, f"command {command} is not a fence item", "command")
        lat, lon = x * 1e-7, y * 1e-7
        if x == 0 and y == 0:
            raise FenceError(seq, "lat/lon 0/0 is not a fence point", "x")
        if not -90.0 <= lat <= 90.0:
            raise FenceError(seq, f"latitude {lat:g}", "x")
        if not -180.0 <= lon <= 180.0:
            raise FenceError(seq, f"longitude {lon:g}", "y")
        if not np.isfinite(param1):
            raise FenceError(seq, "param1 is not finite", "param1")
        east, north = geo.to_enu_m(lat, lon)
        vertices.append(FenceVertex(seq, command, frame, float(param1), int(x), int(y),
                                    (float(east), float(north))))
    zones: list[Polygon | Circle] = []
    return_point = None
    k = 0
    while k < len(vertices):
        v = vertices[k]
        if v.command == CMD_FENCE_RETURN_POINT:
            return_point = v.pos_enu_m
            k += 1
        elif v.command in CIRCLE_COMMANDS:
            if not v.param1 > 0:
                raise FenceError(v.seq, f"circle radius {v.param1:g} m", "param1")
            zones.append(Circle(np.array(v.pos_enu_m), v.param1,
                                v.command == CMD_FENCE_CIRCLE_INCLUSION))
            k += 1
        else:
            count = int(v.param1)
            if count != v.param1 or not 3 <= count <= MAX_POLYGON_VERTICES:
                raise FenceError(v.seq, f"polygon vertex count {v.param1:g} (3.."
                                 f"{MAX_POLYGON_VERTICES})", "param1")
            group = vertices[k:k + count]
            if len(group) < count or any(g.command != v.command or g.param1 != v.param1
                                         for g in group):
                raise FenceError(v.seq, f"polygon of {count} vertices is not {count} "
                                 "consecutive items of one kind", "param1")
            zones.append(Polygon(np.array([g.pos_enu_m for g in group]),
                                 v.command == CMD_FENCE_POLYGON_INCLUSION))
            k += count
    return Geofence(tuple(zones), tuple(vertices), return_point, union)
