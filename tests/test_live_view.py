"""The live view's per-UAV pheromone maps: the status-line encoding, and a real Foxglove
WebSocket client that picks one UAV's map by subscribing to its topic. (The whole live path,
real companions through `cap-swarm run --foxglove`, is in test_replay_tools.py.)"""

from __future__ import annotations

import asyncio
import base64
import json
import threading

import numpy as np
import pytest

from cap_companion import status_map
from cap_companion.adapters.foxglove_live import LiveView
from cap_companion.live_config import load_live_config
from cap_companion.live_view import SwarmPublisher
from sim_vehicle.testing import wait_for
from tests.test_live_swarm import _config
from tests.test_replay_tools import _foxglove_messages


def _map(seed: int, shape=(60, 60)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    values = (rng.random(shape) ** 6).astype(np.float32)  # mostly low, as a real map
    values[7, 11] = 1.0  # a fresh deposit
    return values


def test_status_map_round_trip_is_within_half_a_level_and_exact_at_0_and_1():
    values = _map(1)
    values[0, :5] = 0.0
    enc = status_map.encode_map(values)
    back = status_map.decode_map(json.loads(json.dumps(enc)))
    assert back.shape == values.shape and back.dtype == np.float32
    assert np.abs(back - values).max() <= 0.5 / status_map.LEVELS + 1e-7
    assert back[7, 11] == 1.0 and (back[0, :5] == 0.0).all()
    # Rows stay rows (south first), not transposed.
    tall = status_map.decode_map(status_map.encode_map(np.zeros((3, 5))))
    assert tall.shape == (3, 5)


@pytest.mark.parametrize(("bad", "why"), [
    ({"shape": [2, 2], "data": ""}, "status-line map"),
    ({"shape": [2, 2], "encoding": status_map.ENCODING, "data": "!!"}, "cannot be decoded"),
    ({"shape": [3, 3], "encoding": status_map.ENCODING,
      "data": status_map.encode_map(np.zeros((2, 2)))["data"]}, "4 cells for shape 3 x 3"),
])
def test_a_bad_status_line_map_is_refused_with_the_reason(bad, why):
    with pytest.raises(ValueError, match=why):
        status_map.decode_map(bad)


def test_encode_map_refuses_a_map_that_is_not_2d():
    with pytest.raises(ValueError, match="2-D"):
        status_map.encode_map(np.zeros(5))


def test_a_client_gets_the_map_of_the_uav_it_subscribes_to_and_no_other_is_sent(tmp_path):
    cfg = load_live_config(_config(tmp_path, n_uavs=3))
    view = LiveView("127.0.0.1", 0)
    pub = SwarmPublisher(view, cfg, anchor_ns=1_700_000_000 * 10**9)
    maps = {k: _map(k) for k in range(3)}
    latest = {k: {"uav": k, "t_s": 100.0 + k, "phase": "SEARCH", "pos": [750.0, 1150.0],
                  "map": status_map.encode_map(maps[k])} for k in range(3)}
    counts = np.zeros((cfg.swarm.grid.n_cells_y, cfg.swarm.grid.n_cells_x))
    stop = threading.Event()

    def frames() -> None:
        while not stop.wait(0.05):
            pub.publish(latest, counts, 0.0)

    feeder = threading.Thread(target=frames, daemon=True)
    try:
        for k in range(3):  # every UAV's map is advertised before any is sent
            assert not view.subscribed(f"/uav{k}/pheromone")
        feeder.start()
        schemas, got = asyncio.run(_foxglove_messages(
            f"ws://127.0.0.1:{view.port}", {"/uav1/pheromone"}, 3, 30))
        assert schemas["/uav1/pheromone"] == "foxglove.Grid"
        assert len(got["/uav1/pheromone"]) >= 3
        log_time, grid = got["/uav1/pheromone"][0]
        assert log_time == 1_700_000_000 * 10**9 + 101 * 10**9  # UAV 1's own vehicle time
        values = np.frombuffer(base64.b64decode(grid["data"]), "<f4")
        values = values.reshape(-1, grid["column_count"])
        assert np.abs(values - maps[1]).max() <= 0.5 / status_map.LEVELS + 1e-7
        assert grid["frame_id"] == "enu" and grid["fields"][0]["name"] == "pheromone"
        # Nobody asked for UAV 0's or 2's: they were never decoded nor sent.
        assert set(pub.maps_sent) == {1}
        # The client gone, nothing is sent for anybody.
        wait_for(lambda: not view.subscribed("/uav1/pheromone"), 10, "the unsubscription")
        before = dict(pub.maps_sent)
        n = pub.published
        wait_for(lambda: pub.published >= n + 3, 10, "three more frames")
        assert pub.maps_sent == before
    finally:
        stop.set()
        feeder.join(5)
        view.close()


def test_every_topic_is_advertised_before_the_first_frame(tmp_path):
    """A client that connects before the swarm's first frame is offered every topic at
    once. A topic made later, while the client is connected, was a race in the SDK: its
    subscription could be refused ("Unknown channel ID") and the topic never arrived (seen
    once in CI, for /uav0/gps; 7 of 100 trials of the publisher on a loaded host)."""
    import websockets

    cfg = load_live_config(_config(tmp_path, n_uavs=3))
    topics = SwarmPublisher.topics(cfg.n_uavs)
    view = LiveView("127.0.0.1", 0, channels=topics)
    SwarmPublisher(view, cfg, anchor_ns=1_700_000_000 * 10**9)  # no frame published

    async def offered() -> set[str]:
        seen: set[str] = set()
        async with websockets.connect(f"ws://127.0.0.1:{view.port}",
                                      subprotocols=["foxglove.sdk.v1"]) as ws:
            while len(seen) < len(topics):
                d = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if d["op"] == "advertise":
                    seen.update(ch["topic"] for ch in d["channels"])
        return seen

    try:
        seen = asyncio.run(offered())
    finally:
        view.close()
    assert {f"/uav{k}/gps" for k in range(3)} | {"/swarm/uavs", "/swarm/links",
                                                 "/swarm/coverage", "/swarm/metrics"} <= seen
    assert seen == {t for t, _, _ in topics}
