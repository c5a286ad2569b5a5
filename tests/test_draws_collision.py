import numpy as np
import pytest

from cap_companion.core import draws
from cap_companion.core.collision import CollisionParams, escape_waypoints, velocity_enu_m_s
from cap_companion.core.grid import GridSpec


def test_draws_are_uniform_deterministic_and_independent_of_batching():
    key = draws.run_key(42)
    u = draws.uniform(key, draws.STREAM_TIE_BREAK, np.arange(1000)[:, None], np.arange(100))
    assert u.shape == (1000, 100)
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.005
    hist, _ = np.histogram(u, bins=10, range=(0, 1))
    assert hist.min() > 0.97 * hist.mean()
    one = draws.uniform(key, draws.STREAM_TIE_BREAK, 17, 33)
    assert one == u[17, 33]
    assert draws.uniform(key, draws.STREAM_HELLO_LOSS, 17, 33) != one
    assert draws.uniform(draws.run_key(43), draws.STREAM_TIE_BREAK, 17, 33) != one
    # Neighbouring counters are uncorrelated.
    assert abs(np.corrcoef(u[:, :-1].ravel(), u[:, 1:].ravel())[0, 1]) < 0.01


DEFAULT = CollisionParams()


def _one(own, own_vel, nbr, nbr_vel, valid=True, age=0.0, params=DEFAULT):
    return escape_waypoints(
        np.array([own], float), np.array([own_vel], float), np.array([[nbr]], float),
        np.array([[nbr_vel]], float), np.array([[age]]), np.array([[valid]]), 400.0, params)


def test_head_on_traffic_both_turn_right():
    conflict, wp = _one([0, 0], [0, 20], [0, 150], [0, -20])
    assert conflict[0]
    assert wp[0, 0] > 0 and wp[0, 1] > 0  # north-bound UAV steers to the east: its right
    conflict, wp = _one([0, 150], [0, -20], [0, 0], [0, 20])
    assert conflict[0] and wp[0, 0] < 0  # the south-bound one steers west: also its right


def test_escape_points_away_from_a_neighbour_at_the_side():
    # Converging from the right: turn left, away from it.
    conflict, wp = _one([0, 0], [0, 20], [120, 0], [-10, 20])
    assert conflict[0] and wp[0, 0] < 0 < wp[0, 1]
    # Flying alongside at constant distance is not converging: no conflict.
    assert not _one([0, 0], [0, 20], [120, 0], [0, 20])[0][0]
    assert np.hypot(*wp[0]) == pytest.approx(400.0)


def test_no_conflict_when_far_diverging_unheard_or_disabled():
    assert not _one([0, 0], [0, 20], [0, 900], [0, -20])[0][0]
    assert not _one([0, 0], [0, 20], [0, -150], [0, -20])[0][0]  # behind and moving away
    assert not _one([0, 0], [0, 20], [0, 150], [0, -20], valid=False)[0][0]
    off = CollisionParams(enabled=False)
    assert not _one([0, 0], [0, 20], [0, 150], [0, -20], params=off)[0][0]


def test_advertised_positions_are_aged_to_now():
    # Heard 10 s ago 700 m ahead flying toward us at 20 m/s: now 500 m away, closing at
    # 40 m/s, so 100 m apart in 10 s; taken at face value it would still be 300 m away.
    horizon = CollisionParams(horizon_s=10.0)
    assert not _one([0, 0], [0, 20], [0, 700], [0, -20], age=0.0, params=horizon)[0][0]
    assert _one([0, 0], [0, 20], [0, 700], [0, -20], age=10.0, params=horizon)[0][0]


def test_velocity_from_course_and_speed():
    v = velocity_enu_m_s(np.array([0.0, 90.0]), np.array([20.0, 10.0]))
    assert np.allclose(v, [[0, 20], [10, 0]], atol=1e-12)


def test_escape_waypoints_stay_on_the_map_when_asked():
    conflict, wp = escape_waypoints(
        np.array([[20.0, 3000.0]]), np.array([[-20.0, 0.0]]), np.array([[[20.0, 3150.0]]]),
        np.array([[[0.0, -20.0]]]), np.array([[0.0]]), np.array([[True]]), 400.0, DEFAULT,
        grid=GridSpec())  # 6 km x 6 km of 100 m cells: half a cell is 50 m
    assert conflict[0] and 50.0 <= wp[0, 0] <= 5950.0 and 50.0 <= wp[0, 1] <= 5950.0
