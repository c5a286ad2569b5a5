"""The live swarm on real parts: a real sim-vehicle process, real cap-companion processes,
real MAVLink over TCP, real UDP multicast/unicast hellos, real MCAP files read back."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from cap_companion import hello as wire
from cap_companion import replay, swarm
from cap_companion.hello_gate import epoch_of
from cap_companion.live_config import load_live_config
from mavlink_vocab.ports import tcp_port
from sim_vehicle.testing import (
    free_instance,
    free_udp_port,
    free_udp_ports,
    multicast_group,
    wait_for,
)
from swarm_shared import timebase

BIN = Path(sys.executable).parent


def _exe(name: str) -> list[str]:
    return [str(BIN / name)] if (BIN / name).exists() else [sys.executable, "-m", {
        "sim-vehicle": "sim_vehicle.cli", "cap-companion": "cap_companion.cli",
        "cap-swarm": "cap_companion.swarm", "mcap-salvage": "swarm_shared.mcap_log",
    }[name]]


def _config(tmp: Path, **over) -> Path:
    data = {
        "n_uavs": 5, "speed_m_s": 20, "model": {"name": "cap", "beta": 2}, "seed": 7,
        "swarm": {"tx_m": 600},
        "mission": {"start_s": 30, "duration_s": 260},
        "sim": {"speedup": 20},
        "mavlink_instance": free_instance(6),
        "swarm_id": random.randrange(1, 2**31),
        "hello_transport": {"mode": "multicast", "port": free_udp_port(),
                            "group": multicast_group()},
    }
    data.update(over)
    path = tmp / "live.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _status(proc_lines: list[str]) -> dict:
    for line in reversed(proc_lines):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return {}


class Companion:
    def __init__(self, cfg_path: Path, uav: int, logs: Path, run_id: str) -> None:
        self.uav = uav
        self.err = open(logs / f"stderr{uav}-{time.monotonic_ns()}.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [*_exe("cap-companion"), "--config", str(cfg_path), "--uav-id", str(uav),
             "--log-dir", str(logs), "--run-id", run_id],
            stdout=subprocess.PIPE, stderr=self.err, text=True)
        os.set_blocking(self.proc.stdout.fileno(), False)
        self.lines: list[str] = []

    def poll_lines(self) -> dict:
        try:
            chunk = self.proc.stdout.read()
        except (TypeError, OSError):
            chunk = None
        if chunk:
            self.lines.extend(chunk.splitlines())
        return _status(self.lines)


def _fly_on(comp: Companion, vehicle_s: float, what: str) -> None:
    """Wait until `comp` reports `vehicle_s` more of vehicle time than now."""
    t0 = comp.poll_lines()["t_s"]
    wait_for(lambda: comp.poll_lines()["t_s"] >= t0 + vehicle_s, 60, what)


def _read_all(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        return [(ch.topic, m.log_time, json.loads(m.data) if ch.message_encoding == "json"
                 else m.data) for _, ch, m in reader.iter_messages()]


@pytest.mark.slow
def test_five_companions_fly_exchange_hellos_in_range_and_survive_faults(tmp_path):
    cfg_path = _config(tmp_path)
    cfg = load_live_config(cfg_path)
    run_id = "live"
    run_dir = tmp_path / run_id
    run_dir.mkdir()
    homes = swarm.home_positions(cfg)
    # The airframe cap-swarm gives its simulator: the batch simulator's.
    sim_cmd = [*_exe("sim-vehicle"), "--count", "5", "--instance", str(cfg.mavlink_instance),
               "--speedup", "20", "--pace-max-lag-s", "0.5", "--log", str(run_dir), "--quiet",
               "--defaults", str(swarm.write_airframe_parm(cfg, tmp_path))]
    for lat, lon, alt in homes:
        sim_cmd += ["--home", f"{lat:.8f},{lon:.8f},{alt:.1f}"]
    sim_log = open(tmp_path / "sim.log", "w")  # noqa: SIM115
    # Companions first, as cap-swarm starts them: five processes loading at once take
    # seconds on a busy host, and a simulator already running at 20x would fly that much of
    # the mission (start 30 s, end 290 s) without them. They retry the link until it listens.
    comps = [Companion(cfg_path, k, tmp_path, run_id) for k in range(5)]
    sim = None
    try:
        wait_for(lambda: all(c.poll_lines() for c in comps), 60, "all five companions running")
        sim = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT)
        swarm._wait_port(tcp_port(cfg.mavlink_instance), 30, sim)
        wait_for(lambda: all(c.poll_lines().get("phase") == "SEARCH" for c in comps), 60,
              "all five companions searching")

        # Garbage on the hello group: never a crash, each dropped and counted.
        tc = cfg.hello_transport
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        junk.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, struct.pack("b", 1))
        good = wire.encode(wire.Hello(
            uav_id=1, seq=10**6, t_s=1.0, pos_enu_m=(1.0, 1.0), alt_m=0.0, heading_deg=0.0,
            speed_m_s=20.0, next_wp_enu_m=(2.0, 2.0), patch_center=(0, 0),
            patch=np.zeros((5, 5), np.float32)), swarm_id=cfg.swarm_id)
        foreign = wire.encode(wire.Hello(
            uav_id=1, seq=1, t_s=1.0, pos_enu_m=(1.0, 1.0), alt_m=0.0, heading_deg=0.0,
            speed_m_s=20.0, next_wp_enu_m=(2.0, 2.0), patch_center=(0, 0),
            patch=np.zeros((5, 5), np.float32)), swarm_id=cfg.swarm_id + 1)
        # The datagram that once corrupted every receiver's log: a hello of this run from far
        # beyond Tx (dropped on its header) whose t_s in ns does not fit a u64.
        far = bytearray(wire.encode(wire.Hello(
            uav_id=1, seq=5, t_s=1.0, pos_enu_m=(5900.0, 5900.0), alt_m=0.0, heading_deg=0.0,
            speed_m_s=20.0, next_wp_enu_m=(5900.0, 5900.0), patch_center=(59, 59),
            patch=np.zeros((5, 5), np.float32), epoch=epoch_of(run_id)), swarm_id=cfg.swarm_id))
        struct.pack_into("<d", far, wire.field_offset(bytes(far), "t_s"), 1.8e10)
        for payload in (b"garbage" * 3, good[:50], good + b"xyz", good + b"x" * 61000, foreign,
                        os.urandom(300), bytes(far)):
            junk.sendto(payload, (tc.group, tc.port))
        junk.close()

        # The vehicle stops answering for a while (SIGSTOP), then comes back. The outage is
        # wall time (what a companion's link watches); every other wait here is vehicle
        # time, so a slow host changes nothing the assertions count.
        _fly_on(comps[0], 10.0, "10 s of search after the junk")
        sim.send_signal(signal.SIGSTOP)
        time.sleep(5.0)
        sim.send_signal(signal.SIGCONT)

        # A companion killed outright; the others fly on; a new one rejoins.
        comps[2].poll_lines()
        comps[2].proc.kill()
        comps[2].proc.wait()
        killed_at = comps[0].poll_lines()["t_s"]
        _fly_on(comps[0], 20.0, "20 s of flight without UAV 2's companion")
        # The new process loads (imports, its log) with the vehicle clock held, as the first
        # five did: at 20x a loaded host's few seconds of start-up would otherwise fly a third
        # of the mission without it, and leave too few of its decisions to judge.
        sim.send_signal(signal.SIGSTOP)
        try:
            comps[2] = Companion(cfg_path, 2, tmp_path, run_id)
            wait_for(lambda: comps[2].poll_lines(), 60, "restarted companion running")
        finally:
            sim.send_signal(signal.SIGCONT)
        wait_for(lambda: comps[2].poll_lines().get("phase") == "SEARCH", 60, "restarted companion")
        wait_for(lambda: all(c.poll_lines().get("phase") in ("RTL", "DONE") for c in comps), 120,
              "mission end")
    finally:
        for c in comps:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
        for c in comps:
            try:
                c.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                c.proc.kill()
        if sim is not None:
            sim.send_signal(signal.SIGTERM)
            sim.wait(timeout=20)
    assert all(c.proc.returncode == 0 for c in comps), [c.proc.returncode for c in comps]
    assert sim.returncode == 0

    # Every finished MCAP reads back whole; the killed one is salvaged.
    files = sorted(run_dir.glob("uav*.mcap"))
    assert {p.name for p in files} == {f"uav{k}.mcap" for k in range(5)} | {"uav2-1.mcap"}
    salvaged = tmp_path / "uav2-salvaged.mcap"
    proc = subprocess.run([*_exe("mcap-salvage"), str(run_dir / "uav2.mcap"), str(salvaged)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert _read_all(salvaged)
    logs = {}
    for p in files:
        if p.name != "uav2.mcap":
            logs[p.name] = _read_all(p)
    assert _read_all(run_dir / "sim.mcap")

    cfg_run, uav_logs = replay.read_run(run_dir)
    # Every companion flew: decisions, and its vehicle went where they pointed: into the
    # chosen cell or within the reach of its waypoint (the autopilot circles it at its
    # WP_LOITER_RAD), before the next decision; seldom by the timeout.
    # A collision escape replaces the waypoint: those decisions are not counted.
    reach_m = cfg.swarm.timing.reach_m(80.0)
    flown_to: dict[int, tuple[int, int]] = {}  # UAV -> (reached, counted)
    for lg in uav_logs:
        assert len(lg.decisions) >= 10, lg.uav_id
        reached = counted = 0
        escapes = [e["t_s"] for e in lg.events if e.get("event") == "escape"]
        for i, d in enumerate(lg.decisions[:-1]):
            t_next = lg.decisions[i + 1]["t_s"]
            if any(d["t_s"] <= t <= t_next for t in escapes):
                continue
            counted += 1
            cell = tuple(d["next_cell"])
            flown = lg.pos_enu_m[(lg.t_s > d["t_s"]) & (lg.t_s <= t_next)]
            near = flown.size and np.min(np.hypot(*(flown - d["next_wp_enu_m"]).T)) <= reach_m
            entered = any((x, y) == cell for t, x, y in lg.cells if d["t_s"] < t <= t_next)
            reached += bool(near or entered)
        flown_to[lg.uav_id] = (reached, counted)
    # Pooled over the swarm: a UAV that spends its search escaping has few decisions left to
    # count (seen once: 74 escapes in 260 s, 4 intervals free of them, all 4 reached).
    reached, counted = (sum(v) for v in zip(*flown_to.values(), strict=True))
    assert counted >= 25 and reached / counted > 0.8, flown_to
    assert all(c >= 2 for _, c in flown_to.values()), flown_to
    # Hellos: accepted exactly when within Tx of the receiver's position; some were not.
    fates = {"queued": 0, "range": 0}
    for name, msgs in logs.items():
        k = int(name.removeprefix("uav").split("-")[0].removesuffix(".mcap"))
        for topic, _t, d in msgs:
            if topic == f"/uav{k}/hello_rx" and d["fate"] in fates:
                dist = math.dist(d["rx_pos_enu_m"], d["pos_enu_m"])
                assert (dist <= 600.0) == (d["fate"] == "queued")
                fates[d["fate"]] += 1
    assert fates["queued"] > 100 and fates["range"] > 0, fates
    # The decisions are exactly what the core decides on the logged inputs.
    check = replay.check_decisions(cfg_run, uav_logs)
    assert check["checked"] > 100 and check["agreed"] == check["checked"], check
    # Bad hellos were dropped and named; the stall and the rejoin were reported.
    events = [json.loads(d["message"]) for msgs in logs.values() for topic, _t, d in msgs
              if topic.endswith("/events")]
    reasons = {e.get("reason") for e in events if e["event"] == "hello dropped"}
    assert {"bad_magic", "truncated", "length_mismatch", "oversized", "foreign_swarm",
            "bad_value"} <= reasons, reasons
    # ... and nothing else was: no genuine hello was taken for an attack, through the stall
    # (coasting senders) and the restart (a new session).
    injected = {"bad_magic", "truncated", "length_mismatch", "oversized", "foreign_swarm",
                "bad_value"}
    for e in events:
        if e["event"] == "companion stop":
            assert set(e["security"]) <= injected, e["security"]
    assert any(e["event"] == "vehicle stopped answering; retrying" for e in events)
    assert any(e["event"] == "vehicle answering again" for e in events)
    rejoin = [e for e in events if e["event"] == "phase" and "rejoining" in e.get("why", "")]
    assert rejoin, "restarted companion did not rejoin"
    uav2 = next(lg for lg in uav_logs if lg.uav_id == 2)
    assert any(d["t_s"] > killed_at + 20 for d in uav2.decisions)
    # While UAV 2 had no companion, the others kept flying (positions logged across the gap).
    uav0 = next(lg for lg in uav_logs if lg.uav_id == 0)
    assert ((uav0.t_s > killed_at) & (uav0.t_s < killed_at + 20)).sum() > 20


@pytest.mark.slow
def test_cap_swarm_runs_over_unicast_and_leaves_no_process_behind(tmp_path):
    port = free_udp_ports(3, consecutive=True)[0]
    # On the UTC mission clock (SYSTEM_TIME), with the run's anchor for its epoch: in one
    # simulator it gives the vehicle clock's times, which every bound below is in.
    cfg_path = _config(tmp_path, n_uavs=3,
                       mission={"start_s": 30, "duration_s": 120, "clock": "utc"},
                       hello_transport={"mode": "unicast",
                                        "peers": [f"127.0.0.1:{port + k}" for k in range(3)]})
    out = tmp_path / "run-unicast"
    proc = subprocess.Popen([*_exe("cap-swarm"), "run", str(cfg_path), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Someone on the network sends junk to every companion's hello port, now and then.
    junk = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            for k in range(3):
                tx.sendto(b"not a hello", ("127.0.0.1", port + k))
                junk += 1
            time.sleep(1.0)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stdout + stderr
    assert "coverage" in stdout and "mission complete" in stdout
    res = json.loads((out / "metrics.json").read_text())
    assert res["n_uavs"] == 3 and res["decisions"] > 20 and res["hellos_received"] > 50
    # The run ends when the last UAV goes RTL, not at the launcher's next 2 s look: at
    # speedup 20 that look flew up to 40 s (and a companion's 1 s status line 20 s more)
    # past the mission's end.
    end_s = 30 + 120
    assert end_s <= res["last_t_s"] <= end_s + 15, res["last_t_s"]
    # Signed by default with per-run Ed25519 keys; the junk was counted and reported, and
    # nothing genuine was taken for an attack.
    assert res["hello_auth"] == "ed25519" and sorted(p.name for p in (out / "keys").iterdir()) \
        == ["uav0.key", "uav1.key", "uav2.key"]
    sec = res["security"]
    assert set(sec["by_reason"]) == {"bad_magic"}, sec
    # (Junk sent while the companions start, stop, or the metrics are computed is not.)
    assert 10 <= sec["total"] <= junk and all(n > 0 for n in sec["per_uav"].values()), sec
    assert all(code == 0 for code in res["exit_codes"]), res["exit_codes"]
    # Patches not merged (too fresh to be anything but a start cluster or an attack): the
    # companions' last status lines, summed, are what their stop events logged.
    stops = [json.loads(d["message"]) for k in range(3)
             for topic, _t, d in _read_all(out / f"uav{k}.mcap") if topic.endswith("/events")]
    # Each took its mission clock from its autopilot's UTC, which counts from the anchor.
    clocks = [e["boot_to_mission_s"] for e in stops if e["event"].startswith("mission clock")]
    assert len(clocks) == 3 and all(abs(c) < 0.01 for c in clocks), clocks
    # ... and every file of the run keeps the launcher's anchor, to the nanosecond.
    anchors = set()
    for name in ("sim.mcap", "uav0.mcap", "uav1.mcap", "uav2.mcap"):
        with open(out / name, "rb") as f:
            (meta,) = [m.metadata for m in make_reader(f).iter_metadata() if m.name == "run"]
        anchors.add(meta[timebase.ANCHOR_KEY])
    assert len(anchors) == 1, anchors
    withheld = [e["patches_withheld"] for e in stops if e["event"] == "companion stop"]
    assert len(withheld) == 3 and res["patches_withheld"] == sum(withheld), (res, withheld)
    assert (out / "run.png").read_bytes()[:4] == b"\x89PNG"
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out) not in ps
