"""The simulator's pacing policy (sim_vehicle.pacing) on hand-made timelines, and the clock
holding and resuming without a burst."""

from __future__ import annotations

import pytest

from sim_vehicle.clock import SimClock
from sim_vehicle.pacing import Pacer


def test_a_client_that_answers_in_time_never_holds_the_clock() -> None:
    p = Pacer(max_lag_s=1.0)
    for k in range(20):
        t = k * 0.5
        assert p.due("c", t)
        p.sent("c", t, wall_s=t / 20)
        assert p.answered("c", t)
        assert p.holder(t + 0.4, wall_s=t / 20) is None


def test_a_late_client_holds_the_clock_until_it_answers() -> None:
    p = Pacer(max_lag_s=1.0)
    p.sent("c", 0.0, 0.0)
    p.answered("c", 0.0)  # it speaks TIMESYNC: from now on it is waited for
    p.sent("c", 10.0, 0.5)
    assert p.holder(10.9, 0.55) is None
    assert p.holder(11.2, 0.56) == "c"
    assert p.lag_s("c", 11.2) == pytest.approx(1.2)
    p.sent("c", 10.5, 0.52)
    assert p.answered("c", 10.5)  # answers both outstanding requests
    assert p.holder(11.2, 0.6) is None and p.lag_s("c", 11.2) == 0.0


def test_a_client_that_never_answered_is_not_waited_for() -> None:
    p = Pacer(max_lag_s=1.0)
    p.sent("gcs", 0.0, 0.0)
    assert p.holder(50.0, 2.0) is None


def test_a_dead_client_is_given_up_after_the_wall_timeout_and_waited_for_again_later() -> None:
    p = Pacer(max_lag_s=1.0, give_up_wall_s=3.0)
    p.sent("c", 0.0, 0.0)
    p.answered("c", 0.0)
    p.sent("c", 5.0, 1.0)
    assert p.holder(7.0, 2.0) == "c"
    assert p.holder(7.0, 4.1) is None and p.given_up == ["c"]
    p.sent("c", 7.5, 4.2)
    assert p.answered("c", 7.5)  # back: it holds the clock again when late
    p.sent("c", 8.0, 4.3)
    assert p.holder(9.5, 4.4) == "c"


def test_an_echo_of_nothing_asked_is_ignored() -> None:
    p = Pacer(max_lag_s=1.0)
    assert not p.answered("c", 3.0)
    p.sent("c", 5.0, 0.0)
    assert not p.answered("c", 4.0)
    assert p.lag_s("c", 6.0) == pytest.approx(1.0)


def test_requests_go_out_once_per_period() -> None:
    p = Pacer(max_lag_s=2.0)
    assert p.period_s == 1.0
    p.sent("c", 0.0, 0.0)
    assert not p.due("c", 0.5) and p.due("c", 1.0)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_bad_lags_are_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="max_lag_s"):
        Pacer(max_lag_s=bad)


def test_a_held_clock_resumes_at_its_speedup_without_catching_up() -> None:
    clock = SimClock(0.05, 20.0, wall_now_s=0.0)
    wall = 0.0
    while clock.t_s < 1.0 - 1e-9:
        wall = clock.next_due_wall_s()
        clock.advance(wall)
    clock.hold(wall)
    assert not clock.due(wall + 5.0)
    clock.release(wall + 5.0)
    assert clock.held_wall_s == pytest.approx(5.0)
    # One step is due one step's wall time after the release, not 100 steps at once.
    assert not clock.due(wall + 5.0 + 0.001)
    assert clock.due(wall + 5.0 + 0.05 / 20 + 1e-9)
    assert clock.lag_s(wall + 5.0 + 0.05 / 20) < 0.06
