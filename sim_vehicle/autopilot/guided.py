"""Commands that move a flying vehicle: reposition, guided goto, altitude, speed, home."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mavlink_vocab.modes import FLAVOUR_PX4, Mode

from .outcomes import ACCEPTED, Landed, Outcome, Result
from .state import NAV_SINK, AutopilotState

# The envelope commands must stay in (DENIED beyond): a plausible airfield for home, a
# plane's ceiling for targets, the simulated world's size for positions.
MIN_ALT_AMSL_M, MAX_ALT_AMSL_M = -500.0, 10_000.0
MAX_ALT_REL_M = 10_000.0
MAX_RANGE_M = 1_000_000.0
MAX_LOITER_RADIUS_M = 32_767.0  # ArduPlane's WP_LOITER_RAD limit


class GuidedMixin(AutopilotState):
    """GUIDED targets and the other in-flight commands."""

    def _check_target(self, i: int, pos_enu_m: np.ndarray, alt_rel_m: float) -> Outcome | None:
        pos = np.asarray(pos_enu_m, dtype=np.float64)
        if pos.shape != (2,) or not np.all(np.isfinite(pos)):
            return Outcome(Result.DENIED, "target position is not finite")
        if not math.isnan(alt_rel_m) and alt_rel_m < 0:
            return Outcome(Result.DENIED, f"target altitude {alt_rel_m:.0f} m is below home")
        if not math.isnan(alt_rel_m) and alt_rel_m > MAX_ALT_REL_M:
            return Outcome(Result.DENIED, f"target altitude {alt_rel_m:g} m above home is "
                           f"beyond {MAX_ALT_REL_M:g} m")
        if np.max(np.abs(pos)) > MAX_RANGE_M:
            return Outcome(Result.DENIED, f"target is over {MAX_RANGE_M / 1000:g} km away")
        if not self.inside_fence(pos, i):
            return Outcome(Result.DENIED, "target is outside the fence")
        return None

    def reposition(self, i: int, pos_enu_m: np.ndarray, alt_rel_m: float = math.nan,
                   radius_m: float = math.nan, ccw: bool = False,
                   change_mode: bool = False) -> Outcome:
        """MAV_CMD_DO_REPOSITION: fly to a point and loiter there (GUIDED)."""
        problem = self._check_target(i, pos_enu_m, alt_rel_m)
        if problem:
            return problem
        if self.flavour == FLAVOUR_PX4:
            in_hold = self.mode[i] in (Mode.LOITER, Mode.GUIDED, Mode.CIRCLE)
            if not (change_mode or in_hold):
                return Outcome(Result.DENIED, "reposition needs the CHANGE_MODE flag")
        elif not (change_mode or self.mode[i] == Mode.GUIDED):
            return Outcome(Result.FAILED,
                           "reposition outside GUIDED needs the CHANGE_MODE flag (param2=1)")
        if not math.isnan(radius_m) and radius_m > MAX_LOITER_RADIUS_M:
            return Outcome(Result.DENIED, f"loiter radius {radius_m:g} m beyond "
                           f"{MAX_LOITER_RADIUS_M:g} m")
        radius = radius_m if (not math.isnan(radius_m) and radius_m > 0) else math.nan
        self._goto(i, np.asarray(pos_enu_m, dtype=np.float64), alt_rel_m, radius, ccw)
        return ACCEPTED

    def guided_goto(self, i: int, pos_enu_m: np.ndarray,
                    alt_rel_m: float = math.nan) -> Outcome:
        """MISSION_ITEM_INT with current=2: ArduPilot's guided goto, GUIDED mode only."""
        problem = self._check_target(i, pos_enu_m, alt_rel_m)
        if problem:
            return problem
        if self.mode[i] != Mode.GUIDED:
            return Outcome(Result.FAILED, "guided goto needs GUIDED mode")
        self._goto(i, np.asarray(pos_enu_m, dtype=np.float64), alt_rel_m, math.nan, False)
        return ACCEPTED

    def _goto(self, i: int, pos: np.ndarray, alt_rel_m: float, radius_m: float,
              ccw: bool) -> None:
        if self.mode[i] != Mode.GUIDED:
            self.set_mode(i, Mode.GUIDED)
        alt = float(self.alt_target_m[i]) if math.isnan(alt_rel_m) else alt_rel_m
        direction = -1.0 if ccw else 0.0
        if self._on_ground(i) or self.nav[i] == NAV_SINK:
            self.center_enu_m[i] = pos
            self.radius_override_m[i] = radius_m
            self.loiter_dir[i] = direction
            return
        if self.landed[i] == Landed.TAKEOFF:
            self.landed[i] = Landed.IN_AIR
        self._loiter(i, pos, alt, radius_m, direction)
        self.arrival_pending[i] = True

    def change_altitude(self, i: int, alt_rel_m: float) -> Outcome:
        """New target altitude above home for the current navigation (GUIDED and the like);
        what SET_POSITION_TARGET_GLOBAL_INT and DO_CHANGE_ALTITUDE do on ArduPlane."""
        if not (math.isfinite(alt_rel_m) and 0 <= alt_rel_m <= MAX_ALT_REL_M):
            return Outcome(Result.DENIED, f"altitude {alt_rel_m:g} m above home is invalid "
                           f"(0 to {MAX_ALT_REL_M:g} m)")
        if self._on_ground(i) or self.nav[i] == NAV_SINK:
            return Outcome(Result.FAILED, "altitude change needs a flying vehicle")
        self.alt_target_m[i] = alt_rel_m
        return ACCEPTED

    def change_speed(self, i: int, airspeed_m_s: float) -> Outcome:
        """DO_CHANGE_SPEED: as ArduPlane, only within [AIRSPEED_MIN, AIRSPEED_MAX] (and
        within what the simulated airframe flies)."""
        af = self._base_airframe
        if airspeed_m_s == -1 or airspeed_m_s == -2:
            self.airspeed_override_m_s[i] = math.nan  # -1: no change / -2: back to cruise
            return ACCEPTED
        lo = max(af.airspeed_min_m_s, self.params.value("AIRSPEED_MIN", i))
        hi = min(af.airspeed_max_m_s, self.params.value("AIRSPEED_MAX", i))
        if self.flavour == FLAVOUR_PX4:
            # PX4 takes a speed change in any auto mode (Hold too) and limits the setpoint
            # to FW_AIRSPD_MIN..FW_AIRSPD_MAX instead of refusing it.
            if not math.isfinite(airspeed_m_s) or airspeed_m_s <= 0:
                return Outcome(Result.DENIED, f"airspeed {airspeed_m_s:g} m/s invalid")
            if self.mode[i] not in (Mode.GUIDED, Mode.AUTO, Mode.LOITER, Mode.RTL,
                                    Mode.TAKEOFF):
                return Outcome(Result.FAILED, "speed change only in auto modes")
            self.airspeed_override_m_s[i] = min(max(airspeed_m_s, lo), max(lo, hi))
            return ACCEPTED
        if not (math.isfinite(airspeed_m_s) and lo <= airspeed_m_s <= hi):
            return Outcome(Result.DENIED, f"airspeed {airspeed_m_s:g} m/s outside "
                           f"[{lo:g}, {hi:g}] (AIRSPEED_MIN/AIRSPEED_MAX)")
        if self.mode[i] not in (Mode.GUIDED, Mode.AUTO):
            return Outcome(Result.FAILED, "speed change only in GUIDED or AUTO")
        self.airspeed_override_m_s[i] = airspeed_m_s
        # ArduPlane says so at every accepted change, even to the same speed (as recorded).
        self._event(i, "speed", f"Set airspeed {int(airspeed_m_s)} m/s",
                    airspeed_m_s=float(airspeed_m_s))
        return ACCEPTED

    def set_home(self, i: int, pos_enu_m: np.ndarray | None = None,
                 alt_amsl_m: float | None = None) -> Outcome:
        """MAV_CMD_DO_SET_HOME: here (None) or a given point."""
        if pos_enu_m is None:
            pos = self.state.pos_enu_m[i].copy()
            alt_amsl = self.home_alt_amsl_m[i] + float(self.state.alt_m[i])
        else:
            pos = np.asarray(pos_enu_m, dtype=np.float64)
            if pos.shape != (2,) or not np.all(np.isfinite(pos)):
                return Outcome(Result.DENIED, "home position is not finite")
            alt_amsl = float(alt_amsl_m if alt_amsl_m is not None else self.home_alt_amsl_m[i])
            if np.max(np.abs(pos)) > MAX_RANGE_M:
                return Outcome(Result.DENIED, f"home is over {MAX_RANGE_M / 1000:g} km away")
        if not MIN_ALT_AMSL_M <= alt_amsl <= MAX_ALT_AMSL_M:
            # An absurd home would put every altitude the vehicle reports out of range.
            return Outcome(Result.DENIED, f"home altitude {alt_amsl:g} m AMSL outside "
                           f"[{MIN_ALT_AMSL_M:g}, {MAX_ALT_AMSL_M:g}] m")
        # Altitudes stay "above home": shift them with the home altitude.
        shift = alt_amsl - self.home_alt_amsl_m[i]
        if shift:
            idx = np.array([i])
            moved = replace(self.state.select(idx), alt_m=self.state.alt_m[idx] - shift)
            self.state = self.state.with_updates(idx, moved)
            self.alt_target_m[i] -= shift
        self.home_enu_m[i] = pos
        self.home_alt_amsl_m[i] = alt_amsl
        self._write_home_item(i)
        if self.mode[i] == Mode.RTL and not self._on_ground(i):
            self._rtl(i)
        self._event(i, "home", "Home set", statustext=False)
        return ACCEPTED
