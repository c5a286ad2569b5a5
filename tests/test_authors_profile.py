"""Each option of the authors'-simulator profile (configs/authors-code.yaml) on a hand-made
case: the option on does what the authors' code does, the default stays as it was."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cap_companion.batch import point_mass
from cap_companion.batch.sweep import load_batch_config
from cap_companion.batch.world import Scenario, World, simulate
from cap_companion.core import draws, metrics, pheromone
from cap_companion.core.agent import Agents
from cap_companion.core.collision import CollisionParams, authors_escape_waypoints
from cap_companion.core.grid import GridSpec, cell_center_m
from cap_companion.core.mobility import (
    CapModel,
    DecisionRules,
    Observation,
    Timing,
    decide,
    decision_due,
)
from cap_companion.core.params import (
    BorderParams,
    HelloParams,
    MetricParams,
    StartParams,
    SwarmParams,
    start_positions_enu_m,
)

GRID = GridSpec()


def _agents(swarm: SwarmParams, pos: list[tuple[float, float]], model=None,
            speed_m_s: float = 20.0) -> Agents:
    n = len(pos)
    return Agents(swarm, model or CapModel(2.0), speed_m_s, n, np.arange(n),
                  np.full(n, draws.run_key(1)), np.array(pos, dtype=float))


# --- kinematics ---------------------------------------------------------------------------

def test_point_mass_turns_at_most_3v_deg_per_s_then_flies_straight_until_it_faces_again():
    # Heading north, waypoint due east: 90 deg to turn, at most 3 x 20 = 60 deg per second,
    # so steps = 2: 45 deg now, one straight step, then it faces the waypoint again.
    s = point_mass.initial_state(np.array([[0.0, 0.0]]), 0.0, 20.0)
    wp = np.array([[10_000.0, 0.0]])
    params = point_mass.PointMassParams()
    s1 = point_mass.step(s, wp, 1.0, params)
    assert s1.heading_deg[0] == pytest.approx(45.0)
    assert int(s1.straight_steps[0]) == 1
    s2 = point_mass.step(s1, wp, 1.0, params)
    assert s2.heading_deg[0] == pytest.approx(45.0)  # straight
    assert np.hypot(*(s2.pos_enu_m[0] - s1.pos_enu_m[0])) == pytest.approx(20.0)
    s3 = point_mass.step(s2, wp, 1.0, params)
    assert 45.0 < s3.heading_deg[0] <= 105.0
    # The arc of a 45 deg turn step: chord 2 R sin(22.5 deg), R = 20 / (pi / 4).
    r = 20.0 / (math.pi / 4)
    assert np.hypot(*s1.pos_enu_m[0]) == pytest.approx(2 * r * math.sin(math.pi / 8))


def test_point_mass_faces_a_new_escape_or_border_waypoint_at_once():
    s = point_mass.initial_state(np.array([[0.0, 0.0]]), 0.0, 20.0)
    s = dataclasses.replace(s, straight_steps=np.array([3]))
    wp = np.array([[10_000.0, 0.0]])
    kept = point_mass.step(s, wp, 1.0, point_mass.PointMassParams())
    faced = point_mass.step(s, wp, 1.0, point_mass.PointMassParams(), np.array([True]))
    assert kept.heading_deg[0] == 0.0 and faced.heading_deg[0] == pytest.approx(45.0)


def test_point_mass_turn_radius_is_19_m_at_any_speed():
    for v in (20.0, 40.0):
        s = point_mass.initial_state(np.array([[0.0, 0.0]]), 0.0, v)
        behind = np.array([[1e-6, -1e6]])  # 180 deg to turn: a full-rate turn step
        s1 = point_mass.step(s, behind, 0.5, point_mass.PointMassParams())
        turned = math.radians(360.0 - s1.heading_deg[0] if s1.heading_deg[0] > 180
                              else s1.heading_deg[0])
        assert turned == pytest.approx(math.radians(1.5 * v), rel=1e-9)  # 3v deg/s x 0.5 s
        assert v * 0.5 / turned == pytest.approx(180 / (3 * math.pi), rel=1e-9)  # 19.1 m


def test_authors_vehicle_guidance_runs_in_the_batch_world():
    sc = Scenario(model=CapModel(2.0), n_uavs=4, duration_s=60.0, physics_dt_s=1.0,
                  vehicle_guidance="authors")
    w = World(sc, [1])
    w.run()
    speeds = np.hypot(w.vel[:, 0], w.vel[:, 1])
    assert np.allclose(speeds, 20.0)


# --- neighbour channel and hello phase -----------------------------------------------------

def _two_uav_world(channel: str) -> World:
    swarm = SwarmParams(hello=HelloParams(patch_cells=0, channel=channel, phase="synchronous"),
                        collision=CollisionParams(enabled=False))
    w = World(Scenario(model=CapModel(2.0), n_uavs=2, duration_s=10.0, swarm=swarm), [1])
    pos = np.array([[1000.0, 1000.0], [4000.0, 1000.0]])  # 3 km apart: out of range
    w.vehicles = dataclasses.replace(w.vehicles, pos_enu_m=pos)
    w._refresh_motion()
    w.agents.move(pos, force=True)
    return w


def test_global_channel_fills_every_table_but_merges_maps_only_within_range():
    w = _two_uav_world("global")
    w._hello(np.array([0, 1]), 4.0)
    assert np.isfinite(w.nbr_stamp[0, 1]) and np.isfinite(w.nbr_stamp[1, 0])
    assert np.allclose(w.nbr_pos[0, 1], [4000.0, 1000.0])
    interior = pheromone.interior(w.maps)
    assert interior[0, 10, 40] == 0.0 and interior[1, 10, 10] == 0.0  # no map crossed 3 km
    r = _two_uav_world("radio")
    r._hello(np.array([0, 1]), 4.0)
    assert np.isinf(r.nbr_stamp[0, 1]) and np.isinf(r.nbr_stamp[1, 0])


def test_chain_merge_carries_a_map_along_increasing_ids_within_one_round():
    got = {}
    for chain in (True, False):
        swarm = SwarmParams(hello=HelloParams(patch_cells=0, phase="synchronous",
                                              chain_merge=chain),
                            collision=CollisionParams(enabled=False))
        w = World(Scenario(model=CapModel(2.0), n_uavs=3, duration_s=10.0, swarm=swarm), [1])
        pos = np.array([[1000.0, 1000.0], [1900.0, 1000.0], [2800.0, 1000.0]])  # 0-1-2 chain
        w.vehicles = dataclasses.replace(w.vehicles, pos_enu_m=pos)
        w._refresh_motion()
        w.agents.move(pos, force=True)
        w.k = 2  # a hello second, t = 1 s
        w.step()
        got[chain] = pheromone.interior(w.maps)[2, 10, 10]  # UAV 0's cell in UAV 2's map
    assert got[True] > 0.9 and got[False] == 0.0


def test_synchronous_hellos_all_go_out_on_the_same_second():
    sync = _agents(SwarmParams(hello=HelloParams(phase="synchronous")), [(100.0, 100.0)] * 6)
    assert (sync.hello_slot == 0).all()
    seeded = _agents(SwarmParams(), [(100.0, 100.0)] * 6)
    assert len(set(seeded.hello_slot.tolist())) > 1


# --- collision rule ------------------------------------------------------------------------

def test_authors_collision_projects_one_step_and_escapes_by_two_60_m_legs():
    p = CollisionParams(rule="authors", buffer_m=200.0, horizon_s=1.0, escape_leg_m=60.0)
    own = np.array([[0.0, 0.0]])
    vel = np.array([[0.0, 20.0]])
    nbr_vel = np.array([[[0.0, -20.0], [0.0, 0.0]]])
    valid = np.array([[True, False]])
    nbr = np.array([[[100.0, 150.0], [0.0, 0.0]]])
    conflict, wp = authors_escape_waypoints(own, vel, nbr, nbr_vel, valid, p)
    # Projections (0, 20) and (100, 130): 149 m apart, below sqrt(2) x 200 = 283 m.
    away = np.array([-100.0, -110.0]) / math.hypot(100.0, 110.0)
    assert conflict[0]
    assert np.allclose(wp[0], 60.0 * away + [0.0, 60.0])
    # Projected 290 m apart: no conflict (the CPA rule would look 2 s ahead instead).
    far = np.array([[[0.0, 330.0], [0.0, 0.0]]])
    conflict, wp = authors_escape_waypoints(own, vel, far, nbr_vel, valid, p)
    assert not conflict[0] and np.allclose(wp[0], own[0])


def test_authors_collision_the_last_conflict_in_table_order_wins():
    p = CollisionParams(rule="authors")
    own = np.array([[0.0, 0.0]])
    vel = np.array([[0.0, 20.0]])
    nbr = np.array([[[-100.0, 100.0], [100.0, 100.0]]])
    nbr_vel = np.zeros((1, 2, 2))
    _, both = authors_escape_waypoints(own, vel, nbr, nbr_vel, np.array([[True, True]]), p)
    _, last = authors_escape_waypoints(own, vel, nbr, nbr_vel, np.array([[False, True]]), p)
    assert np.allclose(both, last)
    assert both[0, 0] < 0  # away from the neighbour on the right


def test_authors_collision_skips_the_reach_test_in_the_step_it_escapes():
    swarm = SwarmParams(collision=CollisionParams(rule="authors"),
                        timing=Timing(reach_rule="capture", cell_entry_trigger=False))
    ag = _agents(swarm, [(3000.0, 3000.0), (3000.0, 3150.0)])
    ag.receive(np.array([0]), ag.compose(np.array([1]), 0.0, np.array([[3000.0, 3150.0]]),
                                         np.array([180.0]), np.array([20.0])))
    ag.waypoint[0] = [3000.0, 3020.0]  # within 50 m: would be due
    pos = np.array([[3000.0, 3000.0], [3000.0, 3150.0]])
    vel = np.array([[0.0, 20.0], [0.0, -20.0]])
    escaped = ag.tick(1.0, pos, vel)
    assert 0 in escaped
    rows, _ = ag.decide(1.0, pos, np.array([0.0, 180.0]), vel)
    assert 0 not in rows


# --- border rule, padding, off-map candidates, start ---------------------------------------

def test_border_rule_flags_at_40_m_then_takes_the_least_pheromone_of_all_8_headings():
    swarm = SwarmParams(border=BorderParams(rule="all_headings", buffer_m=40.0),
                        outside_pheromone=4.0, candidates_off_map=True,
                        timing=Timing(hop_cells=2, reach_rule="capture",
                                      cell_entry_trigger=False, predict_s=1.0))
    ag = _agents(swarm, [(5950.0, 3050.0)])
    # Pheromone everywhere two cells away except to the south-west (heading bin 5).
    for cell in [(59, 32), (59, 28), (57, 30), (57, 32)]:
        pheromone.deposit(ag.maps, np.array([0]), np.array([cell]), GRID)
    ag.waypoint[0] = [5950.0, 4000.0]
    ag.t_decided[0] = 0.0
    pos = np.array([[5950.0, 3050.0]])
    vel = np.array([[20.0, 0.0]])  # 1 s ahead: 30 m from the east edge
    rows, _ = ag.decide(1.0, pos, np.array([90.0]), vel)
    assert rows.size == 0 and ag.heading_pending[0]
    rows, dec = ag.decide(2.0, pos, np.array([90.0]), vel)
    assert rows.tolist() == [0] and dec.candidate_cells.shape[1] == 8
    assert dec.next_cell[0].tolist() == [57, 28]
    # Off-map headings read the padding: (4 x 4 + 8 x 4) / 12 = 4 two cells beyond the edge.
    assert dec.look_ahead[0, 2] == pytest.approx(4.0)


def test_padding_above_1_is_clipped_in_w_and_off_map_candidates_win_only_ties():
    look = pheromone.look_ahead(pheromone.new_maps((1,), GRID), np.array([0]),
                                np.array([[[59, 30]]]), GRID, outside=4.0)
    assert look[0, 0] == pytest.approx(3 * 4.0 / 12)  # an edge cell: 3 neighbours off map
    base = dict(grid=GRID, tx_m=1000.0, hop_cells=2, outside_pheromone=4.0)
    picks = {True: set(), False: set()}
    for off_map in (True, False):
        rules = DecisionRules(candidates_off_map=off_map, **base)
        for u in np.linspace(0.0, 0.999, 25):
            obs = Observation(
                pos_enu_m=np.array([[5950.0, 3050.0]]), heading_deg=np.array([90.0]),
                maps=pheromone.new_maps((1,), GRID), map_index=np.array([0]),
                nbr_pos_enu_m=np.zeros((1, 1, 2)), nbr_next_wp_enu_m=np.zeros((1, 1, 2)),
                nbr_heading_deg=np.zeros((1, 1)), nbr_valid=np.zeros((1, 1), bool),
                tie_draw=np.array([u]), chaos_index=np.zeros(1, np.int64))
            dec = decide(CapModel(2.0), rules, obs)
            assert dec.valid.all() == off_map
            assert np.nanmax(dec.weight) == 0.0  # alone: alpha = 0 everywhere
            picks[off_map].add(int(dec.next_cell[0, 0]))
    assert max(picks[True]) > 59  # an off-map cell won a tie
    assert max(picks[False]) <= 59


def test_first_decision_over_all_8_headings_and_the_authors_start_layout():
    s = StartParams()
    assert s.center_enu_m == (3000.0, 300.0) and s.spread_m == 400.0 and s.heading_deg == 0.0
    pos = start_positions_enu_m(s, draws.run_key(1), np.arange(500))
    assert (np.abs(pos - [3000.0, 300.0]) <= 200.0).all()
    swarm = SwarmParams(start=StartParams(first_decision="all_headings"))
    ag = _agents(swarm, [(3050.0, 350.0)])
    rows, dec = ag.decide(0.0, np.array([[3050.0, 350.0]]), np.array([0.0]))
    assert rows.tolist() == [0] and dec.candidate_cells.shape[1] == 8
    rows, dec = _agents(SwarmParams(), [(3050.0, 350.0)]).decide(
        0.0, np.array([[3050.0, 350.0]]), np.array([0.0]))
    assert dec.candidate_cells.shape[1] == 5


# --- triggers, hop, capture -----------------------------------------------------------------

def test_cell_entry_trigger_off_and_no_timeout():
    pos = np.array([[150.0, 150.0]])
    cell, wp_cell = np.array([[1, 1]]), np.array([[1, 1]])
    wp = np.array([[199.0, 199.0]])  # same cell, 69 m away
    assert decision_due(pos, cell, wp, wp_cell, np.array([1.0]), 50.0, 15.0)[0]
    assert not decision_due(pos, cell, wp, wp_cell, np.array([1.0]), 50.0, 15.0, False)[0]
    t = Timing(decision_timeout_factor=None)
    assert t.timeout_s(20.0) == math.inf
    assert not decision_due(pos, cell, wp, wp_cell, np.array([1e9]), 50.0, t.timeout_s(20.0),
                            False)[0]


def test_reach_is_tested_on_the_position_predicted_one_step_ahead():
    for predict_s, due in ((0.0, False), (1.0, True)):
        swarm = SwarmParams(timing=Timing(reach_rule="capture", cell_entry_trigger=False,
                                          predict_s=predict_s))
        ag = _agents(swarm, [(3000.0, 3000.0)])
        ag.decide(0.0, np.array([[3000.0, 3000.0]]), np.array([0.0]), np.array([[0.0, 20.0]]))
        ag.waypoint[0] = [3000.0, 3060.0]  # 60 m ahead; 40 m after one second
        rows, _ = ag.decide(1.0, np.array([[3000.0, 3000.0]]), np.array([0.0]),
                            np.array([[0.0, 20.0]]))
        assert (0 in rows) == due


def test_hop_2_and_50_m_capture_at_every_speed():
    t = Timing(hop_cells=2, reach_rule="capture", waypoint_capture_m=50.0)
    assert t.hop(20.0, 100.0, 80.0) == 2 and t.hop(40.0, 100.0, 80.0) == 2
    assert t.reach_m(80.0) == 50.0


# --- metrics --------------------------------------------------------------------------------

SMALL = GridSpec(n_cells_x=15, n_cells_y=15, cell_size_m=100.0)


def _small(metric_period_s: float, mp: MetricParams) -> Scenario:
    swarm = SwarmParams(grid=SMALL, start=StartParams(center_enu_m=(750.0, 300.0)),
                        metric_period_s=metric_period_s, metrics=mp,
                        base_station_enu_m=(750.0, 0.0))
    return Scenario(model=CapModel(2.0), n_uavs=6, duration_s=1500.0, swarm=swarm)


def test_tc_from_1_s_or_10_s_samples_and_the_exact_tc():
    exact = simulate(_small(10.0, MetricParams()), [1, 2])
    sampled = simulate(_small(10.0, MetricParams(tc_from_samples=True)), [1, 2])
    one_s = simulate(_small(1.0, MetricParams(tc_from_samples=True)), [1, 2])
    for e, s, o in zip(exact, sampled, one_s, strict=True):
        assert math.isfinite(e.tc_s)
        assert s.tc_s % 10.0 == 0.0 and e.tc_s <= s.tc_s < e.tc_s + 10.0
        assert o.tc_s % 1.0 == 0.0 and e.tc_s <= o.tc_s < e.tc_s + 1.0
        assert s.fairness == e.fairness  # only Tc is read differently


def test_fairness_over_interior_cells_drops_the_outermost_ring():
    w = World(_small(10.0, MetricParams(fairness_cells="interior")), [1])
    r = w.run()[0]
    assert r.fairness == pytest.approx(metrics.jain_fairness(w.entry_counts[:, 1:-1, 1:-1])[0])
    assert r.fairness != pytest.approx(metrics.jain_fairness(w.entry_counts)[0])


def test_authors_profile_config_loads_and_turns_every_option_on():
    cfg = load_batch_config("configs/authors-code.yaml")
    sw = cfg.swarm
    assert cfg.vehicle_guidance == "authors" and cfg.physics_dt_s == 1.0
    assert sw.hello.channel == "global" and sw.hello.phase == "synchronous"
    assert sw.hello.patch_cells == 0 and sw.collision.rule == "authors"
    assert sw.hello.chain_merge
    assert sw.border.rule == "all_headings" and sw.outside_pheromone == 4.0
    assert sw.candidates_off_map and sw.start.first_decision == "all_headings"
    assert not sw.timing.cell_entry_trigger and sw.timing.decision_timeout_factor is None
    assert sw.timing.hop_cells == 2 and sw.timing.reach_rule == "capture"
    assert sw.metric_period_s == 1.0 and sw.metrics.tc_from_samples
    assert cell_center_m(np.array([0, 0]), sw.grid).tolist() == [50.0, 50.0]
