"""The neighbour table of core.agent (the one table batch and live use): one slot per UAV
id, expiry, stale and duplicate hellos, self, unknown ids, a restarted sender."""

import numpy as np

from cap_companion.companion import hello_batch
from cap_companion.core import draws
from cap_companion.core.agent import Agents
from cap_companion.core.mobility import CapModel
from cap_companion.core.params import SwarmParams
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
