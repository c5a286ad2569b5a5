"""The vectorised batch world: determinism, independence of batching and workers, hellos
only in range, metrics consistent with the raw counts, and the paper's qualitative ordering."""

import dataclasses
import math

import numpy as np
import pytest

from cap_companion.batch import sweep
from cap_companion.batch.world import Scenario, World, simulate
from cap_companion.core import metrics
from cap_companion.core.collision import CollisionParams
from cap_companion.core.mobility import Cacoc2Model, CapModel, RepelModel
from cap_companion.core.params import HelloParams, SwarmParams

SHORT = dict(n_uavs=8, speed_m_s=20.0, duration_s=240.0)


def _same(a, b):
    for f in ("tc_s", "fairness", "ncc", "anc", "coverage", "decisions", "hellos_sent",
              "hellos_delivered", "escapes"):
        x, y = getattr(a, f), getattr(b, f)
        assert (math.isnan(x) and math.isnan(y)) or x == y, f
    assert np.array_equal(a.coverage_curve, b.coverage_curve)


@pytest.mark.parametrize("model", [CapModel(2.0), RepelModel(), Cacoc2Model(0.6)],
                         ids=lambda m: m.name)
def test_a_run_does_not_depend_on_the_other_runs_of_its_batch(model):
    sc = Scenario(model=model, **SHORT, hello_loss_probability=0.2)
    together = simulate(sc, [5, 6, 7])
    alone = simulate(sc, [6])
    _same(together[1], alone[0])
    again = simulate(sc, [6])
    _same(alone[0], again[0])
    assert together[0].fairness != together[1].fairness  # seeds do matter


def test_hellos_reach_only_uavs_within_tx_and_tables_hold_what_was_sent():
    # Without collision avoidance a hello's waypoint is the one held before the step.
    sc = Scenario(model=CapModel(2.0), n_uavs=12, speed_m_s=40.0, duration_s=400.0,
                  swarm=dataclasses.replace(SwarmParams(), tx_m=700.0,
                                            collision=CollisionParams(enabled=False)))
    w = World(sc, [3, 4])
    delivered_far = 0
    checked = 0
    while w.t_s < 400.0:
        t = w.t_s
        pos = w.vehicles.pos_enu_m.copy()
        wp = w.waypoint.copy()
        w.step()
        fresh = np.argwhere(w.nbr_stamp == t)
        for rx, sender in fresh:
            tx = (rx // 12) * 12 + sender
            dist = math.dist(pos[rx], pos[tx])
            delivered_far += dist > 700.0
            assert np.array_equal(w.nbr_pos[rx, sender], pos[tx])
            assert np.array_equal(w.nbr_wp[rx, sender], wp[tx])
            checked += 1
    assert checked > 500 and delivered_far == 0
    # Over the whole run the swarm spread beyond Tx, so range really limited delivery.
    sent = sum(r.hellos_sent for r in w._results())
    delivered = sum(r.hellos_delivered for r in w._results())
    assert delivered < sent * 11


def test_loss_probability_drops_about_that_share_of_hellos():
    base = Scenario(model=RepelModel(), n_uavs=10, speed_m_s=20.0, duration_s=200.0,
                    swarm=dataclasses.replace(SwarmParams(), tx_m=1e6))
    lossless = simulate(base, [1])[0]
    lossy = simulate(dataclasses.replace(base, hello_loss_probability=0.3), [1])[0]
    assert lossless.hellos_delivered == lossless.hellos_sent * 9
    share = 1 - lossy.hellos_delivered / (lossy.hellos_sent * 9)
    assert 0.25 < share < 0.35


def test_metrics_agree_with_the_raw_counts():
    sc = Scenario(model=RepelModel(), n_uavs=20, speed_m_s=20.0, duration_s=2000.0)
    w = World(sc, [9])
    (res,) = w.run()
    counts = w.entry_counts[0]
    assert res.coverage == np.count_nonzero(counts) / 3600
    assert res.fairness == pytest.approx(counts.sum() ** 2 / (3600 * (counts**2).sum()))
    curve = res.coverage_curve
    assert np.all(np.diff(curve) >= 0)
    # Tc lies between the last metric sample below 90 % and the first at or above it.
    assert not np.isnan(res.tc_s), "this run is long enough to reach 90 %"
    first = int(np.argmax(curve >= 0.9))
    assert curve[first] >= 0.9 and (first - 1) * 10.0 < res.tc_s <= first * 10.0


def test_whole_map_exchange_spreads_more_pheromone_than_patches():
    sc = Scenario(model=RepelModel(), n_uavs=6, speed_m_s=20.0, duration_s=120.0)
    patch = World(sc, [2])
    patch.run()
    whole = World(dataclasses.replace(
        sc, swarm=dataclasses.replace(SwarmParams(), hello=HelloParams(patch_cells=0))), [2])
    whole.run()
    assert (np.count_nonzero(whole.maps > 0.01, axis=(1, 2)).mean()
            > np.count_nonzero(patch.maps > 0.01, axis=(1, 2)).mean())


def _sweep_cfg(runs: int):
    return sweep.load_batch_config({
        "experiment": {"runs": runs, "seed": 11, "duration_s": 150, "n_uavs": [6],
                       "speeds_m_s": [20, 40],
                       "models": [{"name": "cap", "beta": [2]}, {"name": "cacoc2",
                                                                 "flock_weight": 0.3}]},
    })


def test_results_are_the_same_on_one_and_two_workers(tmp_path):
    cfg = _sweep_cfg(runs=3)
    one = sweep.run_sweep(cfg, tmp_path / "w1", workers=1)
    two = sweep.run_sweep(cfg, tmp_path / "w2", workers=2)
    assert (one / "results.csv").read_text() == (two / "results.csv").read_text()
    rows = sweep.read_results(one / "results.csv")
    assert len(rows) == 2 * 2 * 3
    assert set(sweep.RESULT_COLUMNS) <= set(rows[0])
    summary = sweep.read_results(one / "summary.csv")
    assert len(summary) == 4 and all(r["runs"] == "3" for r in summary)
    # The resolved config reloads to the same sweep.
    again = sweep.load_batch_config(one / "config.yaml")
    assert again == cfg


def test_the_same_sweep_runs_on_a_dask_cluster(tmp_path):
    distributed = pytest.importorskip("distributed")
    cfg = _sweep_cfg(runs=2)
    local = sweep.run_sweep(cfg, tmp_path / "local", workers=1)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask_out = sweep.run_sweep(cfg, tmp_path / "dask", workers=2,
                                   dask_address=cluster.scheduler_address)
    assert (local / "results.csv").read_text() == (dask_out / "results.csv").read_text()


def test_short_reproduction_keeps_the_papers_qualitative_ordering():
    """Pheromone covers fastest and is least connected; larger beta: lower NCC, higher ANC."""
    seeds = [1, 2, 3, 4]
    out = {}
    for model in (RepelModel(), CapModel(0.5), CapModel(2.0), CapModel(4.0)):
        res = simulate(Scenario(model=model, n_uavs=20, speed_m_s=20.0, duration_s=2000.0),
                       seeds)
        out[model.param if model.name == "cap" else "pheromone"] = {
            k: metrics.mean_sem(np.array([getattr(r, k) for r in res]))[0]
            for k in ("tc_s", "coverage", "ncc", "anc")}
    ph, cap = out["pheromone"], [out[0.5], out[2.0], out[4.0]]
    assert ph["coverage"] > max(c["coverage"] for c in cap)
    assert ph["tc_s"] < min(c["tc_s"] for c in cap if not np.isnan(c["tc_s"]))
    assert cap[0]["coverage"] > cap[1]["coverage"] > cap[2]["coverage"]
    assert ph["ncc"] > max(c["ncc"] for c in cap)
    assert cap[0]["ncc"] > cap[1]["ncc"] > cap[2]["ncc"]
    assert cap[0]["anc"] < cap[1]["anc"] < cap[2]["anc"]


@pytest.mark.parametrize("n_uavs, runs, n_scenarios, workers", [
    (20, 30, 1, 2), (40, 30, 1, 2), (20, 7, 1, 3), (300, 4, 1, 2), (30, 30, 6, 2),
    (30, 20, 1, 1), (70, 30, 1, 2), (150, 10, 1, 2)])
def test_chunks_hold_every_seed_once_and_share_the_work_evenly(n_uavs, runs, n_scenarios,
                                                                workers):
    speeds = [20.0 + 10 * k for k in range(n_scenarios)]
    cfg = sweep.load_batch_config({"experiment": {
        "runs": runs, "n_uavs": [n_uavs], "speeds_m_s": speeds,
        "models": [{"name": "cap", "beta": 2}]}})
    tasks = sweep.make_tasks(cfg, workers)
    for sc in cfg.scenarios():
        chunks = [t.seeds for t in tasks if t.scenario == sc]
        assert sorted(s for c in chunks for s in c) == cfg.seeds()
        sizes = [len(c) for c in chunks]
        assert max(sizes) - min(sizes) <= 1
        assert max(sizes) * n_uavs <= max(sweep.MAX_UAVS_PER_CHUNK, n_uavs)
        if n_scenarios < workers:
            assert len(chunks) % workers == 0 or len(chunks) == runs
    assert len(tasks) >= min(workers, runs * n_scenarios)
    assert [t.cost for t in tasks] == sorted((t.cost for t in tasks), reverse=True)
