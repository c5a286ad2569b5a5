"""Flight statistics, as ArduPilot's AP_Stats keeps them: seconds flying (is_flying, looked
at once a second, as AP_Stats::update runs at 1 Hz) and seconds since boot, saved to
STAT_FLTTIME and STAT_RUNTIME every 31 s of vehicle time (the recorded ArduPlane saved at
30.5, 61.5, 92.5 s ...). ArduPilot tells every link of each save with an unsolicited
PARAM_VALUE; the `stats` event is what the adapter sends them on."""

from __future__ import annotations

import math

import numpy as np

from .state import AutopilotState

STATS_FIRST_SAVE_S = 30.0
STATS_SAVE_PERIOD_S = 31.0


class StatsMixin(AutopilotState):
    """STAT_FLTTIME and STAT_RUNTIME, counted each step and saved every 31 s."""

    def _step_stats(self, dt_s: float) -> None:
        before_s = self.t_s - dt_s
        # AP_Stats::update runs at 1 Hz: each second counts as flying if it ends flying.
        seconds = math.floor(self.t_s) - math.floor(before_s)
        if seconds and self.armed.any():  # (flying needs armed)
            np.add(self.stat_flying_s, float(seconds), out=self.stat_flying_s,
                   where=self.flying())
        saves_before = _saves_by(before_s)
        if _saves_by(self.t_s) == saves_before:
            return
        for i in range(self.n):
            flight_s, run_s = math.floor(self.stat_flying_s[i]), math.floor(self.t_s)
            self.params.keep(i, "STAT_FLTTIME", flight_s)
            self.params.keep(i, "STAT_RUNTIME", run_s)
            self._event(i, "stats", f"Flight statistics: {flight_s} s flying, {run_s} s on",
                        statustext=False, flight_s=flight_s, run_s=run_s)


def _saves_by(t_s: float) -> int:
    """How many saves are due by vehicle time t_s."""
    if t_s < STATS_FIRST_SAVE_S:
        return 0
    return 1 + math.floor((t_s - STATS_FIRST_SAVE_S) / STATS_SAVE_PERIOD_S)
