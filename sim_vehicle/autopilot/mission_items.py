"""The mission items the simulator flies: MAV_CMD numbers and `MissionItem`."""

from __future__ import annotations

from dataclasses import dataclass

# MAV_CMD numbers of the mission items the simulator flies.
CMD_NAV_WAYPOINT = 16
CMD_NAV_LOITER_UNLIM = 17
CMD_NAV_LOITER_TURNS = 18
CMD_NAV_LOITER_TIME = 19
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_TAKEOFF = 22
CMD_NAV_LOITER_TO_ALT = 31
CMD_DO_JUMP = 177
CMD_DO_CHANGE_SPEED = 178
NAV_COMMANDS = frozenset({CMD_NAV_WAYPOINT, CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TURNS,
                          CMD_NAV_LOITER_TIME, CMD_NAV_RETURN_TO_LAUNCH, CMD_NAV_TAKEOFF,
                          CMD_NAV_LOITER_TO_ALT})
MISSION_COMMANDS = NAV_COMMANDS | {CMD_DO_JUMP, CMD_DO_CHANGE_SPEED}
LOITER_COMMANDS = frozenset({CMD_NAV_LOITER_UNLIM, CMD_NAV_LOITER_TURNS, CMD_NAV_LOITER_TIME,
                             CMD_NAV_LOITER_TO_ALT})


@dataclass(frozen=True)
class MissionItem:
    """A mission item as uploaded (raw MISSION_ITEM_INT fields, kept for download) plus its
    position resolved by the adapter: ENU metres and altitude above home, or None for
    DO_* items and for lat/lon 0/0 ("here")."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = 0
    pos_enu_m: tuple[float, float] | None = None
    alt_rel_m: float | None = None
