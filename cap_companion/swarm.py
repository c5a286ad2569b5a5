"""`cap-swarm run CONFIG.yaml`: one `sim-vehicle --count N` and N `cap-companion` processes,
live progress, a clean stop at the end or on Ctrl-C, then the run's metrics and a plot.

Everything lands in logs/<run-id>/ (or --out): config.yaml (resolved, what every companion
read), sim.mcap and sim.log, uav<K>.mcap and uav<K>.log, metrics.json, run.png.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import getpass
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mavlink_vocab.ports import serial_tcp_ports, tcp_port
from mavlink_vocab.signing import key_from_passphrase, write_key
from sim_vehicle import dynamics, guidance, params

from . import replay
from .config import ConfigError, to_plain
from .core import connectivity, draws, metrics
from .core.params import start_positions_enu_m
from .live_config import (
    LiveConfig,
    default_run_id,
    load_live_config,
    resolved_yaml,
    write_hello_keys,
)
from .model_config import MODEL_CLASSES
from .supervisor import (
    STOP_GRACE_S,
    Companions,
    describe_exit,
    salvage_unfinished,
    stop_swarm,
)
from .warmup import warm_compiled_core

BIN = Path(sys.executable).parent
# The longest wait for the next companion to report while they start: the start fails only
# when none more came up for this long. A fixed deadline for all of them failed 20 companions
# on a host so loaded that they took over 180 s in all, while they still came up one by one.
COMPANION_START_S = 180.0


class StartWatch:
    """Whether starting companions has stalled: no further one reporting for `stall_s`
    (seconds of the caller's monotonic clock, passed in)."""

    def __init__(self, stall_s: float, now_s: float) -> None:
        self.stall_s = stall_s
        self.count = 0
        self.since_s = now_s

    def stalled(self, count: int, now_s: float) -> bool:
        if count > self.count:
            self.count, self.since_s = count, now_s
        return now_s - self.since_s > self.stall_s


def _tool(name: str) -> list[str]:
    exe = BIN / name
    if exe.exists():
        return [str(exe)]
    module = {"sim-vehicle": "sim_vehicle.cli", "cap-companion": "cap_companion.cli"}[name]
    return [sys.executable, "-m", module]


# Each command-line override and the config key it sets: the value goes through the same
# loader and checks as the YAML file (config.py, live_config.py), so a bad one fails at once
# with the key named.
OVERRIDE_KEYS = {"uavs": ("n_uavs",), "duration_s": ("mission", "duration_s"),
                 "speedup": ("sim", "speedup"), "speed_m_s": ("speed_m_s",)}


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def apply_overrides(cfg: LiveConfig, args: argparse.Namespace) -> LiveConfig:
    """`cfg` with the command line's overrides, re-validated; ConfigError names the flag."""
    data = to_plain(cfg)
    given = []
    for dest, key in OVERRIDE_KEYS.items():
        value = getattr(args, dest, None)
        if value is not None:
            node = data
            for part in key[:-1]:
                node = node[part]
            node[key[-1]] = value
            given.append(dest)
    model = getattr(args, "model", None)
    beta, f = getattr(args, "beta", None), getattr(args, "f", None)
    if model is not None or beta is not None or f is not None:
        name = model or cfg.model.name
        entry = dict(data["model"]) if name == cfg.model.name else {"name": name}
        if beta is not None:
            if name not in ("cap", "bscap"):
                raise ConfigError("--beta applies to the cap and bscap models only")
            entry["beta"] = beta
            given.append("beta")
        if f is not None:
            if name != "cacoc2":
                raise ConfigError("--f applies to the cacoc2 model only")
            entry["flock_weight"] = f
            given.append("f")
        data["model"] = entry
    try:
        return load_live_config(data)
    except ConfigError as exc:
        flags = ", ".join(f"{_flag(d)} {getattr(args, d)}" for d in given)
        raise ConfigError(f"{exc} (with {flags})" if flags else str(exc)) from exc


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


def check_ports_free(cfg: LiveConfig) -> None:
    """RuntimeError naming the first TCP port the simulator needs that someone else holds.

    Checked before anything starts: otherwise the simulator dies on the bind while the
    launcher, finding the port open (held by the other process), waits for companions that
    are talking to a stranger."""
    for k in range(cfg.n_uavs):
        for serial, port in enumerate(serial_tcp_ports(cfg.mavlink_instance, k)):
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                # As sim-vehicle binds: a port in TIME_WAIT from an earlier run is free.
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(("127.0.0.1", port))
                except OSError as exc:
                    raise RuntimeError(
                        f"TCP port {port} (SERIAL{serial} of UAV {k}) is already in use "
                        f"({exc.strerror}): another simulator running? choose another "
                        f"mavlink_instance in the config") from None


def _swarm_t_s(lines: Iterable[dict[str, Any]]) -> float:
    """The swarm's vehicle time from the companions' latest status lines: the least of
    theirs (0 before any reports)."""
    return min((d["t_s"] for d in lines), default=0.0)


class Progress:
    """Aggregates the companions' JSON status lines."""

    def __init__(self, cfg: LiveConfig) -> None:
        self.cfg = cfg
        self.lock = threading.Lock()
        self.latest: dict[int, dict[str, Any]] = {}
        self.cover = metrics.CoverageCounter(1, cfg.swarm.grid.n_cells_y,
                                             cfg.swarm.grid.n_cells_x)
        self.t0 = time.monotonic()
        self.last_tx = 0
        self.last_wall = self.t0
        # Set when a companion reports a new phase: the launcher looks at once.
        self.phase_changed = threading.Event()

    def mission_over(self, end_s: float, n_alive: int) -> bool:
        """Every live companion reports, past `end_s` of vehicle time, in RTL or DONE (a dead
        one's UAV no longer counts)."""
        with self.lock:
            latest = list(self.latest.values())
        return (len(latest) == n_alive and all(d.get("phase") in ("RTL", "DONE")
                                               for d in latest)
                and _swarm_t_s(latest) >= end_s)

    def feed(self, line: str) -> None:
        try:
            d = json.loads(line)
            uav = int(d["uav"])
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            if d.get("phase") != self.latest.get(uav, {}).get("phase"):
                self.phase_changed.set()
            self.latest[uav] = d
            cells = d.get("new_cells") or []
            if cells:
                self.cover.enter(np.zeros(len(cells), np.int64), np.array(cells),
                                 float(d.get("t_s", 0.0)))

    def frame(self) -> tuple[dict[int, dict[str, Any]], np.ndarray, float]:
        """What the live view shows: each companion's latest line, the swarm's cell entry
        counts and coverage (copies)."""
        with self.lock:
            return (dict(self.latest), self.cover.counts[0].copy(),
                    float(self.cover.coverage[0]))

    def forget(self, uav: int) -> None:
        """A dead companion's last line must not stand for its UAV (it would hold the run's
        end forever); a restarted one reports afresh."""
        with self.lock:
            self.latest.pop(uav, None)

    def t_s(self) -> float:
        """The swarm's vehicle time: the least of the companions' (without touching the
        hello rate's count, which snapshot() advances)."""
        with self.lock:
            return _swarm_t_s(self.latest.values())

    def security(self) -> dict[str, Any]:
        """Suspicious hello traffic the companions counted (their last status lines): by
        reason over the swarm, and the total per UAV."""
        with self.lock:
            latest = dict(self.latest)
        by_reason: dict[str, int] = {}
        per_uav: dict[str, int] = {}
        for uav, d in sorted(latest.items()):
            counts = d.get("security") or {}
            for reason, n in counts.items():
                by_reason[reason] = by_reason.get(reason, 0) + int(n)
            per_uav[str(uav)] = sum(int(n) for n in counts.values())
        kernel = {str(u): int(d.get("kernel_drops", 0)) for u, d in sorted(latest.items())}
        return {"total": sum(by_reason.values()), "by_reason": dict(sorted(by_reason.items())),
                "per_uav": per_uav, "kernel_drops": sum(kernel.values()),
                "kernel_drops_per_uav": kernel}

    def patches_withheld(self) -> int:
        """Admitted hellos whose patch the companions did not merge (too many fresh cells:
        hello_guard.max_saturated_cells), over the swarm (their last status lines)."""
        with self.lock:
            return sum(int(d.get("patches_withheld", 0)) for d in self.latest.values())

    def reporting(self) -> int:
        with self.lock:
            return len(self.latest)

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            latest = dict(self.latest)
            coverage = float(self.cover.coverage[0])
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
        t = _swarm_t_s(latest.values())
        return {"t_s": t, "coverage": coverage, "ncc": ncc,
                "anc": anc, "hellos_per_s": rate, "phases": phases, "reporting": len(latest),
                "wall_s": now - self.t0}


# Flight beyond the mission a pack is sized for: the climb to the start, the RTL home.
PACK_MARGIN_S = 600.0


def write_airframe_parm(cfg: LiveConfig, out_dir: Path) -> Path:
    """out_dir/airframe.parm: the airframe the batch simulator flies (bank limit, loiter
    radius, speeds), for sim-vehicle's --defaults, so the live swarm flies it too rather than
    ArduPlane's defaults (65 deg bank); and a pack, with the monitor's BATT_CAPACITY, that
    lasts the mission with 30 % left (the default 3300 mAh counts down to 0 % about 23
    minutes into it at 20 m/s)."""
    values = params.airframe_parameters(dynamics.AirframeParams(), guidance.GuidanceParams(),
                                        cfg.speed_m_s)
    flight_s = cfg.mission.start_s + cfg.mission.duration_s + PACK_MARGIN_S
    values.update(params.pack_parameters(flight_s, cfg.speed_m_s))
    path = out_dir / "airframe.parm"
    path.write_text(params.parm_text(values, "cap-swarm: the batch simulator's airframe"))
    return path


def run(cfg: LiveConfig, out_dir: Path, run_id: str, quiet: bool = False,
        restarts: int = 0, foxglove: tuple[str, int] | None = None) -> dict[str, Any]:
    """Fly the swarm; `restarts`: how many times a companion that dies is started again.

    Ends at the mission's end (every live companion in RTL or DONE), on SIGINT/SIGTERM, when
    the simulator dies (result["failed"] says so) or when no companion is left."""
    check_ports_free(cfg)
    warm_s = warm_compiled_core(cfg.model)
    if warm_s > 5.0 and not quiet:
        print(f"cap-swarm: compiled the core's loops in {warm_s:.0f} s (a cold numba cache); "
              "the companions load them", file=sys.stderr, flush=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.sim.quiet_streams and not cfg.link.quiet_streams:
        # N companions beside their simulator on one host: each stops what it does not read.
        cfg = dataclasses.replace(cfg, link=dataclasses.replace(cfg.link, quiet_streams=True))
    if cfg.sim.signing and cfg.mavlink_signing_key_file is None:
        # A key of the run's own: nothing from an earlier run (or another swarm) is valid.
        key_path = out_dir / "signing.key"
        write_key(key_path)
        cfg = dataclasses.replace(cfg, mavlink_signing_key_file=str(key_path.resolve()))
    if (cfg.sim.hello_keys and cfg.hello_key_file is None and not cfg.hello_public_keys):
        # Per-run Ed25519 identities: each companion signs only as itself, and hellos of an
        # earlier run (other keys, other epoch) are refused.
        cfg = write_hello_keys(cfg, out_dir / "keys")
    config_path = out_dir / "config.yaml"
    config_path.write_text(resolved_yaml(cfg))
    airframe_path = write_airframe_parm(cfg, out_dir)
    homes = home_positions(cfg)
    # The run's time anchor: every process stamps log_time = anchor + simulated time, so the
    # files of one run line up (swarm_shared/timebase.py). With mission.clock utc it is the
    # mission's epoch, the UTC the simulator's SYSTEM_TIME counts from (its --start-time
    # follows the anchor): companions on the UTC clock then count what the vehicle clock does.
    epoch_s = cfg.mission.epoch_unix_s if cfg.mission.clock == "utc" else None
    anchor_ns = time.time_ns() if epoch_s is None else round(epoch_s * 1e9)
    anchor = str(anchor_ns)
    g = cfg.swarm.grid
    origin = cfg.geo
    sim_cmd = [*_tool("sim-vehicle"), "--count", str(cfg.n_uavs), "--instance",
               str(cfg.mavlink_instance), "--speedup", f"{cfg.sim.speedup:g}",
               "--flavour", cfg.sim.flavour, "--rate-hz", f"{cfg.sim.rate_hz:g}",
               "--log", str(out_dir), "--heading-deg", f"{cfg.swarm.start.heading_deg:g}",
               "--fence-origin", f"{origin.origin_lat_deg},{origin.origin_lon_deg}",
               "--fence-size-m", f"{g.width_m:g},{g.height_m:g}", "--fence-margin-m", "500",
               "--defaults", str(airframe_path), "--time-anchor-unix-ns", anchor, "--quiet",
               *cfg.sim.extra_args]
    if cfg.sim.pace_max_lag_s is not None:
        sim_cmd += ["--pace-max-lag-s", f"{cfg.sim.pace_max_lag_s:g}"]
    for lat, lon, alt in homes:
        sim_cmd += ["--home", f"{lat:.8f},{lon:.8f},{alt:.1f}"]
    if cfg.mavlink_signing_key_file is not None:
        sim_cmd += ["--signing-key", cfg.mavlink_signing_key_file,
                    "--signing-state", str(out_dir / "sim.signing.json")]

    def companion_cmd(k: int) -> list[str]:
        return [*_tool("cap-companion"), "--config", str(config_path), "--uav-id", str(k),
                "--log-dir", str(out_dir.parent), "--run-id", out_dir.name,
                "--time-anchor-unix-ns", anchor, "--quiet",
                # The live view shows each UAV's own map: only then is it worth the pipe.
                *(["--live-map"] if foxglove is not None else [])]

    sim: subprocess.Popen | None = None
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    def say(text: str) -> None:
        print(f"cap-swarm: {text}", file=sys.stderr, flush=True)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    progress = Progress(cfg)
    companions = Companions(cfg.n_uavs, companion_cmd, out_dir, on_line=progress.feed,
                            forget=progress.forget, restarts=restarts,
                            preexec_fn=_yield_to_sim(cfg.sim.companion_nice))
    ended, failed = "interrupted", None
    sigkilled: list[int] = []
    view = publisher = None
    if foxglove is not None:
        from .adapters.foxglove_live import LiveView
        from .live_view import SwarmPublisher

        view = LiveView(*foxglove, name=f"cap-swarm {run_id}",
                        channels=SwarmPublisher.topics(cfg.n_uavs))
        publisher = SwarmPublisher(view, cfg, anchor_ns)
        print(f"cap-swarm: live view on ws://{foxglove[0]}:{view.port} (Foxglove: open "
              "connection, Foxglove WebSocket)", flush=True)
    last_view = 0.0
    try:
        # Companions first: N processes loading numpy at once would starve a running
        # simulator's clock. They retry the vehicle link until the simulator listens.
        companions.start_all()
        watch = StartWatch(COMPANION_START_S, time.monotonic())
        while progress.reporting() < cfg.n_uavs and not stop.is_set():
            started = progress.reporting()
            if len(companions.alive()) < cfg.n_uavs:
                raise RuntimeError(f"only {started} of {cfg.n_uavs} companions started: "
                                   "one exited (see uav<K>.log)")
            if watch.stalled(started, time.monotonic()):
                raise RuntimeError(f"only {started} of {cfg.n_uavs} companions started, and "
                                   f"none more in {COMPANION_START_S:.0f} s (see uav<K>.log)")
            time.sleep(0.1)
        with open(out_dir / "sim.log", "w") as sim_log:
            sim = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT,
                                   start_new_session=True)
        _wait_port(tcp_port(cfg.mavlink_instance), 60.0, sim)
        end_s = cfg.mission.end_s
        last_print = 0.0
        while not stop.is_set():
            # Not a fixed sleep: a phase change (the last UAV going RTL) ends the run now.
            progress.phase_changed.wait(0.25)
            progress.phase_changed.clear()
            if sim.poll() is not None:
                ended = failed = f"sim-vehicle died ({describe_exit(sim.returncode)})"
                say(f"{failed} at t = {progress.t_s():.0f} s; stopping the "
                    "companions (see sim.log)")
                break
            for gone in companions.check(progress.t_s()):
                then = ("restarting it" if gone.restarted else
                        "the run goes on without it (cap-swarm run --restart N brings a "
                        "companion back)")
                say(f"the companion of UAV {gone.uav} {describe_exit(gone.code)} at t = "
                    f"{gone.t_s:.0f} s (see uav{gone.uav}.log); {then}")
            alive = companions.alive()
            if not alive:
                ended = "all companions exited"
                break
            if publisher is not None and time.monotonic() - last_view >= 1.0:
                last_view = time.monotonic()
                publisher.publish(*progress.frame())
            if progress.mission_over(end_s, len(alive)):
                ended = "mission complete"
                if not quiet:
                    print(_progress_line(progress.snapshot(), cfg), flush=True)
                break
            if time.monotonic() - last_print >= 2.0:
                last_print = time.monotonic()
                snap = progress.snapshot()
                if not quiet:
                    print(_progress_line(snap, cfg), flush=True)
    finally:
        companions.stopping = True
        sigkilled = stop_swarm(companions.all_procs(), sim)
        companions.drain()
        if view is not None:
            view.close()
        for s, h in old.items():
            signal.signal(s, h)
    if sigkilled:
        say(f"{len(sigkilled)} process(es) ignored SIGTERM for {STOP_GRACE_S:g} s and were "
            "killed")
    salvaged = salvage_unfinished(sorted(out_dir.glob("*.mcap")))
    for item in salvaged:
        say(f"{item['file']} was unfinished: salvaged {item['messages']} messages into it "
            f"(the original is kept as {item['kept_as']}; it stopped at: "
            f"{item['stopped_at']})")
    logs_cfg, logs = replay.read_run(out_dir)
    if not any(lg.t_s.size for lg in logs):
        raise RuntimeError(f"{ended}, and no companion logged a position: no metrics "
                           "(see sim.log and uav<K>.log)")
    result = replay.compute_metrics(logs_cfg, logs)
    # Vehicle time of the last position logged: how far past the mission's end it flew.
    last_t_s = max(float(lg.t_s[-1]) for lg in logs if lg.t_s.size)
    result.update({"run_id": run_id, "ended": ended, "failed": failed,
                   "last_t_s": round(last_t_s, 2),
                   "wall_s": round(progress.snapshot()["wall_s"], 1),
                   "speedup": cfg.sim.speedup,
                   "exit_codes": [p.returncode for p in
                                  ([sim] if sim else []) + companions.all_procs()],
                   "companion_exits": [e.as_dict() for e in companions.exits],
                   "sigkilled": len(sigkilled),
                   "salvaged": [item["file"] for item in salvaged],
                   "hello_auth": ("ed25519" if cfg.hello_public_keys else
                                  "hmac" if cfg.hello_key_file else "none"),
                   "security": progress.security(),
                   "patches_withheld": progress.patches_withheld()})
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


def _keygen(path: Path, from_passphrase: bool) -> int:
    key = None
    if from_passphrase:
        passphrase = (getpass.getpass("passphrase: ") if sys.stdin.isatty()
                      else sys.stdin.readline().rstrip("\n"))
        if not passphrase:
            print("cap-swarm: keygen: empty passphrase", file=sys.stderr)
            return 2
        key = key_from_passphrase(passphrase)
    try:
        write_key(path, key)
    except OSError as exc:
        print(f"cap-swarm: keygen: cannot write {path} ({exc.strerror})", file=sys.stderr)
        return 1
    print(f"cap-swarm: wrote {path} (owner read/write only)")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cap-swarm", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="fly a simulated swarm")
    r.add_argument("config")
    r.add_argument("--uavs", type=int)
    r.add_argument("--model", choices=sorted(MODEL_CLASSES))
    r.add_argument("--beta", type=float, help="CAP or BS-CAP beta")
    r.add_argument("--f", type=float, help="CACOC2 flocking weight")
    r.add_argument("--duration-s", type=float, help="mission (search) length, vehicle time")
    r.add_argument("--speedup", type=float)
    r.add_argument("--speed-m-s", type=float)
    r.add_argument("--out", type=Path, help="run directory (default logs/<run-id>)")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--restart", type=int, default=0, metavar="N",
                   help="start a companion that dies again, up to N times per UAV "
                        "(default 0: the run goes on without it)")
    k = sub.add_parser("keygen", help="write a MAVLink signing key file (64 hex digits)")
    k.add_argument("file", type=Path)
    k.add_argument("--from-passphrase", action="store_true",
                   help="derive it from a passphrase read from stdin, as MAVProxy's `signing "
                        "setup` and Mission Planner do (SHA-256), instead of a random key")
    r.add_argument("--foxglove", metavar="[HOST:]PORT",
                   help="serve a live Foxglove WebSocket view (host default 127.0.0.1)")
    args = ap.parse_args(argv)
    if args.command == "keygen":
        return _keygen(args.file, args.from_passphrase)
    logging.basicConfig(level=logging.WARNING, format="cap-swarm: %(message)s")
    try:
        cfg = apply_overrides(load_live_config(args.config), args)
        if args.restart < 0:
            raise ConfigError(f"--restart {args.restart}: a number of restarts, >= 0")
        foxglove = None
        if args.foxglove is not None:
            from .adapters.foxglove_live import parse_host_port

            foxglove = parse_host_port(args.foxglove)
    except (ConfigError, ValueError) as exc:
        print(f"cap-swarm: config error: {exc}", file=sys.stderr)
        return 2
    run_id = args.out.name if args.out else default_run_id()
    out = args.out or Path("logs") / run_id
    print(f"cap-swarm: {cfg.n_uavs} UAVs, {cfg.model.name} ({cfg.model.param:g}), "
          f"{cfg.speed_m_s:g} m/s, mission {cfg.mission.duration_s:g} s from t = "
          f"{cfg.mission.start_s:g} s, speedup {cfg.sim.speedup:g} -> {out}", flush=True)
    try:
        res = run(cfg, out, run_id, quiet=args.quiet, restarts=args.restart,
                  foxglove=foxglove)
    except RuntimeError as exc:
        print(f"cap-swarm: {exc}", file=sys.stderr)
        return 1
    tc = "not reached" if res["tc_s"] is None else f"{res['tc_s']:.0f} s"
    print(f"cap-swarm: {res['ended']} after {res['wall_s']} s wall. Tc (90 %) {tc}, coverage "
          f"{res['coverage']*100:.1f} %, fairness {res['fairness']:.3f}, NCC {res['ncc']:.2f}, "
          f"ANC {res['anc']:.2f}; {res['decisions']} decisions, {res['hellos_sent']} hellos "
          f"sent. Wrote {out / 'metrics.json'} and {out / 'run.png'}")
    lost = sorted({e["uav"] for e in res["companion_exits"] if not e["restarted"]})
    if lost:
        print(f"cap-swarm: flown without the companion of UAV(s) "
              f"{', '.join(map(str, lost))} after it died", file=sys.stderr)
    if res["failed"]:
        print(f"cap-swarm: the run failed: {res['failed']}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
