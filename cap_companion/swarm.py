"""`cap-swarm run CONFIG.yaml`: one `sim-vehicle --count N` and N `cap-companion` processes,
live progress, a clean stop at the end or on Ctrl-C, then the run's metrics and a plot.

Everything lands in logs/<run-id>/ (or --out): config.yaml (resolved, what every companion
read), sim.mcap and sim.log, uav<K>.mcap and uav<K>.log, metrics.json, run.png.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_vocab.ports import tcp_port
from sim_vehicle import dynamics, guidance, params

from . import replay
from .config import ConfigError
from .core import connectivity, draws
from .core.params import start_positions_enu_m
from .live_config import LiveConfig, default_run_id, load_live_config, resolved_yaml
from .model_config import MODEL_CLASSES, load_model

BIN = Path(sys.executable).parent
STOP_GRACE_S = 10.0
COMPANION_START_S = 180.0


def _tool(name: str) -> list[str]:
    exe = BIN / name
    if exe.exists():
        return [str(exe)]
    module = {"sim-vehicle": "sim_vehicle.cli", "cap-companion": "cap_companion.cli"}[name]
    return [sys.executable, "-m", module]


def apply_overrides(cfg: LiveConfig, args: argparse.Namespace) -> LiveConfig:
    changes: dict[str, Any] = {}
    if args.uavs is not None:
        changes["n_uavs"] = args.uavs
    if args.model is not None or args.beta is not None or args.f is not None:
        name = args.model or cfg.model.name
        entry: dict[str, Any] = {"name": name}
        if args.beta is not None:
            if name != "cap":
                raise ConfigError("--beta applies to the cap model only")
            entry["beta"] = args.beta
        if args.f is not None:
            if name != "cacoc2":
                raise ConfigError("--f applies to the cacoc2 model only")
            entry["flock_weight"] = args.f
        if name == cfg.model.name and len(entry) == 1:
            entry = {"name": name, **{k: v for k, v in dataclasses.asdict(cfg.model).items()
                                      if k != "name"}}
        changes["model"] = load_model(entry, "--model")
    if args.duration_s is not None:
        changes["mission"] = dataclasses.replace(cfg.mission, duration_s=args.duration_s)
    if args.speedup is not None:
        changes["sim"] = dataclasses.replace(cfg.sim, speedup=args.speedup)
    if args.speed_m_s is not None:
        changes["speed_m_s"] = args.speed_m_s
    return dataclasses.replace(cfg, **changes)


def home_positions(cfg: LiveConfig) -> list[tuple[float, float, float]]:
    """Vehicle homes: the batch simulator's seeded start layout, as lat, lon, AMSL alt."""
    pos = start_positions_enu_m(cfg.swarm.start, draws.run_key(cfg.seed), np.arange(cfg.n_uavs))
    lat, lon = cfg.geo.origin().to_lat_lon_deg(pos)
    return [(float(a), float(b), cfg.geo.origin_alt_amsl_m) for a, b in zip(lat, lon,
                                                                            strict=True)]


def _yield_to_sim(niceness: int) -> Callable[[], None]:
    """On one machine the simulator's clock is everyone's reference: companions run at a
    lower priority so that N of them never starve the one process that paces the clock."""
    def lower() -> None:
        if niceness:
            os.nice(niceness)
            # Each companion leads a session of its own, and Linux schedules every session
            # as one group by the group's niceness (autogroup): without this the process
            # niceness above would only rank it within its own, one-process group.
            with contextlib.suppress(OSError), open("/proc/self/autogroup", "w") as group:
                group.write(str(niceness))
    return lower


def _wait_port(port: int, timeout_s: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"sim-vehicle exited with code {proc.returncode} "
                               "before opening its ports (see sim.log)")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise RuntimeError(f"sim-vehicle did not open TCP {port} within {timeout_s:.0f} s")


class Progress:
    """Aggregates the companions' JSON status lines."""

    def __init__(self, cfg: LiveConfig) -> None:
        self.cfg = cfg
        self.lock = threading.Lock()
        self.latest: dict[int, dict[str, Any]] = {}
        self.cells: set[tuple[int, int]] = set()
        self.t0 = time.monotonic()
        self.last_tx = 0
        self.last_wall = self.t0

    def feed(self, line: str) -> None:
        try:
            d = json.loads(line)
            uav = int(d["uav"])
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            self.latest[uav] = d
            g = self.cfg.swarm.grid
            for x, y in d.get("new_cells") or []:
                if 0 <= x < g.n_cells_x and 0 <= y < g.n_cells_y:
                    self.cells.add((x, y))

    def reporting(self) -> int:
        with self.lock:
            return len(self.latest)

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            latest = dict(self.latest)
            covered = len(self.cells)
        now = time.monotonic()
        tx = sum(d.get("hello_tx", 0) for d in latest.values())
        rate = (tx - self.last_tx) / max(now - self.last_wall, 1e-6)
        self.last_tx, self.last_wall = tx, now
        pos = [d["pos"] for d in latest.values() if d.get("pos") and d.get("phase") == "SEARCH"]
        ncc = anc = math.nan
        if len(pos) >= 1:
            links = connectivity.adjacency(np.array(pos)[None], self.cfg.swarm.tx_m)
            ncc = float(connectivity.n_components(links)[0])
            anc = float(connectivity.mean_degree(links)[0])
        phases: dict[str, int] = {}
        for d in latest.values():
            phases[d.get("phase", "?")] = phases.get(d.get("phase", "?"), 0) + 1
        t = min((d["t_s"] for d in latest.values()), default=0.0)
        return {"t_s": t, "coverage": covered / self.cfg.swarm.grid.n_cells, "ncc": ncc,
                "anc": anc, "hellos_per_s": rate, "phases": phases, "reporting": len(latest),
                "wall_s": now - self.t0}


def _reader(proc: subprocess.Popen, progress: Progress) -> None:
    for line in proc.stdout:  # type: ignore[union-attr]
        progress.feed(line)


def write_airframe_parm(cfg: LiveConfig, out_dir: Path) -> Path:
    """out_dir/airframe.parm: the airframe the batch simulator flies (bank limit, loiter
    radius, speeds), for sim-vehicle's --defaults, so the live swarm flies it too rather than
    ArduPlane's defaults (65 deg bank)."""
    values = params.airframe_parameters(dynamics.AirframeParams(), guidance.GuidanceParams(),
                                        cfg.speed_m_s)
    path = out_dir / "airframe.parm"
    path.write_text(params.parm_text(values, "cap-swarm: the batch simulator's airframe"))
    return path


def run(cfg: LiveConfig, out_dir: Path, run_id: str, quiet: bool = False) -> dict[str, Any]:
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.sim.quiet_streams and not cfg.link.quiet_streams:
        # N companions beside their simulator on one host: each stops what it does not read.
        cfg = dataclasses.replace(cfg, link=dataclasses.replace(cfg.link, quiet_streams=True))
    config_path = out_dir / "config.yaml"
    config_path.write_text(resolved_yaml(cfg))
    airframe_path = write_airframe_parm(cfg, out_dir)
    homes = home_positions(cfg)
    g = cfg.swarm.grid
    origin = cfg.geo
    sim_cmd = [*_tool("sim-vehicle"), "--count", str(cfg.n_uavs), "--instance",
               str(cfg.mavlink_instance), "--speedup", f"{cfg.sim.speedup:g}",
               "--flavour", cfg.sim.flavour, "--rate-hz", f"{cfg.sim.rate_hz:g}",
               "--log", str(out_dir), "--heading-deg", f"{cfg.swarm.start.heading_deg:g}",
               "--fence-origin", f"{origin.origin_lat_deg},{origin.origin_lon_deg}",
               "--fence-size-m", f"{g.width_m:g},{g.height_m:g}", "--fence-margin-m", "500",
               "--defaults", str(airframe_path), "--quiet", *cfg.sim.extra_args]
    if cfg.sim.pace_max_lag_s is not None:
        sim_cmd += ["--pace-max-lag-s", f"{cfg.sim.pace_max_lag_s:g}"]
    for lat, lon, alt in homes:
        sim_cmd += ["--home", f"{lat:.8f},{lon:.8f},{alt:.1f}"]
    procs: list[subprocess.Popen] = []
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    progress = Progress(cfg)
    ended = "interrupted"
    try:
        # Companions first: N processes loading numpy at once would starve a running
        # simulator's clock. They retry the vehicle link until the simulator listens.
        companions = []
        for k in range(cfg.n_uavs):
            with open(out_dir / f"uav{k}.log", "w") as err:
                p = subprocess.Popen(
                    [*_tool("cap-companion"), "--config", str(config_path), "--uav-id", str(k),
                     "--log-dir", str(out_dir.parent), "--run-id", out_dir.name, "--quiet"],
                    stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True,
                    preexec_fn=_yield_to_sim(cfg.sim.companion_nice))
            procs.append(p)
            companions.append(p)
            threading.Thread(target=_reader, args=(p, progress), daemon=True).start()
        deadline = time.monotonic() + COMPANION_START_S
        while progress.reporting() < cfg.n_uavs and not stop.is_set():
            if time.monotonic() > deadline or any(p.poll() is not None for p in companions):
                raise RuntimeError(f"only {progress.reporting()} of {cfg.n_uavs} companions "
                                   "started (see uav<K>.log)")
            time.sleep(0.1)
        with open(out_dir / "sim.log", "w") as sim_log:
            sim = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT,
                                   start_new_session=True)
        procs.insert(0, sim)
        _wait_port(tcp_port(cfg.mavlink_instance), 60.0, sim)
        end_s = cfg.mission.end_s
        last_print = 0.0
        while not stop.is_set():
            time.sleep(0.25)
            snap = progress.snapshot() if time.monotonic() - last_print >= 2.0 else None
            if snap is not None:
                last_print = time.monotonic()
                if not quiet:
                    print(_progress_line(snap, cfg), flush=True)
                if snap["reporting"] == cfg.n_uavs and all(
                        p in ("RTL", "DONE") for p in snap["phases"]) and snap["t_s"] >= end_s:
                    ended = "mission complete"
                    break
            if sim.poll() is not None:
                ended = f"sim-vehicle exited with code {sim.returncode}"
                break
            if all(p.poll() is not None for p in companions):
                ended = "all companions exited"
                break
    finally:
        _stop_all(procs)
        for s, h in old.items():
            signal.signal(s, h)
    logs_cfg, logs = replay.read_run(out_dir)
    result = replay.compute_metrics(logs_cfg, logs)
    result.update({"run_id": run_id, "ended": ended,
                   "wall_s": round(progress.snapshot()["wall_s"], 1),
                   "speedup": cfg.sim.speedup,
                   "exit_codes": [p.returncode for p in procs]})
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=1))
    replay.plot_run(logs_cfg, logs, out_dir / "run.png", result)
    return result


def _fmt_or_dash(value: float, spec: str) -> str:
    """NCC and ANC are undefined while no UAV searches (take-off, RTL): shown as '-' then."""
    return f"{value:{spec}}" if math.isfinite(value) else f"{'-':>{spec.split('.')[0]}}"


def _progress_line(s: dict[str, Any], cfg: LiveConfig) -> str:
    phases = " ".join(f"{k}:{v}" for k, v in sorted(s["phases"].items()))
    mission_t = s["t_s"] - cfg.mission.start_s
    ncc, anc = _fmt_or_dash(s["ncc"], "4.1f"), _fmt_or_dash(s["anc"], "4.1f")
    return (f"t={s['t_s']:7.1f} s (mission {mission_t:7.1f} s)  coverage {s['coverage']*100:5.1f} %"
            f"  NCC {ncc}  ANC {anc}  hellos/s {s['hellos_per_s']:6.1f}"
            f"  [{phases}]  wall {s['wall_s']:5.0f} s")


def _stop_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM the companions and let them finish their logs, then the simulator (so no
    companion ever waits on a vehicle that is gone); SIGKILL only what outlives the grace
    time."""
    sim, companions = procs[:1], procs[1:]
    for group in (companions, sim):
        for p in group:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for p in group:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cap-swarm", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="fly a simulated swarm")
    r.add_argument("config")
    r.add_argument("--uavs", type=int)
    r.add_argument("--model", choices=sorted(MODEL_CLASSES))
    r.add_argument("--beta", type=float, help="CAP beta")
    r.add_argument("--f", type=float, help="CACOC2 flocking weight")
    r.add_argument("--duration-s", type=float, help="mission (search) length, vehicle time")
    r.add_argument("--speedup", type=float)
    r.add_argument("--speed-m-s", type=float)
    r.add_argument("--out", type=Path, help="run directory (default logs/<run-id>)")
    r.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        cfg = apply_overrides(load_live_config(args.config), args)
    except ConfigError as exc:
        print(f"cap-swarm: config error: {exc}", file=sys.stderr)
        return 2
    run_id = args.out.name if args.out else default_run_id()
    out = args.out or Path("logs") / run_id
    print(f"cap-swarm: {cfg.n_uavs} UAVs, {cfg.model.name} ({cfg.model.param:g}), "
          f"{cfg.speed_m_s:g} m/s, mission {cfg.mission.duration_s:g} s from t = "
          f"{cfg.mission.start_s:g} s, speedup {cfg.sim.speedup:g} -> {out}", flush=True)
    try:
        res = run(cfg, out, run_id, quiet=args.quiet)
    except RuntimeError as exc:
        print(f"cap-swarm: {exc}", file=sys.stderr)
        return 1
    tc = "not reached" if res["tc_s"] is None else f"{res['tc_s']:.0f} s"
    print(f"cap-swarm: {res['ended']} after {res['wall_s']} s wall. Tc (90 %) {tc}, coverage "
          f"{res['coverage']*100:.1f} %, fairness {res['fairness']:.3f}, NCC {res['ncc']:.2f}, "
          f"ANC {res['anc']:.2f}; {res['decisions']} decisions, {res['hellos_sent']} hellos "
          f"sent. Wrote {out / 'metrics.json'} and {out / 'run.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
