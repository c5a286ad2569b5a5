"""AUTO missions: the stored items, the current item, DO_* items, loiter holds."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mavlink_vocab.modes import FLAVOUR_ARDUPILOT, FLAVOUR_PX4, Mode

from .mission_items import (
    CMD_DO_CHANGE_SPEED,
    CMD_DO_JUMP,
    CMD_NAV_LOITER_TIME,
    CMD_NAV_LOITER_TO_ALT,
    CMD_NAV_LOITER_TURNS,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_NAV_WAYPOINT,
    LOITER_COMMANDS,
    MissionItem,
)
from .outcomes import ACCEPTED, Outcome, Result, Severity
from .state import NAV_TRACK, AutopilotState
from .takeoff import TAKEOFF_ALT_SLACK_M

_MAX_DO_CHAIN = 64  # DO_JUMP loops with no NAV item in between must not hang the sim


class MissionMixin(AutopilotState):
    """The mission of each vehicle and how AUTO flies it."""

    def _start_index(self) -> int:
        return 1 if self.flavour == FLAVOUR_ARDUPILOT else 0

    def _has_mission(self, i: int) -> bool:
        return len(self.missions[i]) > self._start_index()

    def _home_item(self, i: int) -> MissionItem:
        lat, lon = self.geo.to_lat_lon_deg(self.home_enu_m[i])
        return MissionItem(seq=0, frame=0, command=CMD_NAV_WAYPOINT, autocontinue=1,
                           x=round(float(lat) * 1e7), y=round(float(lon) * 1e7),
                           z=float(self.home_alt_amsl_m[i]),
                           pos_enu_m=(float(self.home_enu_m[i, 0]),
                                      float(self.home_enu_m[i, 1])), alt_rel_m=0.0)

    def _write_home_item(self, i: int) -> None:
        # ArduPilot keeps home in mission slot 0 and rewrites it whenever home changes.
        if self.flavour == FLAVOUR_ARDUPILOT and self.missions[i]:
            self.missions[i][0] = self._home_item(i)

    def mission_for_download(self, i: int) -> list[MissionItem]:
        """The stored mission; ArduPilot flavour always has at least the home item."""
        if self.flavour == FLAVOUR_ARDUPILOT and not self.missions[i]:
            return [self._home_item(i)]
        return list(self.missions[i])

    def set_mission(self, i: int, items: list[MissionItem]) -> None:
        """Replace vehicle i's mission (already validated by the adapter)."""
        self.missions[i] = [replace(it, seq=k) for k, it in enumerate(items)]
        self._write_home_item(i)
        self._jumps[i] = {}
        self.mission_seq[i] = self._start_index()
        self.mission_complete[i] = False
        self._event(i, "mission", f"Mission with {len(items)} items", statustext=False,
                    count=len(items))
        if self.mode[i] == Mode.AUTO:
            if self._has_mission(i):
                self._resume_mission(i)
            else:
                self.set_mode(i, Mode.RTL if self.flavour == FLAVOUR_ARDUPILOT else Mode.LOITER,
                              "mission cleared")

    def set_mission_current(self, i: int, seq: int) -> Outcome:
        items = self.missions[i]
        if self.flavour == FLAVOUR_ARDUPILOT and seq == 0:
            seq = 1  # slot 0 is home, ArduPilot moves on to the first real item
        if not 0 <= seq < len(items):
            return Outcome(Result.DENIED, f"mission item {seq} does not exist "
                           f"({len(items)} items)")
        self.mission_seq[i] = seq
        self.mission_complete[i] = False
        if self.mode[i] == Mode.AUTO:
            self._run_item(i, seq)
        return ACCEPTED

    def start_mission(self, i: int) -> Outcome:
        if not self._has_mission(i):
            return Outcome(Result.FAILED, "AUTO: mission is empty")
        self.mission_complete[i] = False
        self._jumps[i] = {}
        self.mission_seq[i] = self._start_index()
        if self.mode[i] == Mode.AUTO:
            self._resume_mission(i)
            return ACCEPTED
        return self.set_mode(i, Mode.AUTO, "mission start")

    def _resume_mission(self, i: int) -> None:
        start = self._start_index()
        seq = int(self.mission_seq[i])
        if self.mission_complete[i] or not start <= seq < len(self.missions[i]):
            seq = start
            self._jumps[i] = {}
            self.mission_complete[i] = False
        self.last_wp_enu_m[i] = self.state.pos_enu_m[i]
        self._run_item(i, seq)

    def _run_item(self, i: int, idx: int) -> None:
        """Make item idx (after any DO_* items there) the current item of vehicle i."""
        items = self.missions[i]
        for _ in range(_MAX_DO_CHAIN):
            if idx >= len(items):
                self._finish_mission(i)
                return
            item = items[idx]
            if item.command == CMD_DO_JUMP:
                idx = self._jump(i, idx, item)
                continue
            if item.command == CMD_DO_CHANGE_SPEED:
                if item.param2 > 0:
                    af = self._base_airframe
                    self.airspeed_override_m_s[i] = float(np.clip(
                        item.param2, af.airspeed_min_m_s, af.airspeed_max_m_s))
                idx += 1
                continue
            break
        else:
            self._event(i, "mission_error", "Mission: DO_JUMP loop without a NAV item",
                        Severity.WARNING)
            self._enter(i, Mode.RTL, "mission error")
            return
        self.mission_seq[i] = idx
        self._event(i, "mission_current", f"Mission: {idx}", statustext=False, seq=idx)
        self._fly_item(i, item)

    def _jump(self, i: int, idx: int, item: MissionItem) -> int:
        target, repeat = int(item.param1), int(item.param2)
        done = self._jumps[i].get(idx, 0)
        if repeat < 0 or done < repeat:
            self._jumps[i][idx] = done + 1
            return target
        return idx + 1

    def _item_target(self, i: int, item: MissionItem) -> tuple[np.ndarray, float]:
        pos = (np.array(item.pos_enu_m, dtype=np.float64) if item.pos_enu_m is not None
               else self.state.pos_enu_m[i].copy())
        alt = float(item.alt_rel_m) if item.alt_rel_m is not None else float(
            self.alt_target_m[i])
        return pos, alt

    def _fly_item(self, i: int, item: MissionItem) -> None:
        cmd = item.command
        self.hold_s[i] = math.nan
        if cmd == CMD_NAV_TAKEOFF:
            alt = float(item.alt_rel_m) if item.alt_rel_m is not None else self.params.value(
                "TKOFF_ALT", i)
            if self._on_ground(i):
                self._park(i)
                if self.armed[i]:
                    self._start_takeoff(i, alt, math.inf)
            elif float(self.state.alt_m[i]) >= alt - TAKEOFF_ALT_SLACK_M:
                self._item_done(i)
            else:
                self._start_takeoff(i, alt, math.inf)
            return
        if self._on_ground(i):
            self._park(i)  # no takeoff item: a plane on the ground stays there
            if self.armed[i]:
                self._event(i, "mission_ground", f"AUTO: item {item.seq} is not a NAV_TAKEOFF,"
                            " staying on the ground", Severity.WARNING)
            return
        if cmd == CMD_NAV_WAYPOINT:
            pos, alt = self._item_target(i, item)
            accept = item.param2 if item.param2 > 0 else math.nan
            self._track(i, pos, alt, origin=self.last_wp_enu_m[i].copy(), accept_m=accept)
        elif cmd == CMD_NAV_RETURN_TO_LAUNCH:
            self._rtl(i)
        elif cmd in LOITER_COMMANDS:
            pos, alt = self._item_target(i, item)
            radius = item.param2 if cmd == CMD_NAV_LOITER_TO_ALT else item.param3
            self._loiter(i, pos, alt, radius_m=radius if radius != 0 else math.nan)
            self._start_hold(i, item)  # counts from the arrival on the circle

    def _start_hold(self, i: int, item: MissionItem) -> None:
        """The loiter of an AUTO loiter item has begun: how long it lasts."""
        cmd = item.command
        if cmd == CMD_NAV_LOITER_TIME:
            self.hold_s[i] = max(item.param1, 0.0)
        elif cmd == CMD_NAV_LOITER_TURNS:
            r = float(self._planned_radius_m(i))
            speed = float(self.airspeed_target_m_s()[i])
            self.hold_s[i] = max(item.param1, 0.0) * 2.0 * math.pi * r / speed
        elif cmd == CMD_NAV_LOITER_TO_ALT:
            self.hold_s[i] = 0.0
            self.hold_needs_alt[i] = True

    def _item_done(self, i: int) -> None:
        seq = int(self.mission_seq[i])
        self._event(i, "mission_item_reached", f"Reached waypoint #{seq}", seq=seq)
        self.last_wp_enu_m[i] = (self.target_enu_m[i].copy() if self.nav[i] == NAV_TRACK
                                 else self.state.pos_enu_m[i].copy())
        self._run_item(i, seq + 1)

    def _finish_mission(self, i: int) -> None:
        self.mission_complete[i] = True
        if self.flavour == FLAVOUR_PX4:
            self._event(i, "mission_complete", "Mission finished, loitering")
            self._enter(i, Mode.LOITER, "mission end")
        else:
            self._event(i, "mission_complete", "Mission complete, changing mode to RTL")
            self._enter(i, Mode.RTL, "mission end")

    def mission_state(self, i: int) -> int:
        """MISSION_STATE numbering: 1 none, 2 not started, 3 active, 5 complete."""
        if not self._has_mission(i):
            return 1
        if self.mission_complete[i]:
            return 5
        return 3 if self.mode[i] == Mode.AUTO else 2
