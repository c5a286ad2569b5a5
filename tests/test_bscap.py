"""BS-CAP and the base-station connectivity metric on hand-made cases, in batch and as the
live companion's model."""

from __future__ import annotations

import numpy as np
import pytest

from cap_companion.batch.sweep import load_batch_config, read_results, run_sweep
from cap_companion.batch.world import Scenario, World
from cap_companion.core import bscap, connectivity, pheromone
from cap_companion.core.grid import GridSpec
from cap_companion.core.mobility import BsCapModel, CapModel, DecisionRules, Observation, decide
from cap_companion.model_config import load_model

GRID = GridSpec()
BS = (3000.0, 0.0)


def test_base_station_fraction_counts_multi_hop_paths():
    pos = np.array([[[3000.0, 900.0], [3000.0, 1800.0], [3000.0, 3500.0]]])
    assert connectivity.base_station_fraction(pos, BS, 1000.0)[0] == pytest.approx(2 / 3)
    # Without the relay at 900 m, the UAV at 1800 m has no path.
    pos2 = np.array([[[5000.0, 900.0], [3000.0, 1800.0], [3000.0, 3500.0]]])
    assert connectivity.base_station_fraction(pos2, BS, 1000.0)[0] == 0.0


def test_hops_from_a_node_along_a_chain():
    links = connectivity.adjacency(np.array([[0.0, 0.0], [900.0, 0.0], [1800.0, 0.0],
                                             [9000.0, 0.0]]), 1000.0)
    assert connectivity.hops_from(links, 0).tolist() == [0, 1, 2, 4]


def test_bscap_alpha_rises_to_1_and_falls_to_a_third_with_crowding():
    k = np.array([0.0, 0.75, 1.5, 3.0, 4.0, 5.0, 7.0])
    assert bscap.alpha(k, 1.5).tolist() == pytest.approx([0, 0.5, 1, 1, 2 / 3, 1 / 3, 1 / 3])


def _obs(pos, heading, nbr_pos, nbr_wp, draw=0.5):
    m = len(nbr_pos)
    return Observation(
        pos_enu_m=np.array([pos]), heading_deg=np.array([heading]),
        maps=pheromone.new_maps((1,), GRID), map_index=np.array([0]),
        nbr_pos_enu_m=np.array([nbr_pos], float), nbr_next_wp_enu_m=np.array([nbr_wp], float),
        nbr_heading_deg=np.zeros((1, m)), nbr_valid=np.ones((1, m), bool),
        tie_draw=np.array([draw]), chaos_index=np.zeros(1, np.int64))


RULES = DecisionRules(grid=GRID, tx_m=1000.0, hop_cells=2)


def test_bscap_keeps_to_the_candidates_that_keep_a_route_to_the_base():
    # UAV in cell (30, 15) heading north: candidates W, NW, N, NE, E two cells away. A
    # neighbour heading to (3050, 700) relays to the base; only W and E stay within 1 km of
    # it. Another neighbour to the north makes every candidate well connected (K >= 1).
    nbr_pos = [(3050.0, 800.0), (3050.0, 2100.0)]
    nbr_wp = [(3050.0, 700.0), (3050.0, 2000.0)]
    bs_picks, cap_picks = set(), set()
    for u in np.linspace(0.0, 0.999, 40):
        obs = _obs((3050.0, 1550.0), 0.0, nbr_pos, nbr_wp, u)
        bs_picks.add(int(decide(BsCapModel(0.5), RULES, obs).choice[0]))
        cap_picks.add(int(decide(CapModel(0.5), RULES, obs).choice[0]))
    assert bs_picks == {0, 4}
    assert cap_picks == {0, 1, 2, 3, 4}


def test_bscap_without_a_routed_candidate_heads_for_its_next_hop():
    # The relay is linked now (750 m) and to the base, but heads to (3200, 100): no candidate
    # stays in its range; the UAV takes the candidate nearest that waypoint (east).
    obs = _obs((3050.0, 1550.0), 0.0, [(3050.0, 800.0)], [(3200.0, 100.0)])
    dec = decide(BsCapModel(1.5), RULES, obs)
    assert int(dec.choice[0]) == 4


def test_bscap_linked_directly_but_no_candidate_in_range_heads_for_the_base():
    rules = DecisionRules(grid=GRID, tx_m=1000.0, hop_cells=4)
    far = [(9000.0, 9000.0)]  # a neighbour nowhere near
    dec = decide(BsCapModel(1.5), rules, _obs((3050.0, 950.0), 0.0, far, far))
    assert int(dec.choice[0]) == 0  # west: (2650, 950) is nearer the base than (3450, 950)


def test_bscap_loads_as_a_model_and_flies_in_the_batch():
    model = load_model({"name": "bscap", "beta": 2.5})
    assert isinstance(model, BsCapModel) and model.param == 2.5
    w = World(Scenario(model=model, n_uavs=6, duration_s=300.0), [1])
    r = w.run()[0]
    assert r.decisions > 0 and 0.0 <= r.bs_connected <= 1.0


def test_bs_connected_is_the_mean_of_the_samples_and_lands_in_results_csv(tmp_path):
    sc = Scenario(model=CapModel(2.0), n_uavs=6, duration_s=200.0)
    w = World(sc, [3], trace_period_s=sc.swarm.metric_period_s)
    r = w.run()[0]
    samples = np.concatenate([np.stack(w.trace, axis=1)[0],
                              w.vehicles.pos_enu_m.reshape(1, 6, 2)])
    expect = connectivity.base_station_fraction(samples, sc.swarm.base_station_enu_m, 1000.0)
    assert r.bs_connected == pytest.approx(expect.mean())
    assert r.bs_connected > 0  # they start 300 m from the base
    cfg = load_batch_config("configs/bscap.yaml", {"runs": 1, "duration_s": 100.0})
    rows = read_results(run_sweep(cfg, tmp_path) / "results.csv")
    assert {row["model"] for row in rows} >= {"bscap", "cap"}
    assert all(0.0 <= float(row["bs_connected"]) <= 1.0 for row in rows)


@pytest.mark.slow
def test_a_live_bscap_swarm_flies_and_reports_base_station_connectivity(tmp_path):
    # Real sim-vehicle and cap-companion processes over loopback, as the other live tests.
    import json
    import subprocess

    from cap_companion import replay
    from tests.test_live_swarm import _config, _exe

    cfg_path = _config(tmp_path, n_uavs=3, model={"name": "bscap", "beta": 1.5},
                       swarm={"tx_m": 1000}, mission={"start_s": 30, "duration_s": 120})
    out = tmp_path / "run-bscap"
    proc = subprocess.run([*_exe("cap-swarm"), "run", str(cfg_path), "--out", str(out)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    res = json.loads((out / "metrics.json").read_text())
    assert res["model"] == "bscap" and res["decisions"] > 10
    assert 0.0 < res["bs_connected"] <= 1.0
    cfg, logs = replay.read_run(out)
    check = replay.check_decisions(cfg, logs)
    assert check["checked"] > 10 and check["agreed"] == check["checked"], check
