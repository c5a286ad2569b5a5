"""The batch simulator's command delay: vehicles fly the waypoint decided a given vehicle
time earlier (the latency a live link and a simulator's speedup put between a decision and
the aircraft), and the swarm decides less often for it."""

from __future__ import annotations

import numpy as np
import pytest

from cap_companion.batch.world import Scenario, World, simulate
from cap_companion.core.mobility import CapModel


def _scenario(**kw: object) -> Scenario:
    return Scenario(model=CapModel(2.0), n_uavs=5, speed_m_s=20.0, duration_s=600.0,
                    **kw)  # type: ignore[arg-type]


def test_vehicles_fly_the_waypoint_decided_the_delay_earlier() -> None:
    world = World(_scenario(command_delay_s=2.0), [3])
    decided: list[np.ndarray] = []
    flown: list[np.ndarray] = []
    original = world._flown

    def spy() -> tuple[np.ndarray, np.ndarray]:
        decided.append(world.agents.waypoint.copy())
        waypoint, origin = original()
        flown.append(waypoint.copy())
        return waypoint, origin

    world._flown = spy  # type: ignore[method-assign]
    for _ in range(400):
        world.step()
    d = world.delay_steps
    assert d == 4
    changed = [k for k in range(1, len(decided)) if not np.array_equal(decided[k],
                                                                        decided[k - 1])]
    assert len(changed) > 10  # the swarm decided and escaped along the way
    for k in range(d, len(flown)):
        np.testing.assert_array_equal(flown[k], decided[k - d])
    # While a new decision is in transit the vehicles still fly the old one.
    k = changed[-1]
    if k + 1 < len(flown):
        assert not np.array_equal(flown[k], decided[k])


def test_no_delay_is_the_undelayed_world_bit_for_bit() -> None:
    a = simulate(_scenario(), [5])[0]
    b = simulate(_scenario(command_delay_s=0.2), [5])[0]  # rounds to 0 physics steps
    assert (a.decisions, a.escapes, a.fairness) == (b.decisions, b.escapes, b.fairness)
    assert a.tc_s == b.tc_s or (np.isnan(a.tc_s) and np.isnan(b.tc_s))
    np.testing.assert_array_equal(a.coverage_curve, b.coverage_curve)


def test_a_delayed_swarm_decides_less_often() -> None:
    prompt = simulate(_scenario(), [1, 2])
    late = simulate(_scenario(command_delay_s=3.0), [1, 2])
    assert sum(r.decisions for r in late) < 0.92 * sum(r.decisions for r in prompt)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_a_bad_delay_is_refused_with_its_name(bad: float) -> None:
    with pytest.raises(ValueError, match="command_delay_s"):
        _scenario(command_delay_s=bad)
