"""Takeoff as ArduPlane and PX4 fly it: ground roll, climb-out, completion; PX4's
already-high taxi and its takeoff cut short by a mode change."""

from __future__ import annotations

import math

import numpy as np

from mavlink_vocab.modes import FLAVOUR_PX4, Mode

from .outcomes import ACCEPTED, Landed, Outcome, Result, Severity
from .state import NAV_CLIMB, NAV_LEVEL, NAV_ROLL, NAV_SINK, NAV_TAXI, AutopilotState

_FAR_M = 10_000.0  # "straight ahead" point for takeoffs without a distance limit
TAKEOFF_ALT_SLACK_M = 2.0
MIN_TAKEOFF_ALT_M = 10.0
# PX4's fixed-wing takeoff is complete once the altitude exceeds the takeoff altitude; the
# simulated altitude loop approaches its target without overshoot, so allow this much.
PX4TAKEOFF_ALT_SLACK_M = 1.0
TAXI_SPEED_M_S = 8.0  # the real PX4 rolled at 6-9 m/s on the runway after a failed takeoff


class TakeoffMixin(AutopilotState):
    """TAKEOFF mode and MAV_CMD_NAV_TAKEOFF."""

    def _start_takeoff(self, i: int, alt_m: float, dist_m: float) -> None:
        """Begin a takeoff: ground roll if on the ground, else a climb-out from here."""
        pos = self.state.pos_enu_m[i].copy()
        heading = float(self.state.heading_rad[i])
        self.takeoff_start_m[i] = pos
        self.takeoff_alt_m[i] = alt_m
        self.takeoff_dist_m[i] = dist_m
        ahead = min(dist_m, _FAR_M)
        self.center_enu_m[i] = pos + ahead * np.array([math.sin(heading), math.cos(heading)])
        self.radius_override_m[i] = math.nan
        self.loiter_dir[i] = 0.0
        if self.flavour == FLAVOUR_PX4 and alt_m <= float(self.state.alt_m[i]):
            self._px4_takeoff_already_high(i)
            return
        if self.landed[i] == Landed.ON_GROUND:
            self.nav[i] = NAV_ROLL
            self.landed[i] = Landed.TAKEOFF
            self.alt_target_m[i] = 0.0
            # ArduPlane's words (its TAKEOFF mode says how far; an AUTO takeoff has no limit)
            limit = f" for {dist_m:.1f}m" if math.isfinite(dist_m) else ""
            self._event(i, "takeoff", f"Takeoff to {alt_m:.0f}m{limit} heading "
                        f"{math.degrees(heading) % 360:.1f} deg", alt_m=alt_m)
        else:
            self.nav[i] = NAV_CLIMB
            self.alt_target_m[i] = alt_m
            self._event(i, "takeoff", f"Climbing to {alt_m:.0f}m then loitering", alt_m=alt_m)

    def _px4_takeoff_already_high(self, i: int) -> None:
        """PX4 clamps a takeoff altitude below the vehicle to where it is ("Already higher
        than takeoff altitude"): on the runway the plane rolls on without ever climbing (as
        the real one did), in the air the takeoff is complete at once."""
        self._event(i, "takeoff", "Already higher than takeoff altitude", Severity.WARNING)
        self.takeoff_alt_m[i] = float(self.state.alt_m[i])
        if self.landed[i] == Landed.ON_GROUND:
            self.nav[i] = NAV_TAXI
            self.alt_target_m[i] = 0.0
            return
        self._takeoff_complete(i)

    def _fail_takeoff(self, i: int) -> None:
        """PX4: a mode change before the takeoff is complete. The real plane (SIH airframe,
        runway takeoff cut at 20 m by a switch to Hold) lost speed and sank back onto the
        runway at about 4 m/s; here it flies on wings level at minimum speed, sinks at the
        airframe's sink limit and is parked once down. Commands for the new mode are taken
        but not flown until a new takeoff."""
        self.landed[i] = Landed.IN_AIR
        self.nav[i] = NAV_SINK
        self.alt_target_m[i] = 0.0
        self.fs_pending[i] = False
        self.takeoff_alt_request_m[i] = math.nan
        self._event(i, "takeoff_failed", "Takeoff interrupted before it completed: sinking "
                    f"from {self.state.alt_m[i]:.0f}m", Severity.WARNING)

    def _takeoff_alt(self, i: int) -> float:
        request = self.takeoff_alt_request_m[i]
        if not math.isnan(request):
            return float(request)
        alt = self.params.value("TKOFF_ALT", i)
        # PX4's MIS_TAKEOFF_ALT (2.5 m by default) is a multicopter's height: the simulated
        # plane climbs at least MIN_TAKEOFF_ALT_M, as for a low NAV_TAKEOFF.
        return max(alt, MIN_TAKEOFF_ALT_M) if self.flavour == FLAVOUR_PX4 else alt

    def takeoff(self, i: int, alt_rel_m: float = math.nan) -> Outcome:
        """MAV_CMD_NAV_TAKEOFF as PX4 handles it: switch to TAKEOFF (to `alt_rel_m` or
        TKOFF_ALT); the takeoff starts now if armed, else on arming. A plane does not take
        off to a few metres (MAVSDK asks for 2 m by default): below MIN_TAKEOFF_ALT_M it
        climbs to TKOFF_ALT instead. PX4 flavour: an altitude at or below the vehicle's means
        no climb at all (PX4 clamps it to the current altitude; on the runway the real plane
        just rolled on), and the finished takeoff switches to AUTO.LOITER by itself."""
        if not math.isnan(alt_rel_m) and alt_rel_m > 5000.0:
            return Outcome(Result.DENIED, f"takeoff altitude {alt_rel_m:.0f} m out of range")
        already_high = (self.flavour == FLAVOUR_PX4 and not math.isnan(alt_rel_m)
                        and alt_rel_m <= float(self.state.alt_m[i]))
        if not math.isnan(alt_rel_m) and alt_rel_m < MIN_TAKEOFF_ALT_M and not already_high:
            alt_rel_m = math.nan
        if (self.flavour == FLAVOUR_PX4 and not already_high and not math.isnan(alt_rel_m)
                and alt_rel_m < self.params.value("TKOFF_ALT", i)):
            alt_rel_m = math.nan  # PX4: MIS_TAKEOFF_ALT is also the least takeoff altitude
        self.takeoff_alt_request_m[i] = alt_rel_m
        if self.mode[i] == Mode.TAKEOFF:
            self._enter(i, Mode.TAKEOFF, "takeoff command")
        else:
            self.set_mode(i, Mode.TAKEOFF, "takeoff command")
        return ACCEPTED

    def _takeoff_complete(self, i: int) -> None:
        self.landed[i] = Landed.IN_AIR
        self.takeoff_alt_request_m[i] = math.nan
        self._event(i, "takeoff_complete", f"Takeoff complete at {self.state.alt_m[i]:.0f}m")
        if self.mode[i] == Mode.AUTO:
            self.nav[i] = NAV_LEVEL
            self._item_done(i)
        elif self.flavour == FLAVOUR_PX4:
            # PX4's commander switches a finished takeoff to AUTO.LOITER (Hold), which
            # circles the takeoff waypoint (the start of the roll) at the takeoff altitude.
            self.mode[i] = Mode.LOITER
            self._event(i, "mode", "Mode LOITER", statustext=False, mode=int(Mode.LOITER),
                        name="LOITER", reason="takeoff complete")
            self._loiter(i, self.takeoff_start_m[i].copy(), float(self.takeoff_alt_m[i]))
        else:
            self._loiter(i, self.center_enu_m[i].copy(), float(self.takeoff_alt_m[i]))
        if self.fs_pending[i]:
            self.fs_pending[i] = False
            self._failsafe_action(i)
