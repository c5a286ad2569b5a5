import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cap_companion.core import pheromone as ph
from cap_companion.core import rossler
from cap_companion.core.grid import GridSpec, cell_center_m
from cap_companion.core.mobility import (
    Cacoc2Model,
    CapModel,
    Decision,
    DecisionRules,
    Observation,
    RepelModel,
    Timing,
    decide,
    decision_due,
)
from cap_companion.core.params import SwarmParams
from tests import naive

GRID = GridSpec()
RULES = DecisionRules(grid=GRID, tx_m=1000.0, hop_cells=1)


def observe(pos, heading, maps, nbr_wp=None, nbr_pos=None, nbr_heading=None, draw=0.0,
            chaos=0):
    pos = np.atleast_2d(np.asarray(pos, float))
    b = len(pos)
    m = 0 if nbr_wp is None else np.asarray(nbr_wp).shape[1]
    nbr_wp = np.zeros((b, m, 2)) if nbr_wp is None else np.asarray(nbr_wp, float)
    return Observation(
        pos_enu_m=pos,
        heading_deg=np.broadcast_to(np.asarray(heading, float), (b,)).copy(),
        maps=maps,
        map_index=np.arange(b),
        nbr_pos_enu_m=nbr_wp if nbr_pos is None else np.asarray(nbr_pos, float),
        nbr_next_wp_enu_m=nbr_wp,
        nbr_heading_deg=np.zeros((b, m)) if nbr_heading is None else np.asarray(nbr_heading),
        nbr_valid=np.ones((b, m), bool),
        tie_draw=np.broadcast_to(np.asarray(draw, float), (b,)).copy(),
        chaos_index=np.broadcast_to(np.asarray(chaos), (b,)).copy(),
    )


def test_cap_weights_follow_eqs_9_10_on_a_hand_case():
    maps = ph.new_maps((1,), GRID)
    inner = ph.interior(maps)[0]
    inner[31, 30] = 0.9   # the cell straight ahead (north) is heavily marked
    inner[30, 31] = 0.3   # the cell to the east lightly
    # UAV at the centre of cell (30, 30) heading north; one neighbour's next waypoint 700 m
    # to the east of the eastern candidate.
    east = cell_center_m(np.array([31, 30]), GRID)
    nbr = np.array([[[east[0] + 700.0, east[1]]]])
    obs = observe(cell_center_m(np.array([30, 30]), GRID), 0.0, maps, nbr_wp=nbr)
    d = decide(CapModel(beta=2.0), RULES, obs)
    cells = d.candidate_cells[0]
    assert cells.tolist() == [[29, 30], [29, 31], [30, 31], [31, 31], [31, 30]]
    for i, (x, y) in enumerate(cells):
        p_look = naive.look_ahead(inner, x, y)
        centre = cell_center_m(np.array([x, y]), GRID)
        k = naive.gamma(float(np.hypot(*(centre - nbr[0, 0]))), 1000.0)
        alpha = min(k / 2.0, 1.0)
        assert d.look_ahead[0, i] == pytest.approx(p_look)
        assert d.degree[0, i] == pytest.approx(k)
        assert d.alpha[0, i] == pytest.approx(alpha)
        assert d.weight[0, i] == pytest.approx(alpha * (1 - p_look))
    assert d.choice[0] == int(np.nanargmax(d.weight[0]))
    assert d.next_wp_enu_m[0].tolist() == cell_center_m(cells[d.choice[0]], GRID).tolist()


def test_alpha_saturates_at_one_when_k_reaches_beta():
    maps = ph.new_maps((1,), GRID)
    here = cell_center_m(np.array([30, 30]), GRID)
    nbr = np.repeat(here[None, None, :], 5, axis=1)  # five neighbours right here: K = 5
    d = decide(CapModel(beta=4.0), RULES, observe(here, 0.0, maps, nbr_wp=nbr))
    assert np.allclose(d.degree, 5.0) and np.allclose(d.alpha, 1.0)


def test_isolated_cap_uav_sees_all_weights_zero_and_the_draw_decides():
    maps = ph.new_maps((1,), GRID)
    here = cell_center_m(np.array([30, 30]), GRID)
    picks = {int(decide(CapModel(2.0), RULES, observe(here, 0.0, maps, draw=u)).choice[0])
             for u in (0.0, 0.25, 0.45, 0.65, 0.99)}
    assert picks == {0, 1, 2, 3, 4}


def test_repel_model_picks_the_minimum_look_ahead_pheromone():
    rng = np.random.default_rng(9)
    maps = ph.new_maps((20,), GRID)
    ph.interior(maps)[...] = rng.random((20, 60, 60))
    pos = rng.uniform(500, 5500, (20, 2))
    d = decide(RepelModel(), RULES, observe(pos, rng.uniform(0, 360, 20), maps))
    assert (d.choice == np.nanargmin(d.look_ahead, axis=1)).all()


def test_ties_are_broken_by_the_draw_only():
    maps = ph.new_maps((1,), GRID)
    here = cell_center_m(np.array([30, 30]), GRID)
    a = decide(RepelModel(), RULES, observe(here, 0.0, maps, draw=0.1)).choice[0]
    b = decide(RepelModel(), RULES, observe(here, 0.0, maps, draw=0.1)).choice[0]
    c = decide(RepelModel(), RULES, observe(here, 0.0, maps, draw=0.9)).choice[0]
    assert a == b == 0 and c == 4


def _random_obs(seed: int, b: int):
    rng = np.random.default_rng(seed)
    maps = ph.new_maps((b,), GRID)
    ph.interior(maps)[...] = (rng.random((b, 60, 60)) < 0.3) * rng.random((b, 60, 60))
    # Many UAVs near edges and corners, some off the map (a fixed-wing turning at the
    # border can be several hundred metres out when it decides).
    layouts = [rng.uniform(-40, 6040, (b, 2)), rng.uniform(0, 120, (b, 2)),
               6000 - rng.uniform(0, 120, (b, 2)), rng.uniform(-600, 6600, (b, 2))]
    pos = layouts[int(rng.integers(4))]
    m = 6
    nbr = rng.uniform(0, 6000, (b, m, 2))
    obs = Observation(
        pos_enu_m=pos, heading_deg=rng.uniform(0, 360, b), maps=maps, map_index=np.arange(b),
        nbr_pos_enu_m=nbr, nbr_next_wp_enu_m=rng.uniform(0, 6000, (b, m, 2)),
        nbr_heading_deg=rng.uniform(0, 360, (b, m)), nbr_valid=rng.random((b, m)) < 0.7,
        tie_draw=rng.random(b), chaos_index=rng.integers(0, 10**6, b))
    return obs


MODELS = [CapModel(0.5), CapModel(3.0), RepelModel(), Cacoc2Model(0.0), Cacoc2Model(0.9),
          Cacoc2Model(0.6, flock_force="centroid")]


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from(MODELS), st.sampled_from([1, 2, 4]))
def test_decide_only_ever_picks_a_legal_candidate_on_the_map(seed, model, hop):
    obs = _random_obs(seed, 12)
    rules = DecisionRules(grid=GRID, tx_m=1000.0, hop_cells=hop)
    d = decide(model, rules, obs)
    b = np.arange(12)
    assert d.valid[b, d.choice].all(), "chose a candidate off the map"
    assert ((d.next_cell >= 0) & (d.next_cell < 60)).all()
    assert np.isfinite(d.next_wp_enu_m).all()
    if not isinstance(model, Cacoc2Model):
        assert (d.next_cell == d.candidate_cells[b, d.choice]).all()


@pytest.mark.parametrize("model", MODELS, ids=lambda m: f"{m.name}-{m.param:g}")
def test_batched_decisions_equal_one_at_a_time(model):
    obs = _random_obs(123, 16)
    batched = decide(model, RULES, obs)
    for i in range(16):
        single = Observation(**{
            f: (getattr(obs, f) if f == "maps" else np.asarray(getattr(obs, f))[i:i + 1])
            for f in Observation.__dataclass_fields__})
        one = decide(model, RULES, single)
        assert one.choice[0] == batched.choice[i]
        assert np.array_equal(one.next_wp_enu_m[0], batched.next_wp_enu_m[i])
        assert np.array_equal(one.weight[0], batched.weight[i], equal_nan=True)


def test_a_uav_far_off_the_map_decides_from_the_nearest_cell_on_it():
    maps = ph.new_maps((1,), GRID)
    d = decide(CapModel(2.0), RULES, observe([[3450.0, -350.0]], 180.0, maps))
    assert d.base_cell[0].tolist() == [34, 0]
    assert d.valid[0, d.choice[0]] and 0 <= d.next_cell[0, 1] < 60


def test_a_uav_facing_a_corner_turns_back():
    maps = ph.new_maps((1,), GRID)
    corner = cell_center_m(np.array([59, 59]), GRID)
    d = decide(CapModel(2.0), RULES, observe(corner, 45.0, maps))
    assert d.valid[0].any() and d.heading_bin[0] == 5  # candidates around south-west
    assert d.next_cell[0].tolist() in ([59, 58], [58, 58], [58, 59])


def test_timing_is_the_papers_by_default_and_the_authors_on_request():
    t = Timing()
    assert (t.interval_s(20.0), t.hop(20.0, 100.0)) == (5.0, 1)
    assert (t.interval_s(40.0), t.hop(40.0, 100.0)) == (10.0, 4)
    assert Timing(hop_cells=2).hop(40.0, 100.0) == 2


def test_decision_is_due_on_entering_the_waypoint_cell_near_it_or_after_the_timeout():
    pos = np.array([[150.0, 150.0], [150.0, 150.0], [150.0, 150.0], [150.0, 150.0]])
    cell = np.array([[1, 1]] * 4)
    wp = np.array([[150.0, 150.0], [230.0, 150.0], [450.0, 150.0], [450.0, 150.0]])
    wp_cell = np.array([[1, 1], [2, 1], [4, 1], [4, 1]])
    due = decision_due(pos, cell, wp, wp_cell, np.array([1.0, 1.0, 1.0, 20.0]), 50.0, 15.0)
    assert due.tolist() == [True, False, False, True]
    due = decision_due(pos, cell, wp, wp_cell, np.zeros(4), 100.0, 15.0)
    assert due.tolist() == [True, True, False, False]


def test_bad_model_parameters_name_themselves():
    with pytest.raises(ValueError, match="beta"):
        CapModel(beta=0.0)
    with pytest.raises(ValueError, match="flock_weight"):
        Cacoc2Model(flock_weight=-1)
    with pytest.raises(ValueError, match="flock_force"):
        Cacoc2Model(flock_force="magnetism")


# --- CACOC / CACOC2 ----------------------------------------------------------------------

def test_rho_is_deterministic_bounded_and_aperiodic():
    seq = rossler.chaotic_sequence()
    again = rossler.chaotic_sequence.__wrapped__(rossler.RosslerParams())
    assert np.array_equal(seq, again)
    assert seq.min() == 0.0 and seq.max() == 1.0
    # No period up to 2000 anywhere in the first 20000 values.
    head = seq[:20000]
    for period in range(1, 2001):
        assert not np.allclose(head[period:], head[:-period], atol=1e-9)
    # Successive values follow the unimodal first-return map: far from a constant.
    assert np.std(np.diff(seq[:5000])) > 0.2


def test_cacoc_probabilities_prefer_low_pheromone():
    maps = ph.new_maps((1,), GRID)
    inner = ph.interior(maps)[0]
    inner[31, 29] = 0.6   # left (NW) cell
    inner[31, 30] = 0.3   # ahead (N)
    inner[31, 31] = 0.0   # right (NE)
    here = cell_center_m(np.array([30, 30]), GRID)
    d = decide(Cacoc2Model(0.0), RULES, observe(here, 0.0, maps))
    prob = d.weight[0, 1:4]
    assert np.allclose(prob, [(0.9 - 0.6) / 1.8, (0.9 - 0.3) / 1.8, 0.9 / 1.8])
    # rho falls in [0, P_L) -> left, [P_L, P_L + P_A) -> ahead, else right.
    rho = d.rho[0]
    want = 1 if rho < prob[0] else (2 if rho < prob[0] + prob[1] else 3)
    assert d.choice[0] == want
    assert d.chaos_index[0] == 1


def test_cacoc_with_f_zero_ignores_the_neighbours():
    obs = _random_obs(5, 10)
    plain = decide(Cacoc2Model(0.0), RULES, obs)
    moved = Observation(**{**obs.__dict__, "nbr_heading_deg": obs.nbr_heading_deg + 90.0,
                           "nbr_pos_enu_m": obs.nbr_pos_enu_m[:, ::-1]})
    again = decide(Cacoc2Model(0.0), RULES, moved)
    assert np.array_equal(plain.next_wp_enu_m, again.next_wp_enu_m)


def test_flocking_turns_the_flight_toward_the_neighbours_heading_more_with_larger_f():
    maps = ph.new_maps((1,), GRID)
    here = cell_center_m(np.array([30, 30]), GRID)
    nbr = (here + np.array([[300.0, 0.0], [0.0, 300.0]]))[None]
    offsets = []
    for f in (0.0, 0.3, 0.6, 0.9):
        d = decide(Cacoc2Model(f), RULES,
                   observe(here, 0.0, maps, nbr_wp=nbr, nbr_heading=[[90.0, 90.0]], chaos=7))
        v = d.next_wp_enu_m[0] - here
        offsets.append(abs((np.degrees(np.arctan2(v[0], v[1])) - 90.0 + 180) % 360 - 180))
    assert offsets == sorted(offsets, reverse=True) and offsets[-1] < offsets[0]


@pytest.mark.parametrize("model", [CapModel(2.0), RepelModel(), Cacoc2Model(0.6),
                                   Cacoc2Model(0.6, flock_force="centroid"), Cacoc2Model(0.0)],
                         ids=["cap", "repel", "cacoc2", "cacoc2-centroid", "cacoc"])
def test_agents_compiled_decision_is_mobility_decide_of_the_same_observation(model):
    # Agents decides CAP, repel and CACOC2 in one compiled pass over its own tables; replay decides
    # through mobility.decide on a logged Observation. Both must give the same decision, to
    # the last bit, on a state with mixed fresh, stale and own table entries.
    from cap_companion.core import draws, pheromone
    from cap_companion.core.agent import Agents

    sw = SwarmParams()
    rng = np.random.default_rng(7)
    b, n_slots, t_s = 12, 6, 100.0
    pos = rng.uniform(-50.0, sw.grid.width_m + 50.0, size=(b, 2))  # some off the map
    ag = Agents(sw, model, 20.0, n_slots, np.arange(b) % n_slots,
                np.repeat(np.array([draws.run_key(3), draws.run_key(4)]), b // 2), pos)
    pheromone.interior(ag.maps)[:] = rng.random(pheromone.interior(ag.maps).shape)
    pheromone.interior(ag.maps)[:, ::7, ::5] = 0.25  # exact ties for the draw to break
    ag.nbr_wp[:] = pos[:, None, :] + rng.normal(0.0, 300.0, size=(b, n_slots, 2))
    ag.nbr_pos[:] = pos[:, None, :] + rng.normal(0.0, 300.0, size=(b, n_slots, 2))
    ag.nbr_heading[:] = rng.uniform(0.0, 360.0, size=(b, n_slots))
    ag.nbr_stamp[:] = rng.choice([t_s - 1.0, t_s - 50.0, -np.inf], size=(b, n_slots))
    ag.decisions[:] = rng.integers(0, 40, size=b)
    ag.t_decided[:] = -1e9  # every UAV is due
    before = ag.decisions.copy()
    course = rng.uniform(0.0, 360.0, size=b)
    expected = decide(model, ag.rules, ag._observe(t_s, np.arange(b), pos, course))
    rows, got = ag.decide(t_s, pos, course)
    assert rows.tolist() == list(range(b))
    for name in Decision.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), name)
    assert ag.waypoint.tolist() == expected.next_wp_enu_m.tolist()
    assert ag.wp_cell.tolist() == expected.next_cell.tolist()
    assert ag.chaos_index.tolist() == expected.chaos_index.tolist()
    assert (ag.decisions == before + 1).all()
