"""The step: failsafe and fence checks, discrete navigation events (rotation, takeoff
done, waypoint reached, on the circle), one batched guidance command, dynamics."""

from __future__ import annotations

import math

import numpy as np

from mavlink_vocab.modes import FLAVOUR_PX4, Mode, mode_name

from .. import dynamics, guidance
from ..dynamics import VehicleCommand, VehicleState
from .outcomes import Severity
from .state import (
    NAV_CLIMB,
    NAV_LOITER,
    NAV_PARKED,
    NAV_ROLL,
    NAV_SINK,
    NAV_TAXI,
    NAV_TRACK,
    AutopilotState,
)
from .takeoff import PX4TAKEOFF_ALT_SLACK_M, TAKEOFF_ALT_SLACK_M, TAXI_SPEED_M_S

_ARRIVE_SLACK_M = 10.0


class NavigationMixin(AutopilotState):
    """Advance every vehicle by one step."""

    def step(self, dt_s: float, wall_s: float = math.inf) -> None:
        """Advance every vehicle by dt_s simulated seconds."""
        self._check_failsafe(wall_s)
        self._check_fence()
        self._advance_navigation()
        command = self._command()
        self.bank_command_rad = command.bank_rad
        prev = self.state
        new = dynamics.step(prev, command, dt_s, self.airframe)
        self.prev_state = prev
        self.state = self._hold_on_ground(prev, new, dt_s)
        self.t_s += dt_s
        self.last_dt_s = dt_s
        self._step_battery(dt_s)
        self._check_battery_failsafe()
        self._step_stats(dt_s)
        fixed_now = ~self.ekf_origin_set & self.gps_fixed
        if fixed_now.any():
            # The EKF origin: where home is when the GPS fix comes; it never moves after.
            self.ekf_origin_set |= fixed_now
            self.ekf_origin_enu_m[fixed_now] = self.home_enu_m[fixed_now]
            self.ekf_origin_alt_amsl_m[fixed_now] = self.home_alt_amsl_m[fixed_now]
            lat, lon = self.geo.to_lat_lon_deg(self.ekf_origin_enu_m)
            self.ekf_origin_lat_lon_deg[0][fixed_now] = lat[fixed_now]
            self.ekf_origin_lat_lon_deg[1][fixed_now] = lon[fixed_now]
        age = self.boot_age_s
        # The first home of each boot, told as any later one is.
        for i in np.flatnonzero((age - dt_s < self.ekf_position_s)
                                & (self.ekf_position_s <= age)):
            self._event(i, "home", "Home set", statustext=False)

    def _advance_navigation(self) -> None:
        st = self.state
        nav = self.nav
        rolling = nav == NAV_ROLL
        if rolling.any():
            rotate = self._base_airframe.airspeed_min_m_s
            for i in np.flatnonzero(rolling & (st.airspeed_m_s >= rotate)):
                self.nav[i] = NAV_CLIMB
                self.alt_target_m[i] = self.takeoff_alt_m[i]
        climbing = nav == NAV_CLIMB
        if climbing.any():
            if self.flavour == FLAVOUR_PX4:  # PX4: altitude only
                done = climbing & (st.alt_m >= self.takeoff_alt_m - PX4TAKEOFF_ALT_SLACK_M)
            else:
                dist = np.hypot(*(st.pos_enu_m - self.takeoff_start_m).T)
                done = climbing & ((st.alt_m >= self.takeoff_alt_m - TAKEOFF_ALT_SLACK_M)
                                   | (dist >= self.takeoff_dist_m))
            for i in np.flatnonzero(done):
                self._takeoff_complete(i)
        sinking = self.nav == NAV_SINK
        if sinking.any():
            for i in np.flatnonzero(sinking & (st.alt_m <= 0.0)):
                self._park(i)
                self._event(i, "takeoff_failed", "Takeoff failed: back on the ground",
                            Severity.WARNING)
        tracking = self.nav == NAV_TRACK
        if tracking.any():
            radius = np.where(np.isnan(self.accept_radius_m), self.params.array("WP_RADIUS"),
                              self.accept_radius_m)
            reached = tracking & guidance.waypoint_reached(
                st.pos_enu_m, self.origin_enu_m, self.target_enu_m, radius)
            for i in np.flatnonzero(reached):
                self._reached(i)
        holding = (self.nav == NAV_LOITER) & ~np.isnan(self.hold_s)
        if holding.any():
            self._advance_holds(holding)
        arriving = self.arrival_pending & (self.nav == NAV_LOITER)
        if arriving.any():
            on_circle = arriving & self._on_circle()
            for i in np.flatnonzero(on_circle):
                self.arrival_pending[i] = False
                # ArduPlane: "starting a loiter in GUIDED means we just reached the target
                # point", said with MISSION_ITEM_REACHED 0 (after every reposition, as
                # recorded); PX4 says nothing outside a mission.
                guided = self.mode[i] == Mode.GUIDED and self.flavour != FLAVOUR_PX4
                self._event(i, "reached", "Reached target, loitering", statustext=False,
                            mode=mode_name(self.mode[i]),
                            **({"mission_item_reached": 0} if guided else {}))

    def _on_circle(self) -> np.ndarray:
        r = self.loiter_radius_m()
        dist = np.hypot(*(self.state.pos_enu_m - self.center_enu_m).T)
        return dist <= r + np.maximum(_ARRIVE_SLACK_M, 0.1 * r)

    def _advance_holds(self, holding: np.ndarray) -> None:
        st = self.state
        arrived = holding & np.isnan(self.hold_start_s) & self._on_circle()
        self.hold_start_s[arrived] = self.t_s
        alt_ok = ~self.hold_needs_alt | (np.abs(st.alt_m - self.alt_target_m) < 2.0)
        done = (holding & ~np.isnan(self.hold_start_s)
                & (self.t_s - self.hold_start_s >= self.hold_s) & alt_ok)
        for i in np.flatnonzero(done):
            self.hold_s[i] = math.nan
            if self.mode[i] == Mode.AUTO:
                self._item_done(i)

    def _reached(self, i: int) -> None:
        """A tracked line ended: an AUTO waypoint, or the last target of another mode."""
        if self.mode[i] == Mode.AUTO:
            self._item_done(i)
            return
        self._loiter(i, self.target_enu_m[i].copy(), float(self.alt_target_m[i]))

    def nav_controller_errors(
        self, targets: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(N,) what ArduPlane's NAV_CONTROLLER_OUTPUT reports of the navigation: distance
        (m) and bearing (deg, -180..180) to the position target, the cross-track error (m:
        right of the line origin -> target while tracking, outside the circle while
        loitering, else 0) and the altitude error (m, target - current). `targets`: what
        `position_targets` gives now, if the caller has it already."""
        st = self.state
        target, target_alt = self.position_targets() if targets is None else targets
        d = target - st.pos_enu_m
        dist = np.hypot(d[:, 0], d[:, 1])
        bearing = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
        line = self.target_enu_m - self.origin_enu_m
        length = np.maximum(np.hypot(line[:, 0], line[:, 1]), 1e-9)
        off = st.pos_enu_m - self.origin_enu_m
        right_of_line = (off[:, 0] * line[:, 1] - off[:, 1] * line[:, 0]) / length
        from_centre = np.hypot(*(st.pos_enu_m - self.center_enu_m).T)
        xtrack = np.where(self.nav == NAV_TRACK, right_of_line,
                          np.where(self.nav == NAV_LOITER,
                                   from_centre - self.loiter_radius_m(), 0.0))
        return dist, bearing, xtrack, target_alt - st.alt_m

    def _command(self) -> VehicleCommand:
        st = self.state
        af = self.airframe
        nav = self.nav
        lvl_alt = self.params.array("TKOFF_LVL_ALT")
        tracking = nav == NAV_TRACK
        circling = (nav == NAV_LOITER) | ((nav == NAV_CLIMB) & (st.alt_m >= lvl_alt))
        bank = np.zeros(self.n)
        if tracking.any():
            accel = guidance.waypoint_accel(st, self.origin_enu_m, self.target_enu_m,
                                            self.guidance, af)
            bank = np.where(tracking, guidance.bank_from_accel(accel, af), bank)
        if circling.any():
            accel = guidance.loiter_accel(st, self.center_enu_m, self.loiter_radius_m(),
                                          self._loiter_direction(), self.guidance, af)
            bank = np.where(circling, guidance.bank_from_accel(accel, af), bank)
        limit = self._roll_limit_rad()
        bank = np.clip(bank, -limit, limit)
        alt = np.where(nav == NAV_PARKED, 0.0, self.alt_target_m)
        airspeed = self.airspeed_target_m_s()
        sinking = nav == NAV_SINK
        if sinking.any():  # no lift left: the slowest speed, the steepest sink
            airspeed = np.where(sinking, af.airspeed_min_m_s, airspeed)
            alt = np.where(sinking, -1000.0, alt)
        return VehicleCommand(bank_rad=bank, airspeed_m_s=airspeed, alt_m=alt)

    def _hold_on_ground(self, prev: VehicleState, new: VehicleState,
                        dt_s: float) -> VehicleState:
        """Parked vehicles do not move; a ground roll runs on the runway, not in the wind; a
        taxiing vehicle rolls at TAXI_SPEED_M_S; a sinking one stops at the ground."""
        nav = self.nav
        parked = nav == NAV_PARKED
        rolling = nav == NAV_ROLL
        taxiing = nav == NAV_TAXI
        sinking = nav == NAV_SINK
        if not (parked.any() or rolling.any() or taxiing.any() or sinking.any()):
            return new
        ground = parked | rolling | taxiing
        wind = np.asarray(self.airframe.wind_enu_m_s) * dt_s
        pos = np.where(parked[:, None], prev.pos_enu_m,
                       new.pos_enu_m - np.where(rolling[:, None], wind, 0.0))
        airspeed = np.where(parked, 0.0, new.airspeed_m_s)
        if taxiing.any():
            step = TAXI_SPEED_M_S * dt_s * np.stack(
                [np.sin(prev.heading_rad), np.cos(prev.heading_rad)], axis=-1)
            pos = np.where(taxiing[:, None], prev.pos_enu_m + step, pos)
            airspeed = np.where(taxiing, TAXI_SPEED_M_S, airspeed)
        alt = np.where(ground, 0.0, new.alt_m)
        climb = np.where(ground, 0.0, new.climb_m_s)
        if sinking.any():
            down = sinking & (alt <= 0.0)
            alt = np.where(down, 0.0, alt)
            climb = np.where(down, 0.0, climb)
        return VehicleState(
            pos_enu_m=pos,
            alt_m=alt,
            heading_rad=np.where(ground, prev.heading_rad, new.heading_rad),
            airspeed_m_s=airspeed,
            bank_rad=np.where(ground, 0.0, new.bank_rad),
            climb_m_s=climb,
        )

