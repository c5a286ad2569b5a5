"""Simulated radio: range by true position, keyed loss identical to the batch, delay line."""

import dataclasses

import numpy as np
import pytest

from cap_companion.batch.world import Scenario, World
from cap_companion.core import draws
from cap_companion.core.mobility import CapModel
from cap_companion.hello import Hello
from cap_companion.radio import DelayLine, RadioModel, loss_draw


def hello_at(pos, uav_id=0, seq=0) -> Hello:
    return Hello(uav_id=uav_id, seq=seq, t_s=0.0, pos_enu_m=pos, alt_m=100.0, heading_deg=0.0,
                 speed_m_s=20.0, next_wp_enu_m=pos, patch_center=(0, 0),
                 patch=np.zeros((1, 1), np.float32))


def test_range_is_inclusive_at_tx():
    radio = RadioModel(tx_m=1000.0)
    assert radio.deliver((0.0, 0.0), hello_at((1000.0, 0.0)), draw_u=0.5)
    assert radio.deliver((0.0, 0.0), hello_at((600.0, 800.0)), draw_u=0.5)
    assert not radio.deliver((0.0, 0.0), hello_at((1000.0000001, 0.0)), draw_u=0.5)
    assert not radio.deliver((0.0, 0.0), hello_at((800.0, 600.1)), draw_u=0.5)


def test_loss_drops_when_the_draw_is_below_the_probability():
    radio = RadioModel(tx_m=1000.0, loss_probability=0.25)
    near = hello_at((10.0, 0.0))
    assert not radio.deliver((0.0, 0.0), near, draw_u=0.2499)
    assert radio.deliver((0.0, 0.0), near, draw_u=0.25)
    assert RadioModel(loss_probability=0.0).deliver((0.0, 0.0), near, draw_u=0.0)
    assert not RadioModel(loss_probability=1.0).deliver((0.0, 0.0), near, draw_u=0.9999)


def test_disabled_model_delivers_everything_immediately():
    radio = RadioModel(tx_m=10.0, loss_probability=1.0, delay_s=3.0, enabled=False)
    assert radio.deliver((0.0, 0.0), hello_at((5000.0, 0.0)), draw_u=0.0)
    assert radio.arrival_s(7.0) == 7.0
    assert RadioModel(delay_s=3.0).arrival_s(7.0) == 10.0


def test_loss_draw_is_the_batch_formula():
    key = draws.run_key(11)
    u = loss_draw(key, sender_id=3, receiver_id=5, n_uavs=8, seq=17)
    assert u == float(draws.uniform(key, draws.STREAM_HELLO_LOSS, 3 * 8 + 5, 17))
    with pytest.raises(ValueError, match="receiver_id"):
        loss_draw(key, 3, 8, 8, 0)


@pytest.mark.parametrize("seed", [3, 4])
def test_live_radio_loses_exactly_the_hellos_the_batch_loses(seed):
    n, tx, p = 6, 1000.0, 0.4
    scenario = Scenario(model=CapModel(beta=2.0), n_uavs=n, duration_s=10.0,
                        hello_loss_probability=p)
    world = World(scenario, [seed])
    # Spread the swarm so that some pairs are out of range and some sit exactly at Tx.
    pos = np.array([[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0], [400.0, 300.0],
                    [2500.0, 0.0], [0.0, 1000.0]])
    world.vehicles = dataclasses.replace(world.vehicles, pos_enu_m=pos.copy())
    radio = RadioModel(tx_m=tx, loss_probability=p)
    key = draws.run_key(seed)
    lost = delivered = 0
    for seq in range(12):
        t = 2.0 * (seq + 1)
        world._hello(np.arange(n), t)  # every UAV sends its hello number `seq`
        batch = world.nbr_stamp[:, :] == t  # [receiver, sender] refreshed now
        for s in range(n):
            for r in range(n):
                if r == s:
                    continue
                live = radio.deliver(pos[r], hello_at(tuple(pos[s]), s, seq),
                                     loss_draw(key, s, r, n, seq))
                assert live == bool(batch[r, s]), (seq, s, r)
                delivered += live
                lost += radio.in_range(pos[r], pos[s]) and not live
    assert lost > 10 and delivered > 10  # both outcomes were exercised


def test_delay_line_releases_in_arrival_order():
    line: DelayLine[str] = DelayLine()
    line.push("b", 2.0)
    line.push("a", 1.0)
    line.push("b2", 2.0)
    assert len(line) == 3 and line.next_due_s() == 1.0
    assert line.pop_due(0.5) == []
    assert line.pop_due(2.0) == ["a", "b", "b2"]  # ties keep push order
    assert line.pop_due(99.0) == [] and line.next_due_s() is None
    with pytest.raises(ValueError, match="finite"):
        line.push("x", float("nan"))


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"tx_m": 0.0}, "tx_m"), ({"loss_probability": 1.5}, "loss_probability"),
     ({"delay_s": -1.0}, "delay_s")],
)
def test_bad_parameters_name_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        RadioModel(**kw)


def test_batch_links_are_every_pair_in_range_receiver_by_receiver_and_refuse_unsorted_senders():
    from cap_companion.core import radio as core_radio

    rng = np.random.default_rng(5)
    n, runs, tx = 7, 3, 1000.0
    pos = rng.uniform(0.0, 1800.0, size=(runs * n, 2))
    senders = np.array([0, 2, 3, 8, 13, 15, 19, 20])
    s_idx, receivers = core_radio.links(pos, senders, n, tx)
    pairs = list(zip(senders[s_idx].tolist(), receivers.tolist(), strict=True))
    expected = sorted(
        ((int(s), r) for s in senders for r in range((s // n) * n, (s // n + 1) * n)
         if r != s and np.sum((pos[s] - pos[r]) ** 2) <= tx * tx),
        key=lambda p: (p[1] // n, p[1], p[0]))
    assert pairs == expected and len(pairs) > 10
    with pytest.raises(ValueError, match="ascending"):
        core_radio.links(pos, senders[::-1], n, tx)
