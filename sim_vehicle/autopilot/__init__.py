"""Batched fixed-wing autopilot: modes, arming, takeoff, missions, RTL, geofence, failsafe.

One `Autopilot` flies every vehicle of a simulator process. Continuous behaviour (guidance
and kinematics) is one numpy step for all vehicles; discrete behaviour (a mode change, a
waypoint reached, a failsafe) is handled per vehicle only for the few vehicles where it
happens. Commands come in as method calls in local ENU metres and altitudes above home; the
MAVLink adapter converts frames and answers with the returned `Outcome`. Things worth telling
a ground station come out as `Event`s (drained by the adapter into STATUSTEXT and logs).

Behaviour follows ArduPlane where that is simple to state:
  - TAKEOFF: ground roll to rotation speed, climb wings-level below TKOFF_LVL_ALT, head for a
    point TKOFF_DIST ahead, finish at TKOFF_ALT - 2 m (or at that distance), loiter there.
  - GUIDED: on entry loiter where the vehicle is; a reposition makes it fly to the target and
    loiter there until the next one (loiter navigation all the way, as ArduPlane).
  - AUTO: item 0 is home (ArduPilot flavour; PX4 starts at 0); DO_* items run at once; at the
    end ArduPilot flavour switches to RTL, PX4 flavour loiters.
  - RTL: fly home at RTL_ALTITUDE, loiter there.  LOITER / CIRCLE: loiter where entered.
  - MANUAL: no sticks in a simulator, so wings level at the current altitude.
  - A vehicle on the ground stays parked unless TAKEOFF mode or an AUTO NAV_TAKEOFF item
    makes it roll.

Time comes in as arguments (simulated t via `step`, wall time for the failsafe floor), so
the same inputs give the same flight.

One class, `Autopilot`, assembled from one module per concern, all sharing the per-vehicle
arrays of `state.AutopilotState`: `boot` (INITIALISING, GPS fix, pre-arm checks, the
flying test), `modes` (mode changes, arming), `guided` (reposition and the other in-flight
commands), `takeoff`, `mission` (AUTO), `failsafe` (link loss and the geofence),
`battery` (the battery monitor and its failsafe), `stats` (flight statistics),
`navigation` (the step). `outcomes` and `mission_items` hold the vocabulary the MAVLink
adapter shares with it.
"""

from __future__ import annotations

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, Mode

from .battery import BatteryMixin
from .boot import BootMixin
from .failsafe import FailsafeMixin, FenceBox
from .guided import GuidedMixin
from .mission import MissionMixin
from .mission_items import (
    CMD_DO_CHANGE_SPEED,
    CMD_DO_JUMP,
    CMD_NAV_LOITER_TIME,
    CMD_NAV_LOITER_TO_ALT,
    CMD_NAV_LOITER_TURNS,
    CMD_NAV_LOITER_UNLIM,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    MISSION_COMMANDS,
    NAV_COMMANDS,
    MissionItem,
)
from .modes import ModesMixin
from .navigation import NavigationMixin
from .outcomes import ACCEPTED, Event, Landed, Outcome, Result, Severity
from .state import (
    NAV_CLIMB,
    NAV_LEVEL,
    NAV_LOITER,
    NAV_PARKED,
    NAV_ROLL,
    NAV_SINK,
    NAV_TAXI,
    NAV_TRACK,
    AutopilotState,
)
from .stats import StatsMixin
from .takeoff import MIN_TAKEOFF_ALT_M, TakeoffMixin


class Autopilot(NavigationMixin, TakeoffMixin, MissionMixin, GuidedMixin, ModesMixin,
                BootMixin, FailsafeMixin, BatteryMixin, StatsMixin, AutopilotState):
    """Modes and navigation of N simulated fixed-wing vehicles."""


__all__ = [
    "ACCEPTED", "CMD_DO_CHANGE_SPEED", "CMD_DO_JUMP", "CMD_NAV_LOITER_TIME",
    "CMD_NAV_LOITER_TO_ALT", "CMD_NAV_LOITER_TURNS", "CMD_NAV_LOITER_UNLIM",
    "CMD_NAV_RETURN_TO_LAUNCH", "CMD_NAV_TAKEOFF", "CMD_NAV_WAYPOINT", "FLAVOUR_ARDUPILOT",
    "FLAVOUR_PX4", "MIN_TAKEOFF_ALT_M", "MISSION_COMMANDS", "NAV_CLIMB", "NAV_COMMANDS",
    "NAV_LEVEL", "NAV_LOITER", "NAV_PARKED", "NAV_ROLL", "NAV_SINK", "NAV_TAXI", "NAV_TRACK",
    "Autopilot", "Event", "FenceBox", "Landed", "MissionItem", "Mode", "Outcome", "Result",
    "Severity",
]
