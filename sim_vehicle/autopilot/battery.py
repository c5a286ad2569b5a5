"""The battery monitor, as ArduPlane's (AP_BattMonitor): the pack's current integrated into
mAh and Wh used, the remaining percentage against BATT_CAPACITY, and the low and critical
battery failsafes with their actions. The pack itself is `sim_vehicle.battery`.

ArduPilot flavour, as AP_BattMonitor::check_failsafe and Plane::handle_battery_failsafe:
only while armed; a level is reached when the voltage has stayed below BATT_LOW_VOLT
(BATT_CRT_VOLT) for BATT_LOW_TIMER seconds, or at once when less than BATT_LOW_MAH
(BATT_CRT_MAH) remains of BATT_CAPACITY (a threshold of 0 is off); critical outranks low
and a level once reached stays. Each new level says "Battery 1 is low|critical <V>V used
<mAh> mAh" (WARNING) and runs BATT_FS_LOW_ACT (BATT_FS_CRT_ACT): 0 nothing more, 1 RTL,
2 Land, which with no landing sequence in the mission is RTL too. The PX4 flavour reports
its battery but has no battery failsafe here (COM_LOW_BAT_ACT is not simulated).
"""

from __future__ import annotations

import math

import numpy as np

from mavlink_vocab.modes import FLAVOUR_PX4, Mode

from .. import battery
from .outcomes import Severity
from .state import NAV_PARKED, AutopilotState

LEVEL_NONE, LEVEL_LOW, LEVEL_CRITICAL = 0, 1, 2
_LEVEL_NAMES = {LEVEL_LOW: "low", LEVEL_CRITICAL: "critical"}
# BATT_FS_*_ACT values the simulator flies: 1 RTL, 2 Land (RTL without a landing sequence).
_RTL_ACTIONS = (1, 2)


class BatteryMixin(AutopilotState):
    """The pack drawn by the flight each step, and the battery failsafe."""

    def _step_battery(self, dt_s: float) -> None:
        p = self.params
        st = self.state
        flying = self.armed & (self.nav != NAV_PARKED)
        power_w = np.where(flying, battery.flight_power_w(st.airspeed_m_s, st.climb_m_s), 0.0)
        capacity_mah = p.array("SIM_BATT_CAP_AH") * 1000.0
        soc = 1.0 - self.batt_consumed_mah / np.maximum(capacity_mah, 1e-9)
        rest_v = battery.resting_voltage_v(soc, p.array("SIM_BATT_VOLTAGE"))
        current_a, voltage_v = battery.draw(power_w, rest_v, p.array("SIM_BATT_RES_OHM"))
        self.batt_current_a = current_a
        self.batt_voltage_v = voltage_v
        self.batt_consumed_mah = self.batt_consumed_mah + current_a * dt_s / 3.6
        self.batt_energy_wh = self.batt_energy_wh + voltage_v * current_a * dt_s / 3600.0

    def battery_remaining_pct(self, i: int) -> int:
        """Whole percent of BATT_CAPACITY vehicle i has left, rounded down as ArduPilot
        does; -1 when no capacity is set."""
        capacity = self.params.value("BATT_CAPACITY", i)
        if capacity <= 0:
            return -1
        left = math.floor(100.0 * (capacity - self.batt_consumed_mah[i]) / capacity)
        return min(max(left, 0), 100)

    def _check_battery_failsafe(self) -> None:
        if self.flavour == FLAVOUR_PX4 or not self.armed.any():
            return
        low = self._battery_below("BATT_LOW_VOLT", "BATT_LOW_MAH", self.batt_low_since_s)
        critical = self._battery_below("BATT_CRT_VOLT", "BATT_CRT_MAH", self.batt_crt_since_s)
        level = np.where(critical, LEVEL_CRITICAL, np.where(low, LEVEL_LOW, LEVEL_NONE))
        level = np.where(self.armed, level, LEVEL_NONE)
        for i in np.flatnonzero(level > self.batt_failsafe):
            self.batt_failsafe[i] = level[i]
            name = _LEVEL_NAMES[int(level[i])]
            voltage, used = float(self.batt_voltage_v[i]), float(self.batt_consumed_mah[i])
            self._event(i, "battery_failsafe",
                        f"Battery 1 is {name} {voltage:.2f}V used {used:.0f} mAh",
                        Severity.WARNING, level=name, voltage_v=voltage, consumed_mah=used)
            act = "BATT_FS_CRT_ACT" if level[i] == LEVEL_CRITICAL else "BATT_FS_LOW_ACT"
            if int(self.params.value(act, i)) in _RTL_ACTIONS and self.mode[i] != Mode.RTL:
                self._enter(i, Mode.RTL, "battery failsafe")

    def _battery_below(self, volt_param: str, mah_param: str, since_s: np.ndarray
                       ) -> np.ndarray:
        """(N,) this level is reached: the voltage below `volt_param` for BATT_LOW_TIMER
        seconds (`since_s` keeps when it went below, NaN while above), or less than
        `mah_param` left of BATT_CAPACITY."""
        p = self.params
        threshold_v = p.array(volt_param)
        under = (threshold_v > 0) & (self.batt_voltage_v < threshold_v)
        since_s[~under] = np.nan
        since_s[under & np.isnan(since_s)] = self.t_s
        by_voltage = under & (self.t_s - since_s > p.array("BATT_LOW_TIMER"))
        capacity, reserve = p.array("BATT_CAPACITY"), p.array(mah_param)
        by_capacity = (capacity > 0) & (reserve > 0) & (
            capacity - self.batt_consumed_mah < reserve)
        return by_voltage | by_capacity
