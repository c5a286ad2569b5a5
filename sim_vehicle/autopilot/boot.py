"""Boot as ArduPlane goes through it: INITIALISING, then a GPS fix (home, GPS time), then
pre-arm checks passing once the AHRS has settled; and whether a vehicle is flying.

The recorded ArduPlane 4.7 SITL reported custom mode 16 (INITIALISING, system_status
CALIBRATING) for its first second or two, had its GPS fix at 41 % of the time it took to pass
its pre-arm checks (9.7 s of 23.7 s), set home and GPS time at the fix and not before. The
simulator keeps those proportions of `boot_s`, the time its pre-arm checks take.
"""

from __future__ import annotations

import numpy as np

from .outcomes import Landed
from .state import AutopilotState

INIT_FRACTION = 0.25  # of boot_s spent INITIALISING ...
INIT_MAX_S = 1.0  # ... but never longer than this
GPS_FIX_FRACTION = 0.41  # of boot_s until the GPS has a 3-D fix (9.7 s of 23.7 s recorded)
# Recorded: the GPS was detected ("GPS 1: detected u-blox", GPS_RAW_INT fix type 0 -> 1, the
# SYS_STATUS GPS sensor present) one second before its fix.
GPS_DETECTED_BEFORE_FIX_S = 1.0
# ArduPlane, recorded: its EKF has a position 1 s after the GPS fix; the first home
# (HOME_POSITION on every link) is told then, and AHRS2 streams from then on.
EKF_POSITION_AFTER_FIX_S = 1.0
# ArduPlane's is_flying(): moving at least this fast over the ground while armed (its GPS
# test; the airspeed test says the same for a simulated airframe with no wind on the roll).
FLYING_SPEED_M_S = 5.0


class BootMixin(AutopilotState):
    """Boot phases, pre-arm checks, and the flying test."""

    @property
    def init_s(self) -> float:
        return min(INIT_FRACTION * self.boot_s, INIT_MAX_S)

    @property
    def initialising(self) -> bool:
        """Still INITIALISING: no mode changes, no arming (all vehicles boot together)."""
        return self.t_s < self.init_s

    @property
    def gps_fix_s(self) -> float:
        return GPS_FIX_FRACTION * self.boot_s

    @property
    def gps_detected(self) -> bool:
        """The autopilot has found its GPS (no fix yet before `gps_fixed`)."""
        return self.t_s >= self.gps_fix_s - GPS_DETECTED_BEFORE_FIX_S

    @property
    def gps_fixed(self) -> bool:
        """The GPS has a 3-D fix: position, home and GPS time are known from here on."""
        return self.t_s >= self.gps_fix_s

    @property
    def ekf_position_s(self) -> float:
        return self.gps_fix_s + EKF_POSITION_AFTER_FIX_S

    @property
    def ekf_has_position(self) -> bool:
        """The EKF has a position: home has been told, the second AHRS streams."""
        return self.t_s >= self.ekf_position_s

    def prearm_ok(self) -> np.ndarray:
        """(N,) pre-arm checks pass (the SYS_STATUS PREARM_CHECK health bit); ARMING_CHECK
        0 skips them."""
        ok = np.full(self.n, self.t_s >= self.boot_s) & self.battery_prearm_ok()
        if self.fence is not None or self._any_zones:
            ok &= ~self.fence_enabled() | ~self._outside_fence(self.state.pos_enu_m)
        return ok | (self.params.array("ARMING_CHECK") == 0)

    def prearm_failures(self, i: int) -> list[str]:
        problems: list[str] = []
        if self.params.value("ARMING_CHECK", i) == 0:
            return problems
        if self.t_s < self.boot_s:
            problems.append("waiting for GPS and AHRS to settle")
        if not self.inside_fence(self.state.pos_enu_m[i], i):
            problems.append("vehicle outside the fence")
        problems += self.battery_prearm_failures(i)
        return problems

    def flying(self) -> np.ndarray:
        """(N,) ArduPlane's is_flying(): armed and in the air, or rolling for takeoff fast
        enough to count as moving."""
        rolling_fast = (self.landed == Landed.TAKEOFF) & (
            self.state.airspeed_m_s >= FLYING_SPEED_M_S)
        return self.armed & ((self.landed == Landed.IN_AIR) | rolling_fast)
