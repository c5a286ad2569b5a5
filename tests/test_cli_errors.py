"""Bad command-line input to cap-swarm, cap-companion and cap-batch: one line on stderr
naming the problem, a non-zero exit, no traceback, and no process left behind. Each case
runs the real console script."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mavlink_vocab.ports import serial_tcp_port
from sim_vehicle.testing import free_instance, free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
MODULES = {"cap-swarm": "cap_companion.swarm", "cap-companion": "cap_companion.cli",
           "cap-batch": "cap_companion.batch.cli"}
# A safety net for a hanging process, not a measurement: every case fails before it
# starts anything (the Dask case waits its 5 s connect timeout).
HANG_S = 60


def _run(tool: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", MODULES[tool], *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=HANG_S)


def _closed_dask_address() -> str:
    return f"tcp://127.0.0.1:{free_tcp_port()}"  # nobody listens: refused at once


SWARM = ("cap-swarm", "run", "configs/demo.yaml")
CASES = [
    ((*SWARM, "--uavs", "-3"), "n_uavs must be an integer >= 1 (with --uavs -3)"),
    ((*SWARM, "--uavs", "0"), "n_uavs must be an integer >= 1 (with --uavs 0)"),
    ((*SWARM, "--duration-s", "nan"), "mission.duration_s: expected a finite number, got nan"),
    ((*SWARM, "--duration-s", "-5"), "mission.duration_s must be > 0"),
    ((*SWARM, "--speed-m-s", "0"), "speed_m_s must be > 0 (with --speed-m-s 0.0)"),
    ((*SWARM, "--speedup", "0"), "sim.speedup must be > 0 (with --speedup 0.0)"),
    ((*SWARM, "--speedup", "inf"), "sim.speedup: expected a finite number, got inf"),
    ((*SWARM, "--beta", "inf"), "model.beta: expected a finite number, got inf"),
    ((*SWARM, "--beta", "0"), "model.beta must be a number > 0"),
    ((*SWARM, "--model", "pheromone", "--beta", "2"),
     "--beta applies to the cap and bscap models only"),
    (("cap-companion", "--config", "configs/demo.yaml", "--uav-id", "0", "--mavlink",
      "tcp:127.0.0.1:notaport"), "--mavlink: 'tcp:127.0.0.1:notaport': port 'notaport'"),
    (("cap-companion", "--config", "configs/demo.yaml", "--uav-id", "99"),
     "--uav-id 99 is outside the swarm of 20"),
    (("cap-swarm", "keygen", "/nonexistent-dir/signing.key"),
     "keygen: cannot write /nonexistent-dir/signing.key (No such file or directory)"),
    (("cap-batch", "run", "configs/demo-batch.yaml", "--workers", "0"),
     "--workers 0: needs at least 1 worker"),
    (("cap-batch", "run", "configs/demo-batch.yaml", "--dask", _closed_dask_address),
     "cannot reach a Dask scheduler at tcp://127.0.0.1:"),
]


@pytest.mark.parametrize(("argv", "message"), CASES,
                         ids=[" ".join(x for x in a if isinstance(x, str)) for a, _ in CASES])
def test_bad_input_gets_one_line_and_a_nonzero_exit(argv, message) -> None:
    argv = tuple(a() if callable(a) else a for a in argv)
    proc = _run(*argv)
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_cap_swarm_names_a_port_already_in_use_before_starting_anything(tmp_path) -> None:
    instance = free_instance(3)
    cfg = yaml.safe_load((ROOT / "configs/demo.yaml").read_text())
    cfg.update(n_uavs=2, mavlink_instance=instance)
    path = tmp_path / "swarm.yaml"
    path.write_text(yaml.safe_dump(cfg))
    busy = serial_tcp_port(instance, 1, 2)  # the last port the simulator would bind
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", busy))
        holder.listen(1)
        proc = _run("cap-swarm", "run", str(path), "--out", str(tmp_path / "run"))
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr and "max()" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert f"TCP port {busy} (SERIAL2 of UAV 1) is already in use" in lines[0]
    assert not (tmp_path / "run").exists()  # nothing was started, nothing written
