import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cap_companion.core import pheromone as ph
from cap_companion.core.grid import GridSpec
from tests import naive

GRID = GridSpec()
SMALL = GridSpec(n_cells_x=7, n_cells_y=5)
P = ph.PheromoneParams()


def test_one_step_of_a_single_deposit_matches_the_hand_computation():
    maps = ph.new_maps((1,), GRID)
    ph.deposit(maps, np.array([0]), np.array([[30, 30]]), GRID)
    ph.evaporate_diffuse(maps, P, step_index=1)
    inner = ph.interior(maps)[0]
    # Centre keeps (1 - lambda)(1 - psi); each of the 8 neighbours gets (1 - lambda) psi / 8.
    assert inner[30, 30] == pytest.approx(0.994 * 0.994, rel=1e-6)
    for dx, dy in [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)]:
        assert inner[30 + dy, 30 + dx] == pytest.approx(0.994 * 0.006 / 8, rel=1e-6)
    assert np.count_nonzero(inner) == 9
    # Mass: (1 - lambda)(1 - psi + psi) = 1 - lambda.
    assert inner.sum() == pytest.approx(0.994, rel=1e-6)


def test_pheromone_diffusing_over_the_border_is_lost():
    maps = ph.new_maps((1,), GRID)
    ph.deposit(maps, np.array([0]), np.array([[0, 0]]), GRID)
    ph.evaporate_diffuse(maps, P, step_index=1)
    # A corner cell has 3 neighbours inside: 5 eighths of the diffused share leave the map.
    expected = 0.994 * (1 - 0.006 + 3 * 0.006 / 8)
    assert ph.interior(maps)[0].sum() == pytest.approx(expected, rel=1e-6)


def test_many_steps_match_the_naive_loop_of_eqs_2_3():
    rng = np.random.default_rng(3)
    maps = ph.new_maps((2,), SMALL)
    ph.interior(maps)[...] = rng.random((2, 5, 7)) ** 3
    ref = ph.interior(maps).astype(np.float64).copy()
    params = ph.PheromoneParams(evaporation=0.05, diffusion=0.2)
    for step in range(1, 21):
        ph.evaporate_diffuse(maps, params, step_index=step)
        ref = np.stack([naive.step_eq2_eq3(r, 0.05, 0.2) for r in ref])
    assert np.allclose(ph.interior(maps), ref, rtol=1e-5, atol=1e-7)


def test_tiny_values_are_flushed_on_every_fourth_step_only():
    maps = ph.new_maps((1,), SMALL)
    ph.interior(maps)[0, 2, 3] = 1e-30
    ph.evaporate_diffuse(maps, ph.PheromoneParams(diffusion=0.0), step_index=3)
    assert ph.interior(maps)[0, 2, 3] > 0
    ph.evaporate_diffuse(maps, ph.PheromoneParams(diffusion=0.0), step_index=4)
    assert ph.interior(maps)[0, 2, 3] == 0.0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 1.0), st.floats(0.0, 0.888))
def test_values_stay_in_0_1_for_any_rates(seed, evaporation, diffusion):
    rng = np.random.default_rng(seed)
    maps = ph.new_maps((3,), SMALL)
    ph.interior(maps)[...] = rng.random((3, 5, 7))
    ph.interior(maps)[rng.random((3, 5, 7)) < 0.3] = 1.0
    params = ph.PheromoneParams(evaporation=evaporation, diffusion=diffusion)
    for step in range(1, 6):
        ph.evaporate_diffuse(maps, params, step_index=step)
        inner = ph.interior(maps)
        assert inner.min() >= 0.0 and inner.max() <= 1.0


def test_bad_rates_are_rejected():
    with pytest.raises(ValueError, match="evaporation"):
        ph.PheromoneParams(evaporation=1.5)
    with pytest.raises(ValueError, match="diffusion"):
        ph.PheromoneParams(diffusion=0.95)


def test_deposit_saturates_at_one_and_ignores_off_grid_cells():
    maps = ph.new_maps((2,), SMALL)
    ph.deposit(maps, np.array([0, 0, 1]), np.array([[1, 1], [1, 1], [-3, 9]]), SMALL)
    inner = ph.interior(maps)
    assert inner[0, 1, 1] == 1.0
    assert inner.sum() == 1.0


def test_look_ahead_matches_eq_6_and_never_reads_outside_the_grid():
    rng = np.random.default_rng(5)
    maps = ph.new_maps((1,), SMALL)
    ph.interior(maps)[0] = rng.random((5, 7))
    # Poison the border: a read of any off-grid cell would show up as NaN.
    maps[0, 0, :] = maps[0, -1, :] = maps[0, :, 0] = maps[0, :, -1] = np.nan
    cells = np.array([[[0, 0], [6, 4], [3, 2], [6, 0], [0, 4]]])
    for outside in (0.0, 1.0):
        got = ph.look_ahead(maps, np.array([0]), cells, SMALL, outside)
        want = [naive.look_ahead(ph.interior(maps)[0], x, y, outside) for x, y in cells[0]]
        assert np.allclose(got[0], want)
    # A corner cell has 5 of its 8 neighbours off the map.
    corner = ph.look_ahead(maps, np.array([0]), np.array([[[0, 0]]]), SMALL, 1.0)[0, 0]
    zero = ph.look_ahead(maps, np.array([0]), np.array([[[0, 0]]]), SMALL, 0.0)[0, 0]
    assert corner - zero == pytest.approx(5 / 12)


def test_look_ahead_hand_case():
    maps = ph.new_maps((1,), SMALL)
    inner = ph.interior(maps)[0]
    inner[2, 3] = 0.6   # the cell itself: weight 4/12
    inner[2, 4] = 0.3   # one neighbour: 1/12
    inner[0, 0] = 1.0   # far away: no weight
    got = ph.look_ahead(maps, np.array([0]), np.array([[[3, 2]]]), SMALL)
    assert got[0, 0] == pytest.approx((4 * 0.6 + 0.3) / 12, rel=1e-6)


def test_patch_read_and_merge_match_a_naive_loop_with_duplicates():
    rng = np.random.default_rng(11)
    maps = ph.new_maps((4,), GRID)
    ph.interior(maps)[...] = rng.random((4, 60, 60)).astype(np.float32) * 0.5
    before = ph.interior(maps).copy()
    targets = np.array([0, 0, 1, 3, 3, 3])
    centres = np.array([[0, 0], [1, 1], [59, 30], [10, 10], [11, 10], [12, 12]])
    patches = rng.random((6, 5, 5)).astype(np.float32)
    ph.merge_patches(maps, targets, centres, patches, GRID)
    ref = before.copy()
    for t, (cx, cy), patch in zip(targets, centres, patches, strict=True):
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                x, y = cx + dx, cy + dy
                if 0 <= x < 60 and 0 <= y < 60:
                    ref[t, y, x] = max(ref[t, y, x], patch[dy + 2, dx + 2])
    assert np.array_equal(ph.interior(maps), ref)
    read = ph.read_patch(maps, targets, centres, 5, GRID)
    for i, (t, (cx, cy)) in enumerate(zip(targets, centres, strict=True)):
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                x, y = cx + dx, cy + dy
                want = ref[t, y, x] if 0 <= x < 60 and 0 <= y < 60 else 0.0
                assert read[i, dy + 2, dx + 2] == want


def test_a_patch_with_garbage_off_the_grid_never_enters_the_grid():
    maps = ph.new_maps((1,), SMALL)
    patch = np.full((1, 5, 5), 0.25, np.float32)
    ph.merge_patches(maps, np.array([0]), np.array([[0, 0]]), patch, SMALL)
    inner = ph.interior(maps)[0]
    assert np.count_nonzero(inner) == 9  # only the 3x3 in-grid quarter of the patch
    ph.evaporate_diffuse(maps, ph.PheromoneParams(evaporation=0.0, diffusion=0.0), 1)
    assert np.count_nonzero(ph.interior(maps)[0]) == 9


def test_whole_map_merge_is_elementwise_max():
    rng = np.random.default_rng(2)
    maps = ph.new_maps((2,), SMALL)
    ph.interior(maps)[...] = rng.random((2, 5, 7))
    other = rng.random((1, 5, 7)).astype(np.float32)
    want = np.maximum(ph.interior(maps)[1], other[0])
    ph.merge_whole(maps, np.array([1]), other)
    assert np.array_equal(ph.interior(maps)[1], want)


def test_patch_size_must_be_odd():
    with pytest.raises(ValueError, match="odd"):
        ph.read_patch(ph.new_maps((1,), SMALL), np.array([0]), np.array([[2, 2]]), 4, SMALL)


def test_look_ahead_sums_in_its_documented_order_to_the_last_bit():
    # P' is the float64 sum of the nine terms, rows from south, cells from west, the centre
    # counted 4 times, divided by 12 once (docs/models.md): the same bits on every machine.
    rng = np.random.default_rng(11)
    maps = ph.new_maps((1,), SMALL)
    ph.interior(maps)[0] = rng.random((5, 7)).astype(np.float32)
    inner = ph.interior(maps)[0].astype(np.float64)
    for x, y in [(3, 2), (1, 1), (5, 3)]:
        total = 0.0
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                v = inner[y + dy, x + dx]
                total += 4.0 * v if dx == dy == 0 else v
        got = ph.look_ahead(maps, np.array([0]), np.array([[[x, y]]]), SMALL)[0, 0]
        assert got == total / 12.0


def test_merges_refuse_a_which_of_another_length_and_a_map_of_another_grid():
    maps = ph.new_maps((2,), SMALL)
    patches = np.zeros((2, 3, 3), np.float32)
    with pytest.raises(ValueError, match="which differ in length"):
        ph.merge_patches(maps, np.array([0, 1]), np.array([[1, 1], [2, 2]]), patches, SMALL,
                         which=np.array([0]))
    with pytest.raises(ValueError, match="which differ in length"):
        ph.merge_whole(maps, np.array([0, 1]), np.zeros((1, 5, 7), np.float32),
                       which=np.array([0, 0, 0]))
    with pytest.raises(ValueError, match="do not fit the grid"):
        ph.merge_whole(maps, np.array([0]), np.zeros((1, 4, 7), np.float32))
