"""The test helpers that let two pytest-xdist workers run live tests side by side: each
worker draws simulator instances, UDP/TCP ports and multicast groups from its own slice, so
nothing one worker starts can take or hear what the other's started."""

from __future__ import annotations

import socket

import pytest

from sim_vehicle import testing


def _as_worker(monkeypatch: pytest.MonkeyPatch, k: int, n: int) -> None:
    monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{k}")
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", str(n))


def test_without_xdist_the_whole_range_is_drawn_from(monkeypatch) -> None:
    monkeypatch.delenv("PYTEST_XDIST_WORKER", raising=False)
    monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    assert testing.worker_slice(0, 254) == (0, 254)


@pytest.mark.parametrize("n", [2, 3, 8])
def test_workers_draw_from_disjoint_slices(monkeypatch, n: int) -> None:
    drawn: list[dict[str, set]] = []
    for k in range(n):
        _as_worker(monkeypatch, k, n)
        lo, hi = testing.worker_slice(*testing.TEST_UDP_PORTS)
        got: dict[str, set] = {"instances": set(), "ports": set(), "groups": set()}
        for _ in range(20):
            instance = testing.free_instance(6)
            # All six vehicles' TCP ports (and system ids) inside this worker's slice.
            i_lo, i_hi = testing.worker_slice(0, testing.MAX_INSTANCE)
            assert i_lo <= instance and instance + 6 <= i_hi <= testing.MAX_INSTANCE
            got["instances"] |= set(range(instance, instance + 6))
            ports = testing.free_udp_ports(3, consecutive=True)
            assert ports == list(range(ports[0], ports[0] + 3))
            tcp = testing.free_tcp_port()
            assert all(lo <= p < hi for p in [*ports, tcp]), (ports, tcp, lo, hi)
            got["ports"] |= {*ports, tcp}
            got["groups"].add(testing.multicast_group().split(".")[2])
        drawn.append(got)
    for kind in ("instances", "ports", "groups"):
        for a in range(n):
            for b in range(a + 1, n):
                assert not drawn[a][kind] & drawn[b][kind], (kind, a, b)
    # Below the kernel's ephemeral range: no socket bound to port 0 can hold one of them.
    with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
        ephemeral_lo = int(f.read().split()[0])
    assert testing.TEST_UDP_PORTS[1] <= ephemeral_lo


def test_a_port_in_use_is_never_handed_out(monkeypatch) -> None:
    _as_worker(monkeypatch, 0, 200)  # a slice of 63 ports: collisions would show
    lo, hi = testing.worker_slice(*testing.TEST_UDP_PORTS)
    held = []
    try:
        for port in range(lo, hi - 3):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                s.close()
                continue
            held.append(s)
        taken = {s.getsockname()[1] for s in held}
        free = testing.free_udp_ports(2)
        assert not taken & set(free) and all(hi - 3 <= p < hi for p in free), free
    finally:
        for s in held:
            s.close()
