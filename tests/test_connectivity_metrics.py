import math

import numpy as np
import pytest

from cap_companion.core import connectivity as cn
from cap_companion.core import metrics
from tests import naive


def test_gamma_is_eq_7():
    d = np.array([0.0, 600.0, 600.1, 800.0, 1000.0, 1000.1, 5000.0])
    assert np.allclose(cn.gamma(d, 1000.0), [1.0, 1.0, 2.5 * (1 - 0.6001), 0.5, 0.0, 0.0, 0.0])


def test_degree_at_sums_gamma_over_valid_neighbours_only():
    points = np.array([[[0.0, 0.0], [700.0, 0.0]]])
    nbr = np.array([[[0.0, 500.0], [0.0, 800.0], [100.0, 0.0]]])
    valid = np.array([[True, True, False]])
    got = cn.degree_at(points, nbr, valid, 1000.0)
    want0 = naive.gamma(500, 1000) + naive.gamma(800, 1000)
    want1 = naive.gamma(math.hypot(700, 500), 1000) + naive.gamma(math.hypot(700, 800), 1000)
    assert np.allclose(got, [[want0, want1]])


def test_components_and_mean_degree_match_bfs_on_random_swarms():
    rng = np.random.default_rng(7)
    for _ in range(30):
        n = int(rng.integers(1, 25))
        pos = rng.random((4, n, 2)) * rng.choice([1500.0, 4000.0, 8000.0])
        links = cn.adjacency(pos, 1000.0)
        ncc = cn.n_components(links)
        anc = cn.mean_degree(links)
        for r in range(4):
            want_ncc, want_anc = naive.components(pos[r], 1000.0)
            assert ncc[r] == want_ncc
            assert anc[r] == pytest.approx(want_anc)


def test_a_chain_is_one_component_however_it_is_numbered():
    n = 40
    order = np.random.default_rng(1).permutation(n)
    pos = np.zeros((1, n, 2))
    pos[0, order, 0] = np.arange(n) * 900.0  # each link 900 m: one long chain
    assert cn.n_components(cn.adjacency(pos, 1000.0)).tolist() == [1]
    assert cn.mean_degree(cn.adjacency(pos, 1000.0))[0] == pytest.approx(2 * (n - 1) / n)


def test_jain_fairness_and_coverage():
    rng = np.random.default_rng(4)
    counts = rng.integers(0, 5, (3, 6, 6))
    got = metrics.jain_fairness(counts)
    for r in range(3):
        assert got[r] == pytest.approx(naive.jain(counts[r]))
    assert metrics.jain_fairness(np.ones((1, 4, 4)))[0] == 1.0
    one_hot = np.zeros((1, 4, 4))
    one_hot[0, 1, 1] = 7
    assert metrics.jain_fairness(one_hot)[0] == pytest.approx(1 / 16)
    assert np.isnan(metrics.jain_fairness(np.zeros((1, 2, 2)))[0])
    assert metrics.coverage_fraction(counts).tolist() == [
        np.count_nonzero(counts[r]) / 36 for r in range(3)]


def test_tc_is_the_first_time_at_90_percent_and_nan_when_never_reached():
    t = np.array([0.0, 10.0, 20.0, 30.0])
    cov = np.array([[0.1, 0.89, 0.9, 0.95], [0.1, 0.2, 0.3, 0.4]])
    got = metrics.first_time_at_or_above(t, cov)
    assert got[0] == 20.0 and np.isnan(got[1])


def test_mean_and_standard_error():
    mean, sem, n = metrics.mean_sem(np.array([1.0, 2.0, 3.0, np.nan]))
    assert (mean, n) == (2.0, 3)
    assert sem == pytest.approx(1.0 / math.sqrt(3))
    assert np.isnan(metrics.mean_sem(np.array([np.nan]))[0])


def test_coverage_counter_counts_a_fresh_cell_once_ignores_off_grid_and_stamps_tc():
    from cap_companion.core.metrics import CoverageCounter

    cover = CoverageCounter(2, 2, 5)  # 10 cells per run; 90 % = 9 cells
    fresh = cover.enter(np.array([0, 0, 1, 0]), np.array([[0, 0], [0, 0], [0, 0], [7, 0]]), 1.0)
    assert fresh.tolist() == [1, 1] and cover.counts[0, 0, 0] == 2
    cells = np.array([[x, y] for y in range(2) for x in range(5)])
    cover.enter(np.zeros(7, np.int64), cells[1:8], 2.0)
    assert np.isnan(cover.tc_s[0])
    cover.enter(np.zeros(1, np.int64), cells[8:9], 3.5)
    assert cover.tc_s[0] == 3.5 and cover.coverage[0] == 0.9 and np.isnan(cover.tc_s[1])
    cover.enter(np.zeros(1, np.int64), cells[9:], 4.0)
    assert cover.tc_s[0] == 3.5  # the first time only
