"""Mode changes, pre-arm checks and arming."""

from __future__ import annotations

import math

import numpy as np

from mavlink_vocab.modes import FLAVOUR_PX4, Mode, custom_mode, mode_name

from ..dynamics import VehicleState
from .outcomes import ACCEPTED, Landed, Outcome, Result, Severity
from .state import NAV_LEVEL, NAV_ROLL, NAV_SINK, AutopilotState

# ArduPlane takes no mode change and no arming until its initialisation is done (it then
# enters its initial mode itself); a client retries.
INITIALISING_REFUSAL = Outcome(Result.TEMPORARILY_REJECTED, "still initialising")


class ModesMixin(AutopilotState):
    """Entering a mode sets up its navigation; arming and disarming."""

    # --- modes ----------------------------------------------------------------------------

    def _enter(self, i: int, mode: Mode, reason: str) -> None:
        """Switch vehicle i to `mode` (already validated) and set up its navigation."""
        changed = self.mode[i] != mode
        self.mode[i] = mode
        if changed:
            self._event(i, "mode", f"Mode {mode.name}", statustext=False,
                        mode=int(mode), name=mode.name, reason=reason)
        self.hold_s[i] = math.nan
        if self._on_ground(i):
            self._enter_on_ground(i, mode)
            return
        if self.nav[i] == NAV_SINK and mode != Mode.TAKEOFF:
            return  # a failed PX4 takeoff: still sinking, whatever the mode
        if self.flavour == FLAVOUR_PX4 and self.landed[i] == Landed.TAKEOFF and changed:
            self._fail_takeoff(i)
            return
        if self.landed[i] == Landed.TAKEOFF:
            self.landed[i] = Landed.IN_AIR  # a mode change ends the takeoff climb
            self.fs_pending[i] = False
        alt_now = float(self.state.alt_m[i])
        if mode == Mode.MANUAL:
            self.nav[i] = NAV_LEVEL
            self.alt_target_m[i] = alt_now
        elif mode in (Mode.CIRCLE, Mode.LOITER, Mode.GUIDED):
            self._loiter_here(i)
        elif mode == Mode.RTL:
            self._rtl(i)
        elif mode == Mode.TAKEOFF:
            alt = self._takeoff_alt(i)
            if alt_now >= alt and self.flavour != FLAVOUR_PX4:
                self._event(i, "takeoff", "Above TKOFF alt - loitering")
                self._loiter_here(i)
            else:
                self._start_takeoff(i, alt, self.params.value("TKOFF_DIST", i))
        elif mode == Mode.AUTO:
            self._resume_mission(i)

    def _enter_on_ground(self, i: int, mode: Mode) -> None:
        self._park(i)
        if not self.armed[i]:
            return
        if mode == Mode.TAKEOFF:
            self._start_takeoff(i, self._takeoff_alt(i), self.params.value("TKOFF_DIST", i))
        elif mode == Mode.AUTO:
            self._resume_mission(i)

    def set_mode(self, i: int, mode: Mode, reason: str = "GCS") -> Outcome:
        if self.initialising[i]:
            return INITIALISING_REFUSAL
        if mode == Mode.AUTO and not self._has_mission(i):
            return Outcome(Result.FAILED, "AUTO: mission is empty")
        if mode != Mode.TAKEOFF:
            self.takeoff_alt_request_m[i] = math.nan
        if self.flavour == FLAVOUR_PX4:
            self._battery_takeover(i)  # PX4: a mode change takes over from a failsafe
        if self.mode[i] == mode:
            return ACCEPTED
        if self.flavour == FLAVOUR_PX4 and custom_mode(mode, FLAVOUR_PX4) == custom_mode(
                int(self.mode[i]), FLAVOUR_PX4):
            # One PX4 mode (Hold is GUIDED, LOITER and CIRCLE here): asking for the mode it
            # is in keeps its setpoint, as the recorded PX4 kept each reposition's target
            # through the companion's repeated Hold commands.
            return ACCEPTED
        self._enter(i, mode, reason)
        return ACCEPTED

    # --- arming ---------------------------------------------------------------------------

    def arm(self, i: int, force: bool = False) -> Outcome:
        if self.armed[i]:
            return ACCEPTED
        if self.initialising[i]:
            return INITIALISING_REFUSAL
        problems = self.prearm_failures(i)
        if problems and not force:
            return Outcome(Result.FAILED, "PreArm: " + problems[0])
        self.armed[i] = True
        # ArduPilot sets home to where the vehicle arms.
        self.home_enu_m[i] = self.state.pos_enu_m[i]
        self._write_home_item(i)
        self._event(i, "armed", "Throttle armed", armed=True)
        self._enter(i, Mode(int(self.mode[i])), "arming")
        return ACCEPTED

    def disarm(self, i: int, force: bool = False) -> Outcome:
        if not self.armed[i]:
            return ACCEPTED
        flying = self.landed[i] != Landed.ON_GROUND and self.nav[i] != NAV_ROLL
        if flying and not force:
            return Outcome(Result.FAILED, "Disarm: vehicle is flying (force with 21196)")
        self.armed[i] = False
        self.fs_active[i] = False
        self.fs_pending[i] = False
        self._battery_takeover(i)
        if self.landed[i] != Landed.ON_GROUND:
            if flying:
                self._event(i, "crash", "Disarmed in flight: vehicle down", Severity.CRITICAL)
            self._ground_vehicle(i)
        self._park(i)
        self._event(i, "disarmed", "Throttle disarmed", armed=False)
        return ACCEPTED

    def _ground_vehicle(self, i: int) -> None:
        idx = np.array([i])
        ground = VehicleState(
            pos_enu_m=self.state.pos_enu_m[idx], alt_m=np.zeros(1),
            heading_rad=self.state.heading_rad[idx], airspeed_m_s=np.zeros(1),
            bank_rad=np.zeros(1), climb_m_s=np.zeros(1))
        self.state = self.state.with_updates(idx, ground)

    def mode_names(self) -> list[str]:
        return [mode_name(m) for m in self.mode]
