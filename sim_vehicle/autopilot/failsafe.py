"""The GCS link-loss failsafe and the geofence: the `--fence-origin` rectangle (grown by
FENCE_MARGIN) and the zones uploaded with MISSION_TYPE_FENCE (`geofence.py`), both checked
every step; a breach runs FENCE_ACTION (PX4: GF_ACTION)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavlink_vocab.modes import FLAVOUR_PX4, Mode

from .geofence import Geofence
from .outcomes import Landed, Severity


@dataclass(frozen=True)
class FenceBox:
    """The search rectangle in ENU metres; the fence is this grown by FENCE_MARGIN."""

    x_min_m: float
    y_min_m: float
    x_max_m: float
    y_max_m: float

    def contains(self, pos_enu_m: np.ndarray, margin_m: np.ndarray | float) -> np.ndarray:
        pos = np.asarray(pos_enu_m, dtype=np.float64)
        m = np.asarray(margin_m, dtype=np.float64)
        x, y = pos[..., 0], pos[..., 1]
        return ((x >= self.x_min_m - m) & (x <= self.x_max_m + m)
                & (y >= self.y_min_m - m) & (y <= self.y_max_m + m))



class FailsafeMixin:
    """Heartbeats feed the link-loss failsafe; the fence is checked every step. Part of
    `Autopilot` (its state is `AutopilotState`, which imports `FenceBox` from here)."""

    def fence_enabled(self) -> np.ndarray:
        """(N,) whether each vehicle's fence is checked: the `--fence-origin` rectangle and
        the uploaded zones while FENCE_ENABLE is on; on PX4 uploaded zones also whenever
        GF_ACTION is not 0 ("none"), as PX4 checks any geofence it has."""
        on = self.params.array("FENCE_ENABLE") > 0.5
        if self.fence is None:
            on = on & self._has_zones
        if self.flavour == FLAVOUR_PX4:
            on = on | (self._has_zones & (self.params.array("FENCE_ACTION") != -1))
        return on

    def has_geofence(self, i: int) -> bool:
        """Vehicle i holds uploaded fence zones."""
        return bool(self._has_zones[i])

    def set_geofence(self, i: int, fence: Geofence) -> None:
        """Replace vehicle i's uploaded fence (validated by the adapter; empty clears it)."""
        self.geofences[i] = fence
        self._has_zones[i] = not fence.empty
        self._any_zones = bool(self._has_zones.any())
        self._event(i, "fence", f"Fence with {len(fence.items)} items", statustext=False,
                    count=len(fence.items))

    def _outside_fence(self, pos_enu_m: np.ndarray,
                       vehicles: np.ndarray | None = None) -> np.ndarray:
        """Whether each vehicle (all, or those listed) at its (k, 2) position is outside its
        fence (the rectangle grown by FENCE_MARGIN, and the uploaded zones), enabled or not.
        Every step runs this for all vehicles, so that case is one array expression."""
        pos = np.asarray(pos_enu_m, dtype=np.float64).reshape(-1, 2)
        margin = self.params.array("FENCE_MARGIN")
        zoned = self._has_zones
        if vehicles is not None:
            margin, zoned = margin[vehicles], zoned[vehicles]
        if self.fence is not None:
            out = ~self.fence.contains(pos, margin)
        else:
            out = np.zeros(pos.shape[0], dtype=bool)
        if self._any_zones:
            for k in np.flatnonzero(zoned):
                i = k if vehicles is None else vehicles[k]
                out[k] |= bool(self.geofences[i].breached(pos[k])[0])
        return out

    def inside_fence(self, pos_enu_m: np.ndarray, vehicle: int) -> bool:
        if not self.fence_enabled()[vehicle]:
            return True
        return not bool(self._outside_fence(pos_enu_m, np.array([vehicle]))[0])

    def heartbeat(self, i: int, wall_s: float) -> None:
        """A GCS or companion HEARTBEAT arrived for vehicle i."""
        self.last_hb_t_s[i] = self.t_s
        self.last_hb_wall_s[i] = wall_s
        if self.fs_active[i]:
            self.fs_active[i] = False
            self.fs_pending[i] = False
            self._event(i, "failsafe_cleared", "Failsafe cleared: GCS heartbeat back")

    def _check_failsafe(self, wall_s: float) -> None:
        p = self.params
        candidates = ((p.array("FS_GCS_ENABL") > 0.5) & self.armed & ~self.fs_active
                      & (self.landed != Landed.ON_GROUND) & np.isfinite(self.last_hb_t_s))
        if not candidates.any():
            return
        quiet_s = self.t_s - self.last_hb_t_s
        lost = (candidates & (quiet_s >= p.array("FS_LONG_TIMEOUT"))
                & (wall_s - self.last_hb_wall_s >= p.array("SIM_FS_WALL_S")))
        for i in np.flatnonzero(lost):
            self.fs_active[i] = True
            action = int(p.value("FS_LONG_ACTN", i))
            name = {0: "continue", 1: "RTL", 2: "LOITER"}[action]
            if self.landed[i] == Landed.TAKEOFF:
                self.fs_pending[i] = True
                name += " after takeoff"
            self._event(i, "failsafe", f"Failsafe: no GCS heartbeat {quiet_s[i]:.0f}s, {name}",
                        Severity.CRITICAL, action=action, quiet_s=float(quiet_s[i]))
            if not self.fs_pending[i]:
                self._failsafe_action(i)

    def _failsafe_action(self, i: int) -> None:
        action = int(self.params.value("FS_LONG_ACTN", i))
        if action == 1 and self.mode[i] != Mode.RTL:
            self._enter(i, Mode.RTL, "failsafe")
        elif action == 2 and self.mode[i] != Mode.LOITER:
            self._enter(i, Mode.LOITER, "failsafe")

    def _check_fence(self) -> None:
        if self.fence is None and not self._any_zones and not self.fence_breached.any():
            return  # (a breach outlives its fence only until this step clears it)
        active = self.fence_enabled() & self.armed & (self.landed != Landed.ON_GROUND)
        if not (active.any() or self.fence_breached.any()):
            return
        breach = active & self._outside_fence(self.state.pos_enu_m)
        for i in np.flatnonzero(breach & ~self.fence_breached):
            self.fence_breached[i] = True
            self.fence_breach_count[i] += 1
            self.fence_breach_t_s[i] = self.boot_age_s[i]  # ArduPilot: millis()
            # FENCE_ACTION 1 RTL; 2 LOITER and -1 (no action) only via PX4's GF_ACTION
            act = {1: Mode.RTL, 2: Mode.LOITER}.get(int(self.params.value("FENCE_ACTION", i)))
            self._event(i, "fence_breach", "Fence breached" + (f": {act.name}" if act else ""),
                        Severity.CRITICAL, count=int(self.fence_breach_count[i]))
            if act is not None and self.mode[i] != act:
                self._enter(i, act, "fence breach")
        for i in np.flatnonzero(self.fence_breached & ~breach):
            self.fence_breached[i] = False
            self._event(i, "fence_clear", "Fence breach cleared")
