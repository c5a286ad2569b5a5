"""Mission items on the wire: validation of uploaded items and upload session state.

The mission protocol (MISSION_COUNT -> MISSION_REQUEST_INT* -> MISSION_ITEM_INT* ->
MISSION_ACK) is driven by `sim_vehicle.protocol`; this module checks each item the way
ArduPilot's mission library does (known command, usable frame, coordinates in range) and
resolves its position into the autopilot's local frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from swarm_shared.geo import GeoOrigin

from .autopilot import CMD_DO_JUMP, MISSION_COMMANDS, NAV_COMMANDS, MissionItem

# MAV_MISSION_RESULT numbering
MISSION_ACCEPTED = 0
MISSION_ERROR = 1
MISSION_UNSUPPORTED_FRAME = 2
MISSION_UNSUPPORTED = 3
MISSION_NO_SPACE = 4
MISSION_INVALID_PARAM1 = 6
MISSION_INVALID_PARAM5_X = 10
MISSION_INVALID_PARAM6_Y = 11
MISSION_INVALID_PARAM7 = 12
MISSION_INVALID_SEQUENCE = 13
MISSION_DENIED = 14

FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
ABSOLUTE_FRAMES = frozenset({FRAME_GLOBAL, FRAME_GLOBAL_INT})
RELATIVE_FRAMES = frozenset({FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT})

MAX_ITEMS = 700  # about what an ArduPilot board stores
UPLOAD_RETRY_WALL_S = 1.0  # re-request a missing item after this long
UPLOAD_MAX_RETRIES = 5


@dataclass(frozen=True)
class ItemCheck:
    item: MissionItem | None
    result: int  # MAV_MISSION_RESULT
    reason: str = ""


def parse_item(seq: int, frame: int, command: int, current: int, autocontinue: int,
               params: tuple[float, float, float, float], x: float, y: float, z: float,
               is_int: bool, geo: GeoOrigin, home_alt_amsl_m: float,
               count: int | None = None) -> ItemCheck:
    """Validate one uploaded mission item and resolve its position.

    `x`/`y` are latitude/longitude in 1e7 degrees for MISSION_ITEM_INT (`is_int`) and in
    degrees for the float MISSION_ITEM. Lat/lon 0/0 means "where the vehicle is".
    """
    if command not in MISSION_COMMANDS:
        return ItemCheck(None, MISSION_UNSUPPORTED, f"item {seq}: command {command} is not "
                         "supported by the simulator")
    if is_int:
        x_e7, y_e7 = int(x), int(y)
        lat, lon = x_e7 * 1e-7, y_e7 * 1e-7
    else:
        if not (math.isfinite(x) and math.isfinite(y)):
            return ItemCheck(None, MISSION_INVALID_PARAM5_X, f"item {seq}: lat/lon not finite")
        lat, lon = float(x), float(y)
        x_e7, y_e7 = round(lat * 1e7), round(lon * 1e7)
    p1, p2 = params[0], params[1]
    pos = None
    alt_rel = None
    if command in NAV_COMMANDS:
        if frame not in ABSOLUTE_FRAMES | RELATIVE_FRAMES:
            return ItemCheck(None, MISSION_UNSUPPORTED_FRAME,
                             f"item {seq}: frame {frame} not supported (use 0, 3, 5 or 6)")
        if not -90.0 <= lat <= 90.0:
            return ItemCheck(None, MISSION_INVALID_PARAM5_X, f"item {seq}: latitude {lat:g}")
        if not -180.0 <= lon <= 180.0:
            return ItemCheck(None, MISSION_INVALID_PARAM6_Y, f"item {seq}: longitude {lon:g}")
        if not math.isfinite(z):
            return ItemCheck(None, MISSION_INVALID_PARAM7, f"item {seq}: altitude not finite")
        if x_e7 != 0 or y_e7 != 0:
            east_north = geo.to_enu_m(lat, lon)
            pos = (float(east_north[0]), float(east_north[1]))
        alt_rel = float(z) if frame in RELATIVE_FRAMES else float(z) - home_alt_amsl_m
    elif command == CMD_DO_JUMP:
        if not (math.isfinite(p1) and p1 == int(p1) and p1 >= 0
                and (count is None or p1 < count)):
            return ItemCheck(None, MISSION_INVALID_PARAM1,
                             f"item {seq}: DO_JUMP target {p1} is not an item")
        if not math.isfinite(p2):
            return ItemCheck(None, MISSION_INVALID_PARAM1 + 1,
                             f"item {seq}: DO_JUMP repeat count not finite")
    clean = tuple(v if math.isfinite(v) else 0.0 for v in params)
    item = MissionItem(seq=seq, frame=frame, command=command, current=current,
                       autocontinue=autocontinue, param1=clean[0], param2=clean[1],
                       param3=clean[2], param4=clean[3], x=x_e7, y=y_e7, z=float(z),
                       pos_enu_m=pos, alt_rel_m=alt_rel)
    return ItemCheck(item, MISSION_ACCEPTED)


@dataclass
class Upload:
    """A mission (or fence) upload in progress from one link."""

    link: object
    peer: tuple[int, int]  # (sysid, compid) of the uploader, for MISSION_REQUEST_INT targets
    count: int
    last_wall_s: float
    items: list[MissionItem] = field(default_factory=list)
    retries: int = 0
    mission_type: int = 0  # MAV_MISSION_TYPE: 0 mission, 1 fence

    @property
    def next_seq(self) -> int:
        return len(self.items)
