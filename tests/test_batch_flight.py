"""The batch's fused flight pass flies a vehicle exactly as sim-vehicle's guidance and
dynamics functions do, one after the other (what sim-vehicle and the companion run)."""

from __future__ import annotations

import numpy as np
import pytest

from cap_companion.batch.flight import Flight
from cap_companion.core.mobility import heading_deg_of
from sim_vehicle import dynamics, guidance


@pytest.mark.parametrize("loiter", [True, False])
@pytest.mark.parametrize("wind", [(0.0, 0.0), (4.0, -3.0)])
def test_the_fused_flight_step_equals_guidance_bank_dynamics_and_course(loiter, wind):
    rng = np.random.default_rng(7)
    n = 400
    airframe = dynamics.AirframeParams(wind_enu_m_s=wind)
    params = guidance.GuidanceParams()
    state = dynamics.initial_state(rng.uniform(0, 6000, (n, 2)), rng.uniform(0, 6.3, n),
                                   rng.uniform(15, 40, n), rng.uniform(50, 150, n))
    target = rng.uniform(0, 6000, (n, 2))
    target[:5] = state.pos_enu_m[:5]  # on top of the waypoint: the degenerate branches
    origin = rng.uniform(0, 6000, (n, 2))
    airspeed_cmd, alt_cmd = rng.uniform(10, 50, n), rng.uniform(0, 200, n)
    flight = Flight(airframe, params, loiter, 60.0, 0.5)
    fused = dynamics.VehicleState(*(np.array(getattr(state, f)) for f in dynamics._FIELDS))
    vel, speed = fused.ground_motion(airframe)
    course = np.empty(n)
    separate = state
    for _ in range(50):  # long enough to reach and circle some waypoints
        sep_vel = separate.ground_velocity_m_s(airframe)
        accel = (guidance.loiter_accel(separate, target, 60.0, 1.0, params, airframe, sep_vel)
                 if loiter else
                 guidance.waypoint_accel(separate, origin, target, params, airframe, sep_vel))
        command = dynamics.VehicleCommand(guidance.bank_from_accel(accel, airframe),
                                          airspeed_cmd, alt_cmd)
        separate = dynamics.step(separate, command, 0.5, airframe)
        flight.step(fused, target, origin, airspeed_cmd, alt_cmd, vel, speed, course)
        for f in dynamics._FIELDS:
            np.testing.assert_array_equal(getattr(fused, f), getattr(separate, f), err_msg=f)
        sep_vel, sep_speed = separate.ground_motion(airframe)
        np.testing.assert_array_equal(vel, sep_vel)
        np.testing.assert_array_equal(speed, sep_speed)
        np.testing.assert_array_equal(course, heading_deg_of(sep_vel))
    # The vehicles did turn (the test is not of straight flight only).
    assert np.abs(fused.bank_rad).max() > 0.5
