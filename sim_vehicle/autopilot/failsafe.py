"""The GCS link-loss failsafe and the geofence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mavlink_vocab.modes import Mode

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
        if self.fence is None:
            return np.zeros(self.n, dtype=bool)
        return self.params.array("FENCE_ENABLE") > 0.5

    def inside_fence(self, pos_enu_m: np.ndarray, vehicle: int) -> bool:
        if self.fence is None or not self.fence_enabled()[vehicle]:
            return True
        margin = self.params.value("FENCE_MARGIN", vehicle)
        return bool(self.fence.contains(np.asarray(pos_enu_m), margin))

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
        if self.fence is None:
            return
        active = self.fence_enabled() & self.armed & (self.landed != Landed.ON_GROUND)
        if not (active.any() or self.fence_breached.any()):
            return
        inside = self.fence.contains(self.state.pos_enu_m, self.params.array("FENCE_MARGIN"))
        breach = active & ~inside
        for i in np.flatnonzero(breach & ~self.fence_breached):
            self.fence_breached[i] = True
            self.fence_breach_count[i] += 1
            self.fence_breach_t_s[i] = self.t_s
            # FENCE_ACTION 1 RTL; 2 LOITER and -1 (no action) only via PX4's GF_ACTION
            act = {1: Mode.RTL, 2: Mode.LOITER}.get(int(self.params.value("FENCE_ACTION", i)))
            self._event(i, "fence_breach", "Fence breached" + (f": {act.name}" if act else ""),
                        Severity.CRITICAL, count=int(self.fence_breach_count[i]))
            if act is not None and self.mode[i] != act:
                self._enter(i, act, "fence breach")
        for i in np.flatnonzero(self.fence_breached & ~breach):
            self.fence_breached[i] = False
            self._event(i, "fence_clear", "Fence breach cleared")
