"""The companion on the links it meets outside the simulator's TCP port: behind MAVProxy
next to a ground station, and over a serial line. Real sim-vehicle, real MAVProxy, real
cap-companion processes; every rate is counted in the vehicle's simulated time."""

from __future__ import annotations

import random
import subprocess
from pathlib import Path

import pytest
import yaml

from cap_companion import replay, swarm
from cap_companion.live_config import load_live_config
from sim_vehicle.testing import Sim, connect, recv
from tests.link_harness import (
    GcsClient,
    companion_process,
    free_udp_ports,
    mavproxy_router,
    pty_bridge,
)

SPEEDUP = 10.0
WINDOW_S = 20.0  # simulated seconds per measurement: a 1 Hz stream gives 20 +- 1 messages
RATE_TOLERANCE = 0.25  # relative; a stream turned off or halved is far outside it
# Wall-clock bounds only; at speedup 10 each is several times what an idle host needs.
WINDOW_TIMEOUT_S = 60.0
SEARCH_TIMEOUT_S = 120.0
# Sent in answer to someone's request or on an event, not at a rate: the companion's own
# commands make COMMAND_ACKs and STATUSTEXTs that every client of the router sees.
NOT_STREAMS = frozenset({
    "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "MESSAGE_INTERVAL", "TIMESYNC",
    "AUTOPILOT_VERSION", "MISSION_ITEM_REACHED", "MISSION_ACK", "MISSION_COUNT",
    "MISSION_ITEM_INT", "MISSION_REQUEST_INT", "FILE_TRANSFER_PROTOCOL",
    # Streams whose presence depends on the flight, not on the rates: ArduPlane sends its
    # navigation target and controller in every mode but MANUAL, i.e. only once the
    # companion has it fly.
    "POSITION_TARGET_GLOBAL_INT", "NAV_CONTROLLER_OUTPUT",
})


def _swarm_config(tmp: Path, **over: object) -> dict:
    """One UAV flying CAP from the batch simulator's start layout; a long mission, stopped
    by the test (a slow host must not see it end before the measurements)."""
    hello_port, = free_udp_ports(1)
    data = {
        "n_uavs": 1, "speed_m_s": 20, "model": {"name": "cap", "beta": 2}, "seed": 7,
        "swarm": {"tx_m": 600},
        "mission": {"start_s": 10, "duration_s": 900},
        "sim": {"speedup": SPEEDUP},
        "swarm_id": random.randrange(1, 2**31),
        "hello_transport": {"mode": "unicast", "peers": [f"127.0.0.1:{hello_port}"]},
    }
    data.update(over)
    return data


def _sim_args(data: dict) -> tuple[str, ...]:
    """sim-vehicle arguments as cap-swarm gives them: the UAV's home, the takeoff heading
    and the search area's fence (not --quiet: Sim waits for the "ready:" log line)."""
    cfg = load_live_config(data)
    (lat, lon, alt), = swarm.home_positions(cfg)
    g, geo = cfg.swarm.grid, cfg.geo
    return ("--home", f"{lat:.8f},{lon:.8f},{alt:.1f}",
            "--heading-deg", f"{cfg.swarm.start.heading_deg:g}",
            "--fence-origin", f"{geo.origin_lat_deg},{geo.origin_lon_deg}",
            "--fence-size-m", f"{g.width_m:g},{g.height_m:g}", "--fence-margin-m", "500")


def _write_config(tmp: Path, data: dict, sim: Sim) -> Path:
    path = tmp / "swarm.yaml"
    path.write_text(yaml.safe_dump({**data, "mavlink_instance": sim.instance}))
    return path


def _streams(rates_hz: dict[str, float]) -> dict[str, float]:
    return {kind: r for kind, r in rates_hz.items() if kind not in NOT_STREAMS}


def _changed(base_hz: dict[str, float], now_hz: dict[str, float]) -> list[str]:
    """Streams that appeared, disappeared or moved by more than the tolerance."""
    out = []
    for kind in sorted(base_hz.keys() | now_hz.keys()):
        b, n = base_hz.get(kind, 0.0), now_hz.get(kind, 0.0)
        if abs(n - b) > RATE_TOLERANCE * b or b == 0.0:
            out.append(f"{kind}: {b:.2f} -> {n:.2f} Hz")
    return out


def _table(windows: dict[str, dict[str, float]]) -> str:
    kinds = sorted(set().union(*(w.keys() for w in windows.values())))
    head = "type".ljust(22) + "".join(name.rjust(9) for name in windows)
    rows = [kind.ljust(22) + "".join(f"{w.get(kind, 0.0):9.2f}" for w in windows.values())
            for kind in kinds]
    return "\n".join([head, *rows])


def _leftovers(marks: list[str]) -> list[str]:
    """Processes whose command line names any of `marks` (our temp dirs and ports)."""
    ps = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True,
                        check=True).stdout.splitlines()[1:]
    return [line for line in ps if any(m in line for m in marks) and "ps -eo" not in line]


def test_gcs_behind_mavproxy_keeps_its_streams_while_and_after_a_companion_flies(tmp_path):
    """Sim -> MAVProxy -> (GCS client, companion). The GCS's stream set and rates, per
    simulated second, are the same before the companion starts, while it searches and
    after it has exited."""
    data = _swarm_config(tmp_path)
    with Sim(count=1, speedup=SPEEDUP, args=_sim_args(data)) as sim:
        cfg_path = _write_config(tmp_path, data, sim)
        with mavproxy_router(sim.port(), 2) as router, \
                GcsClient(router.client_url(0), sim.sysid()) as gcs:
            marks = [str(tmp_path), f"tcp:127.0.0.1:{sim.port()}"]
            before = _streams(gcs.measure(WINDOW_S, WINDOW_TIMEOUT_S))
            assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "SYS_STATUS"} <= before.keys(), before

            with companion_process(cfg_path, 0, router.client_url(1), tmp_path) as comp:
                comp.wait_status(lambda s: s.get("phase") == "SEARCH" and s["decisions"] >= 1,
                                 SEARCH_TIMEOUT_S, "the companion searching")
                decisions_before = comp.latest()["decisions"]
                during = _streams(gcs.measure(WINDOW_S, WINDOW_TIMEOUT_S))
                status = comp.wait_status(lambda s: s["decisions"] > decisions_before,
                                          WINDOW_TIMEOUT_S, "decisions during the window")
                assert status["phase"] == "SEARCH", status
                assert comp.stop() == 0, comp.stderr_text()[-3000:]
            after = _streams(gcs.measure(WINDOW_S, WINDOW_TIMEOUT_S))
            acks_for_companion = [a for a in gcs.acks if a[4] == 191]
        # Stopped by its SIGTERM handler, not killed (MAVProxy 1.8.75 exits 1 after a clean
        # shutdown).
        assert router.exit_code is not None and router.exit_code >= 0, router.exit_code
    assert sim.proc.returncode == 0, sim.proc.returncode  # its log is gone with the Sim
    assert not _leftovers(marks), _leftovers(marks)

    table = _table({"before": before, "during": during, "after": after})
    print(f"GCS streams, messages per simulated second:\n{table}")
    # The router passes every answer to every client: the GCS sees the companion's ACKs.
    assert acks_for_companion, "no COMMAND_ACK addressed to the companion reached the GCS"
    problems = {when: changes for when, changes in (
        ("while the companion flew", _changed(before, during)),
        ("after it exited", _changed(before, after))) if changes}
    # A companion that turns off streams it does not read, or sets its own rates for those
    # it does, changes them for every client: behind a router the vehicle has one rate per
    # message for the whole link.
    assert not problems, "the GCS's streams changed: " + "; ".join(
        f"{when}: {', '.join(changes)}" for when, changes in problems.items()) + f"\n{table}"


def test_companion_flies_over_a_serial_line(tmp_path):
    """The companion opens /dev/pts/N,115200 (a pty bridged to the simulator's TCP port),
    takes off, searches and decides; a TCP observer on the simulator sees it fly."""
    data = _swarm_config(tmp_path)
    with Sim(count=1, speedup=SPEEDUP, args=_sim_args(data)) as sim:
        cfg_path = _write_config(tmp_path, data, sim)
        marks = [str(tmp_path)]
        with pty_bridge(sim.port()) as device:
            assert device.startswith("/dev/pts/"), device
            observer = connect(sim.port())
            try:
                with companion_process(cfg_path, 0, f"{device},115200", tmp_path) as comp:
                    comp.wait_status(lambda s: s.get("phase") == "SEARCH" and
                                     s["decisions"] >= 3, SEARCH_TIMEOUT_S,
                                     "three decisions in SEARCH over the serial line")
                    # Seen by another client of the vehicle: armed, in GUIDED, airborne.
                    recv(observer, "HEARTBEAT", WINDOW_TIMEOUT_S,
                         lambda m: m.get_srcComponent() == 1 and m.base_mode & 128 and
                         m.custom_mode == 15)
                    recv(observer, "GLOBAL_POSITION_INT", WINDOW_TIMEOUT_S,
                         lambda m: m.relative_alt > 40_000)
                    assert comp.stop() == 0, comp.stderr_text()[-3000:]
            finally:
                observer.close()
    assert sim.proc.returncode == 0, sim.proc.returncode  # its log is gone with the Sim
    assert not _leftovers(marks), _leftovers(marks)

    log = replay.read_uav(comp.mcap_paths())
    started = next(e for e in log.events if e.get("event") == "companion start")
    assert started["url"] == f"{device},115200", started
    assert len(log.decisions) >= 3
    phases = [e["to"] for e in log.events if e.get("event") == "phase"]
    assert {"TAKEOFF", "SEARCH"} <= set(phases), phases
    assert phases.index("TAKEOFF") < phases.index("SEARCH"), phases
    unanswered = [e for e in log.events if e.get("event") == "command refused or unanswered"]
    assert not unanswered, unanswered


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-v"]))
