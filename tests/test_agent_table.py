"""The neighbour table of core.agent (the one table batch and live use): one slot per UAV
id, expiry, stale and duplicate hellos, self, unknown ids, a restarted sender."""

import dataclasses

import numpy as np
import pytest

from cap_companion.companion import hello_batch
from cap_companion.core import draws, radio
from cap_companion.core.agent import Agents
from cap_companion.core.collision import escape_waypoints, velocity_enu_m_s
from cap_companion.core.mobility import CapModel
from cap_companion.core.params import HelloParams, SwarmParams
from cap_companion.hello import Hello


def agents(own_id: int = 0, n_slots: int = 3) -> Agents:
    return Agents(SwarmParams(), CapModel(2.0), 20.0, n_slots, np.array([own_id]),
                  np.array([draws.run_key(1)]), np.array([[3000.0, 300.0]]))


def hello(uav_id: int, seq: int, t_s: float, **kw) -> Hello:
    fields = dict(
        uav_id=uav_id, seq=seq, t_s=t_s, pos_enu_m=(100.0 * uav_id, 50.0), alt_m=100.0,
        heading_deg=90.0, speed_m_s=20.0, next_wp_enu_m=(100.0 * uav_id + 200.0, 50.0),
        patch_center=(uav_id, 0), patch=np.zeros((5, 5), np.float32))
    fields.update(kw)
    return Hello(**fields)


def receive(ag: Agents, *hellos: Hello) -> list[bool]:
    return ag.receive(np.zeros(len(hellos), np.int64), hello_batch(list(hellos))).tolist()


def test_never_heard_slots_are_invalid_and_a_hello_fills_its_sender_slot():
    ag = agents()
    assert not ag.neighbor_valid(np.array([0]), 10.0).any()
    assert receive(ag, hello(2, 0, 10.0, heading_deg=90.0, speed_m_s=21.5)) == [True]
    assert ag.neighbor_valid(np.array([0]), 11.0)[0].tolist() == [False, False, True]
    assert ag.nbr_pos[0, 2].tolist() == [200.0, 50.0]
    assert ag.nbr_wp[0, 2].tolist() == [400.0, 50.0]
    assert np.allclose(ag.nbr_vel[0, 2], [21.5, 0.0])
    assert ag.nbr_stamp[0, 2] == 10.0  # the sender's time, not the receive time


def test_expiry_is_the_batch_rule_at_the_boundary():
    ag = agents()
    receive(ag, hello(1, 0, 10.1))
    for now in (10.1, 16.0, 16.1, 30.0):
        assert bool(ag.neighbor_valid(np.array([0]), now)[0, 1]) == (now - 6.0 <= 10.1), now


def test_stale_duplicate_own_and_unknown_hellos_are_refused():
    ag = agents(own_id=1)
    assert receive(ag, hello(0, 5, 10.0)) == [True]
    assert receive(ag, hello(0, 5, 10.0, pos_enu_m=(9.0, 9.0)),  # duplicate
                   hello(0, 4, 8.0, pos_enu_m=(9.0, 9.0)),  # late and older
                   hello(1, 0, 10.0),  # our own
                   hello(3, 0, 10.0)) == [False] * 4  # swarm of 3: ids 0..2
    assert ag.nbr_pos[0, 0].tolist() == [0.0, 50.0]
    assert receive(ag, hello(0, 6, 12.0)) == [True]


def test_a_restarted_sender_rejoins_at_once():
    # Its seq starts again at 0 while the vehicle clock runs on: ordered by time first.
    ag = agents()
    receive(ag, hello(1, 400, 800.0))
    assert receive(ag, hello(1, 0, 830.0, pos_enu_m=(7.0, 7.0))) == [True]
    assert ag.nbr_pos[0, 1].tolist() == [7.0, 7.0]


def test_patches_merge_by_max_into_the_receivers_map():
    ag = agents()
    patch = np.zeros((5, 5), np.float32)
    patch[2, 2] = 0.7
    receive(ag, hello(1, 0, 1.0, patch_center=(10, 10), patch=patch))
    assert ag.maps[0, 11, 11] == np.float32(0.7)


def test_the_core_refuses_what_no_real_uav_could_send_or_fly():
    # Called without the codec: the core guards its own inputs (docs/models.md).
    import dataclasses

    import pytest

    from cap_companion.core import pheromone

    ag = agents()
    batch = hello_batch([hello(1, 0, 10.0)])
    for bad in (2.0, np.inf, np.nan, -0.5):
        patch = batch.patch.copy()
        patch[0, 2, 2] = bad
        with pytest.raises(ValueError, match="not a pheromone level"):
            ag.receive(np.zeros(1, np.int64), dataclasses.replace(batch, patch=patch))
    for name in ("pos_enu_m", "next_wp_enu_m"):
        value = getattr(batch, name).copy()
        value[0, 0] = np.inf
        with pytest.raises(ValueError, match=f"hello {name}"):
            ag.receive(np.zeros(1, np.int64), dataclasses.replace(batch, **{name: value}))
    with pytest.raises(ValueError, match="hello t_s"):
        ag.receive(np.zeros(1, np.int64), dataclasses.replace(batch, t_s=np.array([np.nan])))
    assert not ag.neighbor_valid(np.array([0]), 10.0).any()  # nothing refused got in
    assert pheromone.interior(ag.maps).max() <= 1.0
    with pytest.raises(ValueError, match="pos_enu_m"):
        ag.move(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match="pos_enu_m"):
        ag.decide(1.0, np.array([[0.0, np.inf]]), np.array([0.0]))
    with pytest.raises(ValueError, match="merge_whole"):
        pheromone.merge_whole(ag.maps, np.array([0]),
                              np.full((1, 60, 60), 2.0, np.float32))


def _swarms(n_runs: int = 3, n: int = 6) -> Agents:
    """n_runs swarms of n UAVs, clustered so that hellos reach some UAVs and not others,
    some near the grid's corner (patches partly off the map)."""
    rng = np.random.default_rng(5)
    pos = np.concatenate([rng.uniform(0, 1500, (n, 2)) for _ in range(n_runs)])
    keys = np.repeat([draws.run_key(s) for s in range(n_runs)], n)
    return Agents(SwarmParams(), CapModel(2.0), 20.0, n, np.tile(np.arange(n), n_runs),
                  keys, pos)


def test_one_compiled_exchange_equals_compose_links_and_receive():
    """Agents.exchange (a compiled hello round without a tick) leaves maps, tables and
    seqs exactly as compose, radio.links and receive do one after the other, round after
    round; a sender that receives in the same round sends its map as it was before."""
    composed, fused = _swarms(), _swarms()
    rng = np.random.default_rng(9)
    b, n, tx_m = composed.B, composed.n_slots, 600.0
    maps = np.random.default_rng(9).uniform(0, 1, composed.maps.shape).astype(np.float32) ** 4
    composed.maps[:] = maps  # different maps, so that merges change something
    fused.maps[:] = maps
    pos = rng.uniform(0, 1500, (b, 2))
    course, speed = rng.uniform(0, 360, b), rng.uniform(15, 25, b)
    for t_s in (2.0, 3.0, 4.0, 4.0):  # the last round repeats a time: duplicates by seq
        senders = np.sort(rng.choice(b, b // 2, replace=False))
        hellos = composed.compose(senders, t_s, pos[senders], course[senders], speed[senders])
        s_idx, receivers = radio.links(pos, senders, n, tx_m)
        composed.receive(receivers, hellos, s_idx, checked=True)
        delivered = fused.exchange(senders, t_s, pos, course, speed, tx_m)
        assert delivered.tolist() == np.bincount(s_idx, minlength=len(senders)).tolist()
        assert delivered.sum() > 0 and (delivered == 0).any()  # some in range, some not
        for name in ("maps", "hello_seq", "nbr_stamp", "nbr_seq", "nbr_pos", "nbr_wp",
                     "nbr_heading", "nbr_vel"):
            np.testing.assert_array_equal(getattr(fused, name), getattr(composed, name),
                                          err_msg=name)
        pos += rng.uniform(-100, 100, (b, 2))
    assert (composed.nbr_stamp > -np.inf).any()


def test_tick_and_exchange_equals_tick_then_the_hello_round():
    """Agents.tick_and_exchange (the batch's tick: each swarm's maps stepped, then its hellos
    exchanged while in cache, the collision check first) leaves maps, tables, waypoints and
    escapes exactly as tick, then compose, radio.links and receive of hello_rows()."""
    stepwise, fused = _swarms(), _swarms()
    rng = np.random.default_rng(11)
    b, n, tx_m = stepwise.B, stepwise.n_slots, 600.0
    # ** 40: a quarter of the cells below 2**-80, where the flush of every 4th step (by
    # tick index) changes values.
    maps = rng.uniform(0, 1, stepwise.maps.shape).astype(np.float32) ** 40
    stepwise.maps[:] = maps
    fused.maps[:] = maps
    # Close together, so that collision avoidance fires on what the hellos brought.
    pos = rng.uniform(0, 400, (b, 2))
    escapes = 0
    for tick in range(8):
        t_s = float(tick)
        course, speed = rng.uniform(0, 360, b), rng.uniform(15, 25, b)
        vel = np.stack([speed * np.sin(np.radians(course)),
                        speed * np.cos(np.radians(course))], axis=1)
        escaped = stepwise.tick(t_s, pos, vel)
        senders = stepwise.hello_rows()
        hellos = stepwise.compose(senders, t_s, pos[senders], course[senders], speed[senders])
        s_idx, receivers = radio.links(pos, senders, n, tx_m)
        stepwise.receive(receivers, hellos, s_idx, checked=True)
        escaped_f, senders_f, delivered = fused.tick_and_exchange(t_s, pos, vel, course, speed,
                                                                  tx_m)
        assert escaped_f.tolist() == escaped.tolist()
        assert senders_f.tolist() == senders.tolist()
        assert delivered.tolist() == np.bincount(s_idx, minlength=len(senders)).tolist()
        for name in ("maps", "hello_seq", "nbr_stamp", "nbr_seq", "nbr_pos", "nbr_wp",
                     "nbr_heading", "nbr_vel", "waypoint", "wp_cell", "origin", "t_decided",
                     "escapes", "tick_index"):
            np.testing.assert_array_equal(getattr(fused, name), getattr(stepwise, name),
                                          err_msg=f"{name} after tick {tick}")
        escapes += len(escaped)
        pos = pos + vel
        stepwise.move(pos)
        fused.move(pos)
    assert escapes > 0 and (stepwise.maps != maps).any()


def test_a_tick_escapes_as_escape_waypoints_of_its_table_says():
    """The compiled collision pass of a tick gives the rows, escape waypoints (kept on the
    map) and bookkeeping that collision.escape_waypoints gives on the same table."""
    ag = _swarms()
    rng = np.random.default_rng(4)
    b, n = ag.B, ag.n_slots
    pos = rng.uniform(-50, 400, (b, 2))  # close, some just off the map's corner
    course, speed = rng.uniform(0, 360, b), rng.uniform(15, 25, b)
    vel = velocity_enu_m_s(course, speed)
    senders = np.arange(b)
    s_idx, receivers = radio.links(pos, senders, n, 600.0)
    ag.receive(receivers, ag.compose(senders, 9.0, pos, course, speed), s_idx, checked=True)
    pos = pos + rng.uniform(-30, 30, (b, 2))
    t_s = 10.0
    # Every other row's entries are older than the neighbour timeout: they must not count.
    heard_all = ag.nbr_stamp > -np.inf
    ag.nbr_stamp[::2] -= ag.swarm.hello.neighbor_timeout_s + 1.0
    if_all_valid = escape_waypoints(pos, vel, ag.nbr_pos, ag.nbr_vel, t_s - ag.nbr_stamp,
                                    heard_all & ag.not_self, ag.escape_m,
                                    ag.swarm.collision, ag.swarm.grid)[0]
    want, escape = escape_waypoints(pos, vel, ag.nbr_pos, ag.nbr_vel, t_s - ag.nbr_stamp,
                                    ag.neighbor_valid(ag.rows, t_s), ag.escape_m,
                                    ag.swarm.collision, ag.swarm.grid)
    before = ag.waypoint.copy()
    rows = ag._avoid_collisions(t_s, pos, vel)
    assert rows.tolist() == np.nonzero(want)[0].tolist() and 0 < len(rows) < b
    assert (if_all_valid != want).any()  # the stale entries would have made escapes
    np.testing.assert_array_equal(ag.waypoint[rows], escape[rows])
    assert (escape[rows] > 0).all()  # kept on the map
    np.testing.assert_array_equal(np.delete(ag.waypoint, rows, 0), np.delete(before, rows, 0))
    np.testing.assert_array_equal(ag.wp_cell[rows], (escape[rows] // 100).astype(np.int64))
    np.testing.assert_array_equal(ag.origin[rows], pos[rows])
    assert (ag.t_decided[rows] == t_s).all() and ag.escapes.sum() == len(rows)


def test_exchange_refuses_senders_out_of_order_and_a_whole_map_exchange():
    ag = _swarms()
    with pytest.raises(ValueError, match="ascending"):
        ag.exchange(np.array([3, 1]), 1.0, np.zeros((ag.B, 2)), np.zeros(ag.B),
                    np.zeros(ag.B), 600.0)
    swarm = dataclasses.replace(SwarmParams(),
                                hello=dataclasses.replace(HelloParams(), patch_cells=0))
    whole = Agents(swarm, CapModel(2.0), 20.0, 2, np.arange(2),
                   np.repeat(draws.run_key(1), 2), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="positive odd number"):
        whole.exchange(np.array([0]), 1.0, np.zeros((2, 2)), np.zeros(2), np.zeros(2), 600.0)
