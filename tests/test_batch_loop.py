"""The batch world's compiled loop (batch/loop.py) against its step-by-step path: the same
runs, bit for bit, wherever it is used, and the step-by-step path wherever it is not."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest

from cap_companion.batch import sweep
from cap_companion.batch.world import World

CAP = {"name": "cap", "beta": 2}


@contextlib.contextmanager
def _nothing():
    yield


def _scenario(model=CAP, n_uavs=6, duration_s=400.0, speed_m_s=20.0, **extra):
    doc = {"experiment": {"runs": 3, "seed": 1, "duration_s": duration_s,
                          "n_uavs": [n_uavs], "speeds_m_s": [speed_m_s], "models": [model]}}
    doc.update(extra)
    return sweep.load_batch_config(doc).scenarios()[0]


def _same(a, b) -> None:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert a is not None and b is not None and np.array_equal(a, b, equal_nan=True)
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b)
    else:
        assert a == b


def _assert_same_worlds(stepped: World, compiled: World, r_stepped, r_compiled) -> None:
    for x, y in zip(r_stepped, r_compiled, strict=True):
        for name in x.__dataclass_fields__:
            _same(getattr(x, name), getattr(y, name))
    ag, bg = stepped.agents, compiled.agents
    for name in ("maps", "waypoint", "origin", "wp_cell", "cell", "t_decided", "decisions",
                 "escapes", "entries", "hello_seq", "nbr_pos", "nbr_wp", "nbr_stamp",
                 "nbr_seq", "nbr_vel", "nbr_heading", "chaos_index"):
        _same(getattr(ag, name), getattr(bg, name))
    for name in ("pos_enu_m", "heading_rad", "airspeed_m_s", "bank_rad", "alt_m"):
        _same(getattr(stepped.vehicles, name), getattr(compiled.vehicles, name))
    for name in ("course_deg", "vel", "ground_speed"):
        _same(getattr(stepped, name), getattr(compiled, name))
    _same(stepped.entry_counts, compiled.entry_counts)
    assert ag.tick_index == bg.tick_index and stepped.k == compiled.k
    assert stepped.sample_times == compiled.sample_times


CASES = {
    "cap guided": {},
    "repel": {"model": {"name": "pheromone"}},
    "cacoc2": {"model": {"name": "cacoc2", "flock_weight": 0.6}},
    "cacoc2 heading flocking": {"model": {"name": "cacoc2", "flock_weight": 0.9,
                                          "flock_force": "heading"}},
    "cap tracking, no collision check": {"vehicle_guidance": "track",
                                         "swarm": {"collision": {"enabled": False}}},
    # 7 s between samples over 403 s: stretches of several lengths, and a last stretch
    # shorter than a metric period.
    "odd sample period": {"duration_s": 403.0, "swarm": {"metric_period_s": 7}},
    "synchronous hellos, 40 m/s": {"speed_m_s": 40.0,
                                   "swarm": {"hello": {"phase": "synchronous"}}},
    # A 1.5 km map the swarm covers in time: Tc is reached, at the step its entry came.
    "small map": {"swarm": {"grid": {"n_cells_x": 15, "n_cells_y": 15, "cell_size_m": 100},
                            "start": {"center_enu_m": [750, 100], "spread_m": 100}}},
}


@pytest.mark.parametrize("case", CASES)
def test_the_compiled_loop_gives_the_step_by_step_runs_bit_for_bit(case):
    sc = _scenario(**CASES[case])
    stepped, compiled = World(sc, [1, 2, 3]), World(sc, [1, 2, 3])
    assert compiled.compiled_refusal() is None
    results = compiled.run()
    _assert_same_worlds(stepped, compiled, stepped.run(compiled=False), results)
    assert compiled.hellos_sent.sum() > 0 and compiled.agents.decisions.sum() > 0
    if case == "small map":
        assert all(math.isfinite(r.tc_s) for r in results)


def test_traces_and_a_world_stepped_by_hand_first_are_the_same_too():
    sc = _scenario(duration_s=300.0)
    stepped, compiled = World(sc, [4, 5], trace_period_s=3.5), World(sc, [4, 5], 3.5)
    for world in (stepped, compiled):
        for _ in range(37):  # into the middle of a metric period and of a tick
            world.step()
    _assert_same_worlds(stepped, compiled, stepped.run(compiled=False), compiled.run())
    assert len(compiled.trace) == len(range(0, 600, 7))  # every 7th step of 600


@pytest.mark.parametrize("extra, why", [
    ({"hello_loss_probability": 0.1}, "hello loss"),
    ({"swarm": {"hello": {"channel": "global"}}}, "global hello channel"),
    ({"swarm": {"hello": {"chain_merge": True}}}, "chain merge"),
    ({"swarm": {"hello": {"patch_cells": 0}}}, "whole-map hellos"),
    ({"swarm": {"collision": {"rule": "authors"}}}, "collision rule"),
    ({"vehicle_guidance": "authors"}, "point-mass"),
    ({"command_delay_s": 1.0}, "command delay"),
    ({"swarm": {"border": {"rule": "all_headings"}}}, "border rule"),
    ({"swarm": {"start": {"first_decision": "all_headings"}}}, "all-headings"),
    ({"swarm": {"timing": {"predict_s": 2.0}}}, "predicted position"),
    ({"model": {"name": "bscap"}}, "model"),
])
def test_what_the_loop_does_not_cover_is_named_and_runs_step_by_step(extra, why):
    """Each configuration the loop does not implement is refused by name, and `run` then
    takes its steps one by one to the end (what the loop would do wrong there is not run:
    it does not implement it)."""
    sc = _scenario(duration_s=60.0, **extra)
    world = World(sc, [1])
    assert why in world.compiled_refusal()
    with pytest.raises(ValueError, match="no compiled step") if why not in (
            "hello loss", "point-mass", "command delay") else _nothing():
        world.agents.compiled_step_args()
    (result,) = world.run()
    assert result.decisions > 0 and world.k == 120


def test_a_position_that_is_not_finite_is_refused_on_the_compiled_path_too():
    for compiled in (False, True):
        world = World(_scenario(duration_s=60.0), [1])
        world.vehicles.pos_enu_m[2, 0] = np.nan
        with pytest.raises(ValueError, match="not finite"):
            world.run(compiled=compiled)


def test_a_flight_that_goes_non_finite_stops_both_paths_at_the_same_step():
    """A NaN airspeed makes the first flight's positions NaN: both paths refuse them right
    after that flight, before any cell or map took them."""
    worlds = {}
    for compiled in (False, True):
        world = worlds[compiled] = World(_scenario(duration_s=60.0), [1])
        world.vehicles.airspeed_m_s[3] = np.nan
        with pytest.raises(ValueError, match=r"pos_enu_m\[3, 0\] is nan, not finite"):
            world.run(compiled=compiled)
    stepped, fast = worlds[False], worlds[True]
    assert fast.k == stepped.k == 0 and fast.agents.tick_index == stepped.agents.tick_index == 1
    _same(fast.agents.cell, stepped.agents.cell)
    assert (fast.agents.cell >= 0).all()
    _same(fast.maps, stepped.maps)
