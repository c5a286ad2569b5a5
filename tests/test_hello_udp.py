"""Hello transport on real loopback sockets: multicast and unicast, in one process and across
OS processes, with malformed datagrams injected from a raw socket and a dead unicast peer.

Every test uses its own random multicast group, a free port and its own swarm id, so parallel
runs (another session's integration test on the default group) cannot cross-talk.
"""

import asyncio
import contextlib
import dataclasses
import json
import os
import random
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cap_companion.adapters.udp_hello import (
    HelloTransport,
    HelloTransportConfig,
    HelloTransportError,
    SyncReceiver,
    parse_endpoint,
)
from cap_companion.hello import MAX_DATAGRAM_BYTES, Hello, HelloInbox, encode
from sim_vehicle.testing import free_udp_port, multicast_group

TESTS_DIR = Path(__file__).resolve().parent
REPO_DIR = TESTS_DIR.parent
KEY = b"swarm test key, 32 bytes long!!!"
DEADLINE_S = 25.0  # generous: a loaded 2-core machine may start a Python process slowly


def multicast_config() -> HelloTransportConfig:
    return HelloTransportConfig(mode="multicast", group=multicast_group(), port=free_udp_port())


def unicast_configs(n: int, extra_peers: tuple[str, ...] = ()) -> list[HelloTransportConfig]:
    """n companions, each with its own port and the same shared peer list."""
    binds = [f"127.0.0.1:{free_udp_port()}" for _ in range(n)]
    peers = (*binds, *extra_peers)
    return [HelloTransportConfig(mode="unicast", bind=b, peers=peers) for b in binds]


def make_hello(uav_id: int, seq: int) -> Hello:
    rng = np.random.default_rng(uav_id * 1000 + seq)
    return Hello(uav_id=uav_id, seq=seq, t_s=2.0 * seq, pos_enu_m=(100.0 * uav_id, 0.0),
                 alt_m=100.0, heading_deg=0.0, speed_m_s=20.0, next_wp_enu_m=(0.0, 200.0),
                 patch_center=(uav_id, 0), patch=rng.random((5, 5), dtype=np.float32))


async def wait_until(predicate, timeout_s: float = 10.0) -> bool:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not predicate():
        if loop.time() > end:
            return False
        await asyncio.sleep(0.01)
    return True


class Node:
    """A transport plus the codec's inbox, as the companion will wire them."""

    def __init__(self, uav_id: int, swarm_id: int, key: bytes | None = KEY) -> None:
        self.uav_id, self.swarm_id, self.key = uav_id, swarm_id, key
        self.inbox = HelloInbox(swarm_id=swarm_id, own_id=uav_id, key=key)
        self.received: list[Hello] = []
        self.transport: HelloTransport | None = None
        self.seq = 0

    def on_datagram(self, data: bytes, source: tuple) -> None:
        hello = self.inbox.accept(data)
        if hello is not None:
            self.received.append(hello)

    async def open(self, config: HelloTransportConfig) -> "Node":
        self.transport = await HelloTransport.open(config, self.on_datagram)
        return self

    def send(self) -> int:
        data = encode(make_hello(self.uav_id, self.seq), swarm_id=self.swarm_id, key=self.key)
        self.seq += 1
        return self.transport.send(data)

    def heard(self) -> set[int]:
        return {h.uav_id for h in self.received}


@contextlib.asynccontextmanager
async def open_nodes(configs: list[HelloTransportConfig], swarm_id: int,
                     ids: list[int] | None = None):
    """Node ids[k] (default k) on configs[k]; every transport is closed however it ends."""
    nodes: list[Node] = []
    try:
        for k, config in enumerate(configs):
            nodes.append(await Node(k if ids is None else ids[k], swarm_id).open(config))
        yield nodes
    finally:
        for node in nodes:
            await node.transport.close()


# --- participants shared by the in-process and the multi-process tests --------------------


async def participate(config: HelloTransportConfig, own_id: int, all_ids: list[int],
                      swarm_id: int, grace_s: float = 1.5) -> dict:
    """Send a hello every 50 ms until every other id was heard, then `grace_s` more (so late
    starters hear this one too); give up at DEADLINE_S."""
    others = set(all_ids) - {own_id}
    loop = asyncio.get_running_loop()
    async with open_nodes([config], swarm_id, [own_id]) as (node,):
        start, done_at = loop.time(), None
        while loop.time() - start < DEADLINE_S:
            node.send()
            await asyncio.sleep(0.05)
            if done_at is None and node.heard() >= others:
                done_at = loop.time()
            if done_at is not None and loop.time() - done_at >= grace_s:
                break
        # Every hello must have arrived bit-exact, not merely decodable.
        exact = all(h == make_hello(h.uav_id, h.seq) for h in node.received)
        return {"id": own_id, "heard": sorted(node.heard()), "sent": node.seq, "exact": exact,
                "counts": node.inbox.counts, "stats": node.transport.stats.as_dict()}


def child_main() -> None:
    """Entry point of a child process: argv[1] is a JSON job, the result a JSON line."""
    job = json.loads(sys.argv[1])
    cfg = job["config"]
    cfg["peers"] = tuple(cfg["peers"])
    result = asyncio.run(participate(HelloTransportConfig(**cfg), job["id"], job["ids"],
                                     job["swarm"]))
    print(json.dumps(result), flush=True)


def spawn_child(config: HelloTransportConfig, own_id: int, ids: list[int],
                swarm: int) -> subprocess.Popen:
    job = json.dumps({"config": dataclasses.asdict(config), "id": own_id, "ids": ids,
                      "swarm": swarm})
    code = (f"import sys; sys.path.insert(0, {str(TESTS_DIR)!r}); "
            "import test_hello_udp; test_hello_udp.child_main()")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(REPO_DIR), os.environ.get("PYTHONPATH", "")) if p)}
    return subprocess.Popen([sys.executable, "-c", code, job], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO_DIR, env=env)


def collect(children: list[subprocess.Popen]) -> list[dict]:
    results = []
    for child in children:
        try:
            out, err = child.communicate(timeout=DEADLINE_S + 20)
        except subprocess.TimeoutExpired:
            child.kill()
            out, err = child.communicate()
        assert child.returncode == 0, f"child failed ({child.returncode}): {err[-2000:]}"
        results.append(json.loads(out.strip().splitlines()[-1]))
    return results


def assert_full_mesh(results: list[dict], ids: list[int], *, refused_ok: bool = False) -> None:
    for r in results:
        assert r["heard"] == sorted(set(ids) - {r["id"]}), r
        assert r["exact"], r
        assert r["counts"]["accepted"] >= len(ids) - 1
        st = r["stats"]
        assert st["receive_errors"] == 0, r
        # Unicast peers that start late refuse hellos until they bind: counted, not fatal.
        refused = st["errors_by_kind"].get("ECONNREFUSED", 0) if refused_ok else 0
        assert st["send_errors"] == refused, r


# --- multicast ----------------------------------------------------------------------------


def test_multicast_three_transports_in_one_process():
    async def main():
        config = multicast_config()
        swarm = random.getrandbits(32)
        async with open_nodes([config] * 3, swarm) as nodes:
            for node in nodes:
                assert node.send() == 1
            ok = await wait_until(lambda: all(len(n.received) == 2 for n in nodes))
            assert ok, [n.inbox.counts for n in nodes]
            for node in nodes:
                assert node.heard() == {0, 1, 2} - {node.uav_id}
                assert node.inbox.counts["own"] == 1  # looped back, dropped after decode
                assert node.received[0] == make_hello(node.received[0].uav_id, 0)
                assert node.transport.stats.datagrams_sent == 1
                assert node.transport.stats.datagrams_received == 3

    asyncio.run(main())


def test_multicast_whole_map_hello_crosses_loopback_bit_exact():
    async def main():
        config = multicast_config()
        swarm = random.getrandbits(32)
        async with open_nodes([config] * 2, swarm) as (rx, tx):
            whole = np.random.default_rng(5).random((60, 60), dtype=np.float32)
            hello = dataclasses.replace(make_hello(1, 0), patch=whole, whole_map=True)
            tx.transport.send(encode(hello, swarm_id=swarm, key=KEY))
            assert await wait_until(lambda: len(rx.received) == 1)
            assert rx.received[0] == hello

    asyncio.run(main())


def raw_multicast_sender(config: HelloTransportConfig) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    return s


def bad_datagrams(swarm: int) -> dict[str, bytes]:
    good = encode(make_hello(1, 0), swarm_id=swarm, key=KEY)
    tampered = bytearray(good)
    tampered[100] ^= 0xFF
    wrong_version = bytearray(good)
    wrong_version[4] = 9
    return {
        "bad_magic": b"\x00garbage\xff" * 7,
        "truncated": good[:60],
        "foreign_swarm": encode(make_hello(1, 0), swarm_id=(swarm + 1) % 2**32, key=KEY),
        "bad_mac": bytes(tampered),
        "missing_mac": encode(make_hello(1, 0), swarm_id=swarm),
        "bad_version": bytes(wrong_version),
        "oversized": b"CAPH" + bytes(MAX_DATAGRAM_BYTES),
        "length_mismatch": good + b"trailing",
    }


async def inject_and_check(rx: Node, send_raw) -> None:
    bad = bad_datagrams(rx.swarm_id)
    for data in bad.values():
        send_raw(data)
    good = make_hello(1, 0)
    send_raw(encode(good, swarm_id=rx.swarm_id, key=KEY))
    assert await wait_until(lambda: len(rx.received) == 1)
    assert rx.received == [good]
    for reason in bad:
        assert rx.inbox.counts[reason] == 1, (reason, rx.inbox.counts)
    assert rx.inbox.dropped == len(bad)
    assert rx.transport.stats.datagrams_received == len(bad) + 1


def test_multicast_malformed_datagrams_are_dropped_and_counted():
    async def main():
        config = multicast_config()
        async with open_nodes([config], random.getrandbits(32)) as (rx,):
            with contextlib.closing(raw_multicast_sender(config)) as raw:
                await inject_and_check(rx, lambda d: raw.sendto(d, (config.group, config.port)))

    asyncio.run(main())


def test_multicast_across_os_processes():
    config = multicast_config()
    swarm = random.getrandbits(32)
    ids = [0, 1, 2, 3]
    children = [spawn_child(config, k, ids, swarm) for k in ids[1:]]
    try:
        parent = asyncio.run(participate(config, 0, ids, swarm))
    finally:
        results = collect(children)
    assert_full_mesh([parent, *results], ids)


def test_sync_receiver_sees_transport_datagrams():
    async def main(config):
        async with open_nodes([config] * 2, 77) as (_, node):
            node.send()

    config = multicast_config()
    with SyncReceiver(config) as receiver:
        asyncio.run(main(config))
        got = receiver.recv(timeout_s=10.0)
        assert got is not None
        assert HelloInbox(swarm_id=77, own_id=0, key=KEY).accept(got[0]) == make_hello(1, 0)
        assert receiver.recv(timeout_s=0.05) is None


# --- unicast ------------------------------------------------------------------------------


def test_unicast_three_transports_in_one_process():
    async def main():
        configs = unicast_configs(3)
        swarm = random.getrandbits(32)
        async with open_nodes(configs, swarm) as nodes:
            for node, config in zip(nodes, configs, strict=True):
                # The shared peer list includes this node; it is skipped.
                assert config.bind not in node.transport.destinations
                assert len(node.transport.destinations) == 2
                assert node.send() == 2
            assert await wait_until(lambda: all(len(n.received) == 2 for n in nodes))
            for node in nodes:
                assert node.heard() == {0, 1, 2} - {node.uav_id}
                assert node.inbox.counts["own"] == 0

    asyncio.run(main())


def test_unicast_dead_peer_is_counted_and_never_blocks_the_others():
    async def main():
        dead = f"127.0.0.1:{free_udp_port()}"  # nobody listens: ICMP port unreachable
        configs = unicast_configs(2, extra_peers=(dead,))
        swarm = random.getrandbits(32)
        async with open_nodes(configs, swarm) as (a, b):
            n = 20
            for _ in range(n):
                a.send()
                await asyncio.sleep(0.01)  # let the ICMP errors come back between sends
            assert await wait_until(lambda: len(b.received) == n)
            assert [h.seq for h in b.received] == list(range(n))  # not one lost to the dead
            st = a.transport.stats
            assert st.send_errors_by_destination.get(dead, 0) >= 1, st
            assert set(st.send_errors_by_destination) == {dead}
            assert st.errors_by_kind.get("ECONNREFUSED", 0) == st.send_errors
            assert "Connection refused" in st.last_error

            # The peer comes back (a restarted companion): it receives again.
            host, _ = parse_endpoint(dead)
            revived = HelloTransportConfig(mode="unicast", bind=dead, peers=(configs[0].bind,))
            with SyncReceiver(revived) as receiver:
                got = None
                for _ in range(50):
                    a.send()
                    got = receiver.recv(timeout_s=0.2)
                    if got is not None:
                        break
                assert got is not None and got[1][0] == host

    asyncio.run(main())


def test_unicast_malformed_datagrams_are_dropped_and_counted():
    async def main():
        (config,) = unicast_configs(1)
        target = parse_endpoint(config.bind)
        async with open_nodes([config], random.getrandbits(32)) as (rx,):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
                await inject_and_check(rx, lambda d: raw.sendto(d, target))

    asyncio.run(main())


def test_unicast_across_os_processes():
    ids = [0, 1, 2]
    configs = unicast_configs(len(ids))
    swarm = random.getrandbits(32)
    children = [spawn_child(configs[k], k, ids, swarm) for k in ids[1:]]
    try:
        parent = asyncio.run(participate(configs[0], 0, ids, swarm))
    finally:
        results = collect(children)
    assert_full_mesh([parent, *results], ids, refused_ok=True)


# --- robustness and configuration ---------------------------------------------------------


def test_a_raising_callback_is_counted_and_reception_continues():
    async def main():
        config = multicast_config()
        seen: list[bytes] = []

        def on_datagram(data: bytes, source: tuple) -> None:
            seen.append(data)
            if len(seen) == 1:
                raise RuntimeError("handler bug")

        loop = asyncio.get_running_loop()
        reported: list[dict] = []
        loop.set_exception_handler(lambda _loop, ctx: reported.append(ctx))
        transport = await HelloTransport.open(config, on_datagram)
        try:
            transport.send(b"one")
            transport.send(b"two")
            assert await wait_until(lambda: len(seen) == 2)
            assert transport.stats.callback_errors == 1
            assert "handler bug" in transport.stats.last_error
            assert isinstance(reported[0]["exception"], RuntimeError)
        finally:
            await transport.close()
            await transport.close()  # idempotent
        with pytest.raises(RuntimeError, match="closed"):
            transport.send(b"x")

    asyncio.run(main())


def test_send_refuses_an_oversized_datagram():
    async def main():
        transport = await HelloTransport.open(multicast_config(), lambda d, s: None)
        try:
            with pytest.raises(ValueError, match="bytes"):
                transport.send(bytes(MAX_DATAGRAM_BYTES + 1))
        finally:
            await transport.close()

    asyncio.run(main())


def test_port_in_use_and_missing_interface_are_clear_errors():
    async def main():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            taken.bind(("127.0.0.1", 0))
            bind = f"127.0.0.1:{taken.getsockname()[1]}"
            with pytest.raises(HelloTransportError, match="cannot bind hello port"):
                await HelloTransport.open(
                    HelloTransportConfig(mode="unicast", bind=bind, peers=("127.0.0.1:9",)),
                    lambda d, s: None)
        # 192.0.2.123 (TEST-NET-1) is no address of this host: the join must fail loudly.
        config = dataclasses.replace(multicast_config(), interface="192.0.2.123")
        with pytest.raises(HelloTransportError, match="cannot join multicast"):
            await HelloTransport.open(config, lambda d, s: None)

    asyncio.run(main())


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"mode": "broadcast"}, "mode"),
        ({"group": "10.0.0.1"}, "not a multicast"),
        ({"group": "nonsense"}, "IPv4"),
        ({"port": 0}, "port"),
        ({"ttl": 256}, "ttl"),
        ({"mode": "unicast"}, "at least one peer"),
        ({"mode": "unicast", "peers": ("127.0.0.1",)}, "host:port"),
        ({"mode": "unicast", "peers": ("127.0.0.1:99999",)}, "port must be"),
        ({"mode": "unicast", "peers": ("127.0.0.1:x",)}, "not a number"),
        ({"mode": "unicast", "peers": [":5"]}, "tuple"),
        ({"bind": ":5"}, "no host"),
    ],
)
def test_bad_transport_config_names_the_problem(kw, match):
    with pytest.raises(ValueError, match=match):
        HelloTransportConfig(**kw)


@pytest.mark.parametrize("mode", ["multicast", "unicast"])
def test_a_transport_that_does_not_wake_hands_over_everything_when_asked(mode):
    # The companion's way: datagrams wait in the socket until its next step collects them,
    # all of them and in order, more than one read bound's worth included.
    async def main():
        if mode == "multicast":
            rx_config = tx_config = multicast_config()
        else:
            rx_config, tx_config = unicast_configs(2)
        seen: list[bytes] = []
        receiver = await HelloTransport.open(rx_config, lambda d, s: seen.append(d), wake=False)
        sender = await HelloTransport.open(tx_config, lambda d, s: None)
        try:
            count = 300  # above the 256 datagrams one read pass takes
            for i in range(count):
                sender.send(i.to_bytes(4, "little"))
            await asyncio.sleep(0.3)
            assert seen == []  # nothing ran: no wake-up
            assert receiver.receive_pending(max_passes=1) == 256  # a bounded call
            assert receiver.receive_pending() == count - 256
            assert [int.from_bytes(d, "little") for d in seen] == list(range(count))
            assert receiver.receive_pending() == 0
        finally:
            await sender.close()
            await receiver.close()
        assert receiver.receive_pending() == 0  # closed: nothing, no error

    asyncio.run(main())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_RXQ_OVFL is Linux's")
def test_datagrams_the_kernel_drops_on_a_full_buffer_are_counted():
    # A receive buffer far too small for a burst: what the kernel throws away is reported
    # (SO_RXQ_OVFL), so sent = received + dropped, nothing lost uncounted.
    async def main():
        rx_config = dataclasses.replace(multicast_config(), recv_buffer_bytes=4096)
        seen: list[bytes] = []
        receiver = await HelloTransport.open(rx_config, lambda d, s: seen.append(d), wake=False)
        sender = await HelloTransport.open(rx_config, lambda d, s: None, wake=False)
        try:
            assert receiver.stats.kernel_drops == 0
            sent = 2000
            for i in range(sent):
                sender.send(i.to_bytes(4, "little") + bytes(196))
            await asyncio.sleep(0.2)
            receiver.receive_pending()
            # The last datagram carries the count; send one more after the drain to read it.
            sender.send(b"last")
            await asyncio.sleep(0.1)
            receiver.receive_pending()
            drops = receiver.stats.kernel_drops
            assert drops > 0 and len(seen) + drops == sent + 1, (len(seen), drops)
        finally:
            await sender.close()
            await receiver.close()

    asyncio.run(main())
