"""cap-swarm supervises its children: real `cap-swarm run` processes whose companion or
simulator is killed with SIGKILL mid-run, their MCAP files read back."""

from __future__ import annotations

import json
import random
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import psutil
import pytest
import yaml

from cap_companion import replay
from cap_companion.supervisor import mcap_is_finished
from cap_companion.swarm import StartWatch
from sim_vehicle.testing import free_instance, free_udp_ports, wait_for

ROOT = Path(__file__).resolve().parents[1]
START_WAIT_S = 240  # wall seconds for companions and simulator to come up on a loaded host


def _config(tmp: Path, n_uavs: int = 3, duration_s: float = 150) -> Path:
    port = free_udp_ports(n_uavs, consecutive=True)[0]
    data = {
        "n_uavs": n_uavs, "speed_m_s": 20, "model": {"name": "cap", "beta": 2}, "seed": 3,
        "swarm": {"tx_m": 600},
        "mission": {"start_s": 30, "duration_s": duration_s},
        "sim": {"speedup": 20},
        "mavlink_instance": free_instance(n_uavs),
        "swarm_id": random.randrange(1, 2**31),
        "hello_transport": {"mode": "unicast",
                            "peers": [f"127.0.0.1:{port + k}" for k in range(n_uavs)]},
    }
    path = tmp / "swarm.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


class SwarmRun:
    """`cap-swarm run` as a child, its stdout (progress) and stderr (reports) collected."""

    def __init__(self, cfg: Path, out: Path, *args: str) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cap_companion.swarm", "run", str(cfg), "--out", str(out),
             *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._collectors = [
            threading.Thread(target=self._collect, args=(stream, lines), daemon=True)
            for stream, lines in ((self.proc.stdout, self.stdout),
                                  (self.proc.stderr, self.stderr))]
        for t in self._collectors:
            t.start()

    @staticmethod
    def _collect(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line.rstrip("\n"))

    def child(self, marker: str) -> psutil.Process:
        """The descendant process whose command line holds `marker`."""
        for p in psutil.Process(self.proc.pid).children(recursive=True):
            try:
                if marker in " ".join(p.cmdline()):
                    return p
            except psutil.NoSuchProcess:
                continue
        raise LookupError(marker)

    def companion(self, uav: int) -> psutil.Process:
        return self.child(f"--uav-id {uav} ")

    def searching(self, n: int, after: int = 0) -> bool:
        """A progress line (from line `after` on) with `n` UAVs in SEARCH."""
        if self.proc.poll() is not None:
            raise AssertionError("cap-swarm ended early:\n" + "\n".join(self.stderr))
        return any(f"SEARCH:{n}]" in line or f"SEARCH:{n} " in line
                   for line in self.stdout[after:])

    def finish(self, timeout_s: float = 300) -> int:
        code = self.proc.wait(timeout=timeout_s)
        for t in self._collectors:  # until they have read the last lines (the pipes' ends)
            t.join(timeout=30)
        return code

    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())


def _no_process_left(out: Path) -> None:
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(out) not in ps


@pytest.mark.slow
def test_a_killed_companion_is_reported_and_the_run_finishes_without_it(tmp_path) -> None:
    out = tmp_path / "run"
    run = SwarmRun(_config(tmp_path), out)
    try:
        wait_for(lambda: run.searching(3), START_WAIT_S, "three UAVs searching")
        victim = run.companion(1)
        victim.send_signal(signal.SIGKILL)
        code = run.finish()
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    err = "\n".join(run.stderr)
    assert code == 0, err
    assert "mission complete" in "\n".join(run.stdout)
    assert "the companion of UAV 1 killed by SIGKILL at t = " in err
    assert "the run goes on without it" in err
    assert "flown without the companion of UAV(s) 1" in err
    res = run.metrics()
    assert [(e["uav"], e["code"], e["restarted"]) for e in res["companion_exits"]] == \
        [(1, -9, False)]
    # The normal end: companions stopped before the simulator, none needed SIGKILL.
    assert res["sigkilled"] == 0 and all(c == 0 for c in res["exit_codes"]), res["exit_codes"]
    assert len(res["exit_codes"]) == 3  # the simulator and the two companions left
    # The killed companion's file is whole again, the original kept beside it.
    assert res["salvaged"] == ["uav1.mcap"]
    assert mcap_is_finished(out / "uav1.mcap") and (out / "uav1.truncated.mcap").exists()
    assert mcap_is_finished(out / "sim.mcap")
    assert res["n_uavs"] == 3 and res["decisions"] > 20
    # It flew signed by default, with a key of its own: every MAVLink frame either way,
    # and not one refused by the simulator.
    assert len(bytes.fromhex((out / "signing.key").read_text())) == 32
    frames = [data for topic, _t, data in replay._messages(out / "uav0.mcap")
              if topic == "/uav0/mavlink"]
    assert len(frames) > 100 and all(f[0] == 0xFD and f[2] & 0x01 for f in frames)
    assert "signing is on" not in (out / "sim.log").read_text()  # its refusal warning
    _no_process_left(out)

    # Replay leaves out, and names, files that are not the run's companion logs.
    shutil.copy(out / "uav2.mcap", out / "uav2.salvaged.mcap")
    proc = subprocess.run([sys.executable, "-m", "cap_companion.replay", "metrics", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "ignored uav1.truncated.mcap" in proc.stderr
    assert "ignored uav2.salvaged.mcap" in proc.stderr
    files, ignored = replay.run_files(out)
    assert sorted(files) == [0, 1, 2] and len(ignored) == 2


@pytest.mark.slow
def test_restart_brings_a_companion_back_and_a_killed_simulator_fails_the_run(tmp_path):
    out = tmp_path / "run"
    # A longer mission: the restarted companion loads and rejoins before it ends.
    run = SwarmRun(_config(tmp_path, duration_s=600), out, "--restart", "1")
    try:
        wait_for(lambda: run.searching(3), START_WAIT_S, "three UAVs searching")
        run.companion(0).send_signal(signal.SIGKILL)
        wait_for(lambda: any("UAV 0 killed by SIGKILL" in e and "restarting it" in e
                             for e in run.stderr), 30, "the restart reported")
        seen = len(run.stdout)
        # Back: the new companion reports and searches again beside the other two.
        wait_for(lambda: run.searching(3, after=seen), 120, "the restarted companion search")
        run.child("--fence-size-m").send_signal(signal.SIGKILL)
        code = run.finish()
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    err = "\n".join(run.stderr)
    assert code == 1, err
    assert "sim-vehicle died (killed by SIGKILL)" in err
    assert "sim.mcap was unfinished: salvaged" in err
    assert "the run failed: sim-vehicle died" in err
    assert (out / "uav0-1.mcap").exists()
    res = run.metrics()
    assert res["failed"] == "sim-vehicle died (killed by SIGKILL)"
    assert [(e["uav"], e["restarted"]) for e in res["companion_exits"]] == [(0, True)]
    assert "sim.mcap" in res["salvaged"] and mcap_is_finished(out / "sim.mcap")
    assert (out / "sim.truncated.mcap").exists()
    # With their vehicles gone, the companions still stopped on SIGTERM and finished.
    assert res["sigkilled"] == 0
    assert res["exit_codes"][0] == -signal.SIGKILL and res["exit_codes"][1:] == [0, 0, 0]
    for name in ("uav0.mcap", "uav0-1.mcap", "uav1.mcap", "uav2.mcap"):
        assert mcap_is_finished(out / name), name
    _no_process_left(out)


def test_starting_companions_fails_only_when_none_more_comes_up_for_the_stall_window():
    # Times are the caller's monotonic seconds, passed in.
    slow = StartWatch(180.0, now_s=0.0)
    assert not any(slow.stalled(k, 100.0 * k) for k in range(1, 21))  # one per 100 s: fine
    none = StartWatch(180.0, now_s=0.0)
    assert not none.stalled(0, 179.0)
    assert none.stalled(0, 181.0)
    stuck = StartWatch(180.0, now_s=0.0)
    assert not stuck.stalled(5, 50.0)
    assert not stuck.stalled(5, 229.0)
    assert stuck.stalled(5, 231.0)  # 181 s since the fifth
