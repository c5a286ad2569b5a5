"""Flight statistics, as ArduPilot's AP_Stats keeps them: seconds flying (is_flying, looked
at once a second, as AP_Stats::update runs at 1 Hz) and seconds running, saved to
STAT_FLTTIME and STAT_RUNTIME every 31 s of the vehicle's boot clock (the recorded ArduPlane
saved at 30.5, 61.5, 92.5 s ...). Both are totals kept in storage, so they go on from
where they were across a reboot, and count no time the autopilot was down. ArduPilot tells
every link of each save with an unsolicited PARAM_VALUE; the `stats` event is what the
adapter sends them on."""

from __future__ import annotations

import math

import numpy as np

from .state import AutopilotState

STATS_FIRST_SAVE_S = 30.0
STATS_SAVE_PERIOD_S = 31.0


class StatsMixin(AutopilotState):
    """STAT_FLTTIME and STAT_RUNTIME, counted each step and saved every 31 s."""

    def _step_stats(self, dt_s: float) -> None:
        age = self.boot_age_s
        before = age - dt_s
        up = age >= 0.0
        # AP_Stats::update runs at 1 Hz: each second counts as flying if it ends flying.
        seconds = np.floor(age) - np.floor(before)
        ticked = seconds > 0
        if ticked.any() and self.armed.any():  # (flying needs armed)
            np.add(self.stat_flying_s, seconds, out=self.stat_flying_s,
                   where=self.flying() & ticked)
        np.add(self.stat_run_s, dt_s, out=self.stat_run_s, where=up)
        for i in np.flatnonzero(up & (_saves_by(age) != _saves_by(before))):
            flight_s, run_s = math.floor(self.stat_flying_s[i]), math.floor(self.stat_run_s[i])
            self.params.keep(i, "STAT_FLTTIME", flight_s)
            self.params.keep(i, "STAT_RUNTIME", run_s)
            self._event(i, "stats", f"Flight statistics: {flight_s} s flying, {run_s} s on",
                        statustext=False, flight_s=flight_s, run_s=run_s)


def _saves_by(age_s: np.ndarray) -> np.ndarray:
    """(N,) how many saves are due by each vehicle's boot clock."""
    return np.where(age_s < STATS_FIRST_SAVE_S, 0,
                    1 + np.floor((age_s - STATS_FIRST_SAVE_S) / STATS_SAVE_PERIOD_S))
