"""Boot as ArduPlane goes through it: INITIALISING, then a GPS fix (home, GPS time), then
pre-arm checks passing once the AHRS has settled; a reboot of one vehicle; and whether a
vehicle is flying.

Each vehicle has its own boot clock (`boot_age_s`, what its time_boot_ms reports): all start
together at t = 0, and a reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN) starts one vehicle's
again while the others fly on.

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
# ArduPlane's EKF3 through the recorded boot (its EKF_STATUS_REPORT flags, 1 Hz, and its
# STATUSTEXTs), as fractions of the 23.7 s to pre-arm: uninitialised until its tilt
# alignment (the last 0x400 reported at 11.06 s, the first 0 at 12.06 s with "EKF3 IMU0 tilt
# alignment complete"); then attitude, velocities and height in constant position mode
# (0xa7, first reported at 13.06 s); then a GPS position ("EKF3 IMU0 is using GPS",
# 20.24 s; 0x33f). The steps are placed within what the recording allows so that the
# aligned state lasts 1.26 s of the 23.7: a 1 Hz stream always reports it, whatever its
# phase.
EKF_ALIGNED_FRACTION = 11.8 / 23.7
EKF_ATTITUDE_FRACTION = 13.06 / 23.7
EKF_USING_GPS_FRACTION = 20.24 / 23.7
EKF_UNINITIALISED = 0x400  # EKF_UNINITIALIZED
EKF_CONST_POS = 0xa7  # ATTITUDE | VELOCITY_HORIZ | VELOCITY_VERT | POS_VERT_ABS | CONST_POS_MODE
# ATTITUDE | VELOCITY_HORIZ/VERT | POS_HORIZ_REL/ABS | POS_VERT_ABS | PRED_POS_HORIZ_REL/ABS
EKF_USING_GPS = 0x33f
# ArduPlane's is_flying(): moving at least this fast over the ground while armed (its GPS
# test; the airspeed test says the same for a simulated airframe with no wind on the roll).
FLYING_SPEED_M_S = 5.0


class BootMixin(AutopilotState):
    """Boot phases, pre-arm checks, reboots, and the flying test."""

    @property
    def init_s(self) -> float:
        return min(INIT_FRACTION * self.boot_s, INIT_MAX_S)

    @property
    def boot_age_s(self) -> np.ndarray:
        """(N,) simulated seconds since each vehicle booted; negative while one is down in
        a reboot (`down`)."""
        return self.t_s - self.booted_at_s

    @property
    def down(self) -> np.ndarray:
        """(N,) rebooting: the autopilot is not running, so it sends and hears nothing."""
        return self.t_s < self.booted_at_s

    def is_down(self, i: int) -> bool:
        """`down` of vehicle i alone (the server asks per message)."""
        return self.t_s < self.booted_at_s[i]

    def boot_ms(self, i: int) -> int:
        """Vehicle i's time_boot_ms now (a uint32, as on the wire)."""
        return int(max(self.t_s - self.booted_at_s[i], 0.0) * 1000) & 0xFFFFFFFF

    def boot_ns(self, i: int) -> int:
        """Vehicle i's boot clock in ns (TIMESYNC; in us, GPS_GLOBAL_ORIGIN)."""
        return int(max(self.t_s - self.booted_at_s[i], 0.0) * 1e9)

    @property
    def initialising(self) -> np.ndarray:
        """(N,) still INITIALISING: no mode changes, no arming."""
        return self.boot_age_s < self.init_s

    @property
    def gps_fix_s(self) -> float:
        return GPS_FIX_FRACTION * self.boot_s

    @property
    def gps_detected(self) -> np.ndarray:
        """(N,) the autopilot has found its GPS (no fix yet before `gps_fixed`)."""
        return self.boot_age_s >= self.gps_fix_s - GPS_DETECTED_BEFORE_FIX_S

    @property
    def gps_fixed(self) -> np.ndarray:
        """(N,) the GPS has a 3-D fix: position, home and GPS time are known from here on."""
        return self.boot_age_s >= self.gps_fix_s

    @property
    def ekf_position_s(self) -> float:
        return self.gps_fix_s + EKF_POSITION_AFTER_FIX_S

    @property
    def ekf_has_position(self) -> np.ndarray:
        """(N,) the EKF has a position: home has been told, the second AHRS streams."""
        return self.boot_age_s >= self.ekf_position_s

    def ekf_status_flags(self, i: int) -> int:
        """Vehicle i's EKF_STATUS_REPORT flags now (ArduPlane's EKF3 through its boot). The
        GPS position comes no earlier than the EKF's first position (`ekf_has_position`),
        which a short `boot_s` would otherwise put after it."""
        age_s = self.boot_age_s[i]
        if age_s >= max(EKF_USING_GPS_FRACTION * self.boot_s, self.ekf_position_s):
            return EKF_USING_GPS
        if age_s >= EKF_ATTITUDE_FRACTION * self.boot_s:
            return EKF_CONST_POS
        return 0 if age_s >= EKF_ALIGNED_FRACTION * self.boot_s else EKF_UNINITIALISED

    def reboot(self, i: int, boots_at_s: float) -> None:
        """Vehicle i goes down now and boots again at simulated time `boots_at_s` (inf:
        until `boot_at` says when). What its autopilot keeps in
        storage survives: parameters (ArduPilot and PX4 save every PARAM_SET), the mission,
        the uploaded fence and the flight statistics. Everything it only knew in memory is
        gone: it boots disarmed in its first mode, INITIALISING, with no GPS fix, no home
        and no EKF origin until its new fix, and home is then where the vehicle stands. The
        caller refuses a reboot while armed, as both autopilots do, so the vehicle is
        on the ground."""
        self.booted_at_s[i] = max(boots_at_s, self.t_s)
        self.mode[i] = int(self.boot_mode)
        self.armed[i] = False
        self._park(i)
        here = self.state.pos_enu_m[i].copy()
        for array in (self.origin_enu_m, self.target_enu_m, self.center_enu_m,
                      self.takeoff_start_m, self.last_wp_enu_m, self.home_enu_m):
            array[i] = here
        for array in (self.radius_override_m, self.airspeed_override_m_s,
                      self.accept_radius_m, self.hold_s, self.hold_start_s,
                      self.takeoff_alt_request_m, self.batt_low_since_s,
                      self.batt_crt_since_s, self.batt_fs_due_s):
            array[i] = np.nan
        self.loiter_dir[i] = 0.0
        self.hold_needs_alt[i] = self.arrival_pending[i] = False
        self.mission_seq[i] = 0
        self.mission_complete[i] = False
        self._jumps[i] = {}
        self.last_hb_t_s[i] = self.last_hb_wall_s[i] = -np.inf
        self.fs_active[i] = self.fs_pending[i] = False
        self.fence_breached[i] = False
        self.fence_breach_count[i] = 0
        self.fence_breach_t_s[i] = 0.0
        # Values changed for this boot only (DO_FENCE_ENABLE) go back to the stored ones.
        for name, stored in self.unsaved[i].items():
            self.params.set(i, name, stored)
        self.unsaved[i].clear()
        self.count_boot(i)
        # The monitor counts from this boot (ArduPilot then reads BATT_CAPACITY full); the
        # pack, its voltage and PX4's estimate of what is left, stay as they were.
        self.batt_monitor_zero_mah[i] = self.batt_consumed_mah[i]
        self.batt_monitor_zero_wh[i] = self.batt_energy_wh[i]
        self.batt_failsafe[i] = 0
        self.batt_fs_active[i] = False
        self.batt_action_rank[i] = np.iinfo(np.int64).max
        self.ekf_origin_set[i] = False

    def boot_at(self, i: int, at_s: float) -> None:
        """A vehicle that is down boots at `at_s` (not before now)."""
        if self.down[i]:
            self.booted_at_s[i] = max(at_s, self.t_s)

    def prearm_ok(self) -> np.ndarray:
        """(N,) pre-arm checks pass (the SYS_STATUS PREARM_CHECK health bit); ARMING_CHECK
        0 skips them."""
        ok = (self.boot_age_s >= self.boot_s) & self.battery_prearm_ok()
        if self.fence is not None or self._any_zones:
            ok &= ~self.fence_enabled() | ~self._outside_fence(self.state.pos_enu_m)
        return ok | (self.params.array("ARMING_CHECK") == 0)

    def prearm_failures(self, i: int) -> list[str]:
        problems: list[str] = []
        if self.params.value("ARMING_CHECK", i) == 0:
            return problems
        if self.boot_age_s[i] < self.boot_s:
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
