"""A hello flood at a real companion flying a real sim-vehicle: 2,000 hostile datagrams per
second (tests/hello_flood.py, its own process) on the swarm's multicast group while the
companion searches. Its MAVLink heartbeat keeps one per vehicle second on the wire (read by
a relay between it and the simulator), its decisions keep their rate in simulated time, the
autopilot's companion-loss failsafe (configured to watch it) never fires, and the flood is
counted and logged as security events; its own multicast loop-backs are not."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest

from cap_companion.config import dump_yaml
from cap_companion.hello_gate import epoch_of
from cap_companion.live_config import load_live_config, write_hello_keys
from sim_vehicle.testing import Sim, wait_for
from tests.link_harness import ROOT, _child_env
from tests.link_proxy import TcpRelay
from tests.test_link_faults import SPEEDUP, CompanionProc, _config, _read, _wait_vehicle_s

RATE = 2000.0
FLOOD_WALL_S = 12.0
ARDUPLANE_RTL = 11
PACE_MAX_LAG_S = 0.5


@pytest.mark.slow
def test_a_hello_flood_costs_no_heartbeat_no_decision_and_no_failsafe(tmp_path):
    # Paced as cap-swarm runs it (pace_max_lag_s 0.5): a host too loaded to give the
    # companion its time holds the vehicle clock instead of stretching a wall-clock stall
    # SPEEDUP times into a heartbeat gap (6.75 vehicle s at load 5 without it). A flood that
    # starved the companion would still show, as a vehicle clock that fell behind (span).
    with Sim(count=1, speedup=SPEEDUP, args=("--pace-max-lag-s", str(PACE_MAX_LAG_S))) as sim:
        relay = TcpRelay(sim.port()).start()
        # Three UAVs in the swarm, one flying: forgeries for the other two reach the
        # authentication. Signed with per-UAV keys, and ArduPlane set up to RTL when the
        # companion's heartbeat stops (what a starved companion would cause).
        base = load_live_config(_config(tmp_path, sim.instance, n_uavs=3,
                                        link={"loss_failsafe": "configure"}))
        cfg = write_hello_keys(base, tmp_path / "keys")
        cfg_path = tmp_path / "flood.yaml"
        cfg_path.write_text(dump_yaml(cfg))
        comp = CompanionProc(cfg_path, f"tcp:127.0.0.1:{relay.port}", tmp_path)
        flood = None
        try:
            wait_for(lambda: comp.poll().get("decisions", 0) >= 3, 120, "three decisions")
            base_from = relay.vehicle_t_s
            cpu = psutil.Process(comp.proc.pid)
            cpu_base, wall_base = sum(cpu.cpu_times()[:2]), time.monotonic()
            _wait_vehicle_s(relay, 60.0)
            cpu_base = (sum(cpu.cpu_times()[:2]) - cpu_base) / (time.monotonic() - wall_base)
            flood_from = relay.vehicle_t_s
            tc = cfg.hello_transport
            cpu_before = sum(cpu.cpu_times()[:2])
            flood = subprocess.Popen(
                [sys.executable, "-m", "tests.hello_flood", "--group", tc.group, "--port",
                 str(tc.port), "--swarm-id", str(cfg.swarm_id), "--epoch",
                 str(epoch_of("run")), "--rate", str(RATE), "--duration-s",
                 str(FLOOD_WALL_S), "--n-uavs", "3"],
                cwd=ROOT, env=_child_env(), stdout=subprocess.PIPE, text=True)
            out, _ = flood.communicate(timeout=FLOOD_WALL_S + 30)
            flood_to = relay.vehicle_t_s
            cpu_flood = sum(cpu.cpu_times()[:2]) - cpu_before
            sent = json.loads(out.strip().splitlines()[-1])
            wait_for(lambda: comp.poll().get("t_s", 0) >= flood_to, 30, "a status line")
            status = comp.poll()
        finally:
            if flood is not None and flood.poll() is None:
                flood.kill()
            code = comp.stop()
            relay.stop()
    assert code == 0, comp.err_path.read_text()[-2000:]
    assert sent["rate"] > 0.8 * RATE and sent["total"] > 0.8 * RATE * FLOOD_WALL_S, sent
    span = flood_to - flood_from
    assert span > 60.0, span  # the simulator kept its clock through the flood
    # Bounded work per datagram: the companion's CPU time (not wall time) through the flood.
    cpu_share = cpu_flood / sent["wall_s"]
    assert cpu_share < 0.5, cpu_share
    # The heartbeat on the wire: one per vehicle second, no gap, throughout the flood.
    beats = [f.vehicle_t_s for f in relay.watch.of("HEARTBEAT", from_sim=False)
             if flood_from < f.vehicle_t_s <= flood_to]
    assert 0.8 * span <= len(beats) <= 1.2 * span + 1, (len(beats), span)
    # Nearly every gap is the period, give or take the lag the pacing allows (a beat up to
    # PACE_MAX_LAG_S late, the next on time: 1.75 then 0.25 is seen on a loaded host);
    # none comes near ArduPlane's FS_LONG_TIMEOUT (5 s of silence).
    gaps = np.diff(beats)
    max_gap_s = float(np.max(gaps))
    assert max_gap_s < 5.0 and np.mean(gaps > 1.0 + 2 * PACE_MAX_LAG_S) < 0.05, \
        sorted(gaps)[-5:]
    # No failsafe: the vehicle never left GUIDED for RTL, the companion never lost it.
    modes = {f.msg.custom_mode for f in relay.watch.of("HEARTBEAT", from_sim=True)
             if flood_from < f.vehicle_t_s <= flood_to}
    assert ARDUPLANE_RTL not in modes, modes
    records = _read(tmp_path / "run" / "uav0.mcap")
    events = [json.loads(r["message"]) for t, r in records if t == "/uav0/events"]
    assert not [e for e in events if e["event"] == "phase" and e.get("to") == "OVERRIDE"]
    # Decisions kept their rate in simulated time (against the minute before the flood).
    decided = np.array([r["t_s"] for t, r in records if t == "/uav0/decision"])
    before = ((decided > base_from) & (decided <= flood_from)).sum() / (flood_from - base_from)
    during = ((decided > flood_from) & (decided <= flood_to)).sum() / span
    assert before > 0 and during >= 0.7 * before, (before, during)
    # The flood was counted as suspicious traffic (and the kernel's drops, if any), logged
    # as rate-limited security events, and the companion's own loop-backs were not.
    stop = next(e for e in events if e["event"] == "companion stop")
    security = stop["security"]
    # Forgeries within the budget that claim a far position are dropped by the simulated
    # radio on their header (compact hello_rx records), the rest as suspicious.
    counted = (sum(security.values()) + stop["kernel_drops"] + stop["late_hellos"]
               + stop["counts"]["hello_dropped_range"])
    assert counted >= 0.9 * sent["total"], (stop, sent)
    for reason in ("bad_magic", "wrong_epoch", "future", "impersonation"):
        assert security.get(reason, 0) > 0, (reason, security)
    assert security.get("bad_signature", 0) + security.get("verify_budget", 0) > 0, security
    dropped = [e for e in events if e["event"] == "hello dropped"]
    assert dropped and all(e["security"] for e in dropped)
    assert len(dropped) < 0.01 * sent["total"], len(dropped)
    # Each own hello came back once and only that was taken for a loop-back; every replay
    # of one was impersonation.
    assert stop["own_loopbacks"] >= 0.9 * status["hello_tx"] > 0, (stop, status)
    assert stop["own_loopbacks"] <= status["hello_tx"] + 2, (stop, status)
    assert security["impersonation"] >= 0.9 * sent["sent"]["replay"], security
    print(json.dumps({"sent": sent, "security": security, "span_s": span,
                      "companion_cpu_share": [round(cpu_base, 3), round(cpu_share, 3)],
                      "max_heartbeat_gap_s": max_gap_s,
                      "heartbeats": len(beats), "decisions_per_s": [before, during],
                      "kernel_drops": stop["kernel_drops"], "late": stop["late_hellos"],
                      "range": stop["counts"]["hello_dropped_range"]}))
