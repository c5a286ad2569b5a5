"""The battery monitor, as ArduPlane's (AP_BattMonitor): the pack's current integrated into
mAh and Wh used, the remaining percentage against BATT_CAPACITY, the battery pre-arm checks,
and the low and critical battery failsafes with their actions. The pack itself is
`sim_vehicle.battery`.

ArduPilot flavour, as AP_BattMonitor::check_failsafe and Plane::handle_battery_failsafe:
only while armed; a level is reached when the voltage has stayed below BATT_LOW_VOLT
(BATT_CRT_VOLT) for longer than BATT_LOW_TIMER seconds (a timer of 0 turns the voltage
checks off), or at once when less than BATT_LOW_MAH (BATT_CRT_MAH) remains of BATT_CAPACITY
(a threshold of 0 is off); critical outranks low and a level once reached stays. Each new
level says "Battery 1 is low|critical <V>V used <mAh> mAh" (WARNING) and runs
BATT_FS_LOW_ACT (BATT_FS_CRT_ACT) if that action ranks at least as high as the last one run
(Plane's order: Land, AUTOLAND or RTL, RTL, none): 0 nothing more; 1 RTL; 2 Land and 7
AUTOLAND-or-RTL, which with no landing sequence or AUTOLAND simulated are RTL too. Arming
is refused while a low or critical condition holds or a critical threshold is not below its
low one (AP_BattMonitor_Backend::arming_checks).

PX4 flavour, as Battery::determineWarning, commander's battery check and the failsafe
framework (Failsafe::fromBatteryWarningActParam): the warning is LOW, CRITICAL or EMERGENCY
below BAT_LOW_THR, BAT_CRIT_THR or BAT_EMERGEN_THR of the pack left, and while armed it only
rises. COM_LOW_BAT_ACT: 0 warns only; 1 (Return), 2 (Land) and 3 (Return at critical, Land
at emergency) act from CRITICAL on, Land flown as Return (no landing is simulated). The
action holds the vehicle in Hold for COM_FAIL_ACT_T seconds ("Failsafe activated: entering
Hold for N seconds"), then returns ("Failsafe activated"), at once when the delay is 0 or a
battery action already holds; a vehicle already in Return only warns. A mode change asked
for from outside takes over (the failsafe warns only until the level worsens). The levels
themselves are PX4 events, not STATUSTEXTs: logged, not sent. Arming is refused at
CRITICAL or worse.
"""

from __future__ import annotations

import numpy as np

from mavlink_vocab.modes import FLAVOUR_PX4, Mode

from .. import battery
from .outcomes import Severity
from .state import NAV_PARKED, AutopilotState

LEVEL_NONE, LEVEL_LOW, LEVEL_CRITICAL = 0, 1, 2
_LEVEL_NAMES = {LEVEL_LOW: "low", LEVEL_CRITICAL: "critical"}
# BATT_FS_*_ACT values the simulator flies, highest priority first (Plane's
# _failsafe_priorities less Terminate, Parachute and the QuadPlane landings): 2 Land and
# 7 AUTOLAND or RTL fly RTL here; 0 does nothing more.
ACTION_PRIORITY = (2, 7, 1, 0)
_RTL_ACTIONS = (1, 2, 7)
# capacity_remaining_pct: ArduPilot reports no percentage for a capacity this small or less.
MIN_CAPACITY_MAH = 10.0
PX4_LEVEL_EMERGENCY = 3
# PX4's warning texts (events, severity) per level (failsafe framework, notifyUser).
_PX4_WARNINGS = {LEVEL_LOW: ("Low battery level, return advised", Severity.WARNING),
                 LEVEL_CRITICAL: ("Critical battery level, land now", Severity.CRITICAL),
                 PX4_LEVEL_EMERGENCY: ("Emergency battery level, land immediately",
                                       Severity.EMERGENCY)}
# PX4 ends these STATUSTEXTs with a tab.
PX4_FAILSAFE_HOLD_TEXT = "Failsafe activated: entering Hold for {:.0f} seconds\t"
PX4_FAILSAFE_TEXT = "Failsafe activated\t"


class BatteryMixin(AutopilotState):
    """The pack drawn by the flight each step, its checks and the battery failsafe."""

    def _step_battery(self, dt_s: float) -> None:
        p, st = self.params, self.state
        battery.step_packs(self.armed & (self.nav != NAV_PARKED), st.airspeed_m_s,
                           st.climb_m_s, p.array("SIM_BATT_CAP_AH"),
                           p.array("SIM_BATT_VOLTAGE"), p.array("SIM_BATT_RES_OHM"),
                           float(dt_s), self.batt_consumed_mah, self.batt_energy_wh,
                           self.batt_current_a, self.batt_voltage_v)

    @property
    def monitor_consumed_mah(self) -> np.ndarray:
        """(N,) mAh the battery monitor has counted since this boot."""
        return self.batt_consumed_mah - self.batt_monitor_zero_mah

    @property
    def monitor_energy_wh(self) -> np.ndarray:
        """(N,) Wh the battery monitor has counted since this boot."""
        return self.batt_energy_wh - self.batt_monitor_zero_wh

    def battery_remaining_pcts(self) -> np.ndarray:
        """(N,) whole percent of BATT_CAPACITY each vehicle has left, rounded down as
        ArduPilot does; -1 where no capacity (10 mAh or less) is set."""
        capacity = self.params.array("BATT_CAPACITY")
        with np.errstate(divide="ignore", invalid="ignore"):
            left = np.floor(100.0 * (capacity - self.monitor_consumed_mah) / capacity)
        return np.where(capacity > MIN_CAPACITY_MAH, np.clip(left, 0, 100), -1).astype(
            np.int64)

    def battery_remaining_pct(self, i: int) -> int:
        return int(self.battery_remaining_pcts()[i])

    def px4_battery_levels(self, left: np.ndarray | None = None) -> np.ndarray:
        """(N,) PX4's battery warning now, from the fraction of the pack left (an unlimited
        pack is always full; `left`: that fraction, if the caller has it already): 0 none,
        1 low, 2 critical, 3 emergency."""
        p = self.params
        if left is None:
            left = battery.state_of_charge(self.batt_consumed_mah, p.array("SIM_BATT_CAP_AH"))
        return np.where(left < p.array("BAT_EMERGEN_THR"), PX4_LEVEL_EMERGENCY,
                        np.where(left < p.array("BAT_CRIT_THR"), LEVEL_CRITICAL,
                                 np.where(left < p.array("BAT_LOW_THR"), LEVEL_LOW,
                                          LEVEL_NONE)))

    def _check_px4_battery_failsafe(self) -> None:
        now = self.px4_battery_levels()
        armed = self.armed
        rising = armed & (now > self.batt_failsafe)
        self.batt_failsafe[~armed] = now[~armed]  # disarmed: the live level
        for i in np.flatnonzero(rising):
            level = int(now[i])
            self.batt_failsafe[i] = level
            text, severity = _PX4_WARNINGS[level]
            self._event(i, "battery_failsafe", text, severity, statustext=False,
                        level=level, consumed_mah=float(self.monitor_consumed_mah[i]))
            if level < LEVEL_CRITICAL or self.params.value("COM_LOW_BAT_ACT", i) == 0:
                continue
            if self.mode[i] == Mode.RTL:
                continue  # returning already: a warning only
            delay_s = self.params.value("COM_FAIL_ACT_T", i)
            if delay_s > 0 and not self.batt_fs_active[i]:
                self._enter(i, Mode.LOITER, "battery failsafe")
                self.batt_fs_due_s[i] = self.t_s + delay_s
                self._event(i, "battery_failsafe_hold", PX4_FAILSAFE_HOLD_TEXT.format(delay_s),
                            Severity.CRITICAL)
            else:
                self._px4_battery_return(i)
            self.batt_fs_active[i] = True
        for i in np.flatnonzero(self.batt_fs_due_s <= self.t_s):
            self._px4_battery_return(i)

    def _px4_battery_return(self, i: int) -> None:
        self.batt_fs_due_s[i] = np.nan
        self._enter(i, Mode.RTL, "battery failsafe")
        self._event(i, "battery_failsafe_action", PX4_FAILSAFE_TEXT, Severity.CRITICAL)

    def _battery_takeover(self, i: int) -> None:
        """PX4: a mode change from outside ends a battery failsafe's hold on the vehicle."""
        self.batt_fs_active[i] = False
        self.batt_fs_due_s[i] = np.nan

    def battery_failsafe_holds(self) -> np.ndarray:
        """(N,) a battery failsafe makes the HEARTBEAT CRITICAL: ArduPlane once any level
        was reached (battery.has_failsafed()), PX4 while its action holds."""
        if self.flavour == FLAVOUR_PX4:
            return self.batt_fs_active
        return self.batt_failsafe > LEVEL_NONE

    def _check_battery_failsafe(self) -> None:
        if self.flavour == FLAVOUR_PX4:
            self._check_px4_battery_failsafe()
            return
        if not (self.armed.any() and self._battery_thresholds()[0]):
            # Nothing can be reached (the default: every threshold 0), or nobody flies: no
            # voltage has been below a threshold since.
            self.batt_low_since_s[:] = np.nan
            self.batt_crt_since_s[:] = np.nan
            return
        low = self._battery_below("BATT_LOW_VOLT", "BATT_LOW_MAH", self.batt_low_since_s)
        critical = self._battery_below("BATT_CRT_VOLT", "BATT_CRT_MAH", self.batt_crt_since_s)
        level = np.where(critical, LEVEL_CRITICAL, np.where(low, LEVEL_LOW, LEVEL_NONE))
        level = np.where(self.armed, level, LEVEL_NONE)
        for i in np.flatnonzero(level > self.batt_failsafe):
            self.batt_failsafe[i] = level[i]
            name = _LEVEL_NAMES[int(level[i])]
            voltage, used = float(self.batt_voltage_v[i]), float(self.monitor_consumed_mah[i])
            self._event(i, "battery_failsafe",
                        f"Battery 1 is {name} {voltage:.2f}V used {used:.0f} mAh",
                        Severity.WARNING, level=name, voltage_v=voltage, consumed_mah=used)
            act = "BATT_FS_CRT_ACT" if level[i] == LEVEL_CRITICAL else "BATT_FS_LOW_ACT"
            action = int(self.params.value(act, i))
            rank = ACTION_PRIORITY.index(action)
            if rank > self.batt_action_rank[i]:
                continue  # a higher-ranked action ran already
            self.batt_action_rank[i] = rank
            if action in _RTL_ACTIONS and self.mode[i] != Mode.RTL:
                self._enter(i, Mode.RTL, "battery failsafe")

    def _battery_thresholds(self) -> tuple[bool, bool]:
        """(a failsafe can be reached, any threshold is set) over all vehicles, cached per
        parameter version: the step and every telemetry snapshot ask. Plane's defaults
        (every threshold 0) give (False, False), and the checks cost nothing."""
        cached = self._batt_thresholds_cache
        if cached is not None and cached[0] == self.params.version:
            return cached[1]
        p = self.params
        volts = (p.array("BATT_LOW_VOLT") > 0) | (p.array("BATT_CRT_VOLT") > 0)
        mahs = (p.array("BATT_LOW_MAH") > 0) | (p.array("BATT_CRT_MAH") > 0)
        flags = (bool(np.any((volts & (p.array("BATT_LOW_TIMER") > 0)) | mahs)),
                 bool(np.any(volts | mahs)))
        self._batt_thresholds_cache = (self.params.version, flags)
        return flags

    def _battery_below(self, volt_param: str, mah_param: str, since_s: np.ndarray
                       ) -> np.ndarray:
        """(N,) this level is reached: the voltage below `volt_param` for longer than
        BATT_LOW_TIMER seconds (`since_s` keeps when it went below, NaN while above), or
        less than `mah_param` left of BATT_CAPACITY."""
        p = self.params
        timer_s = p.array("BATT_LOW_TIMER")
        under = (timer_s > 0) & self._below_voltage(volt_param)
        since_s[~under] = np.nan
        since_s[under & np.isnan(since_s)] = self.t_s
        return (under & (self.t_s - since_s > timer_s)) | self._below_capacity(mah_param)

    def _below_voltage(self, volt_param: str) -> np.ndarray:
        threshold_v = self.params.array(volt_param)
        return (threshold_v > 0) & (self.batt_voltage_v < threshold_v)

    def _below_capacity(self, mah_param: str) -> np.ndarray:
        p = self.params
        reserve = p.array(mah_param)
        return (reserve > 0) & (p.array("BATT_CAPACITY") - self.monitor_consumed_mah < reserve)

    def _battery_arming_checks(self) -> list[tuple[np.ndarray, str]]:
        """AP_BattMonitor_Backend::arming_checks, per vehicle: (fails (N,), problem)."""
        p = self.params
        low_mah, crt_mah = p.array("BATT_LOW_MAH"), p.array("BATT_CRT_MAH")
        low_v, crt_v = p.array("BATT_LOW_VOLT"), p.array("BATT_CRT_VOLT")
        return [
            (self._below_voltage("BATT_LOW_VOLT"), "low voltage failsafe"),
            (self._below_capacity("BATT_LOW_MAH"), "low capacity failsafe"),
            (self._below_voltage("BATT_CRT_VOLT"), "critical voltage failsafe"),
            (self._below_capacity("BATT_CRT_MAH"), "critical capacity failsafe"),
            ((low_mah > 0) & (low_mah <= crt_mah), "capacity failsafe critical >= low"),
            ((low_v > 0) & (low_v <= crt_v), "voltage failsafe critical >= low"),
        ]

    def battery_prearm_ok(self) -> np.ndarray:
        """(N,) no battery pre-arm check fails (PX4: below its critical level)."""
        if self.flavour == FLAVOUR_PX4:
            return self.px4_battery_levels() < LEVEL_CRITICAL
        if not self._battery_thresholds()[1]:
            return np.ones(self.n, dtype=bool)
        return ~np.any([fails for fails, _ in self._battery_arming_checks()], axis=0)

    def battery_prearm_failures(self, i: int) -> list[str]:
        """Why vehicle i's battery refuses arming, each as "Battery 1 <problem>"."""
        if self.flavour == FLAVOUR_PX4:
            level = int(self.px4_battery_levels()[i])
            return [_PX4_WARNINGS[level][0]] if level >= LEVEL_CRITICAL else []
        return [f"Battery 1 {problem}" for fails, problem in self._battery_arming_checks()
                if fails[i]]
