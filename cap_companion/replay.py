"""`cap-replay`: MCAP logs of a live run back into the paper's metrics, plots, and a re-run of
every logged decision through the same core decide().

  cap-replay metrics RUN_DIR   Tc, F, NCC, ANC (as DESIGN.md defines them) -> metrics.json
  cap-replay plot RUN_DIR      trajectories and coverage over time -> run.png
  cap-replay check RUN_DIR     re-decide every logged decision from its logged inputs
  cap-replay tlog RUN_DIR --uav K [-o FILE]   a UAV's MAVLink traffic as a .tlog
  cap-replay merge RUN_DIR [-o FILE]          the whole run in one MCAP file (Foxglove)
  cap-replay whatif RUN_DIR --model M [--beta B] [--f F] [--param K=V]
                               another model's choices at every logged decision
  cap-replay rerun RUN_DIR [--uav K]          re-fly every companion from its recorded
                                              inputs, compare its outputs bit for bit
  cap-replay serve RUN_DIR [--speed X] [--foxglove [HOST:]PORT] [--once]
                                              play the run into a Foxglove WebSocket

Time zero of the metrics is the mission start (the swarm's common search start). A file cut
short by a killed process is read up to its last complete chunk (mcap-salvage makes such a
file whole again).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from swarm_shared import timebase
from swarm_shared.mcap_log import encode_json

from . import decision_log
from .config import ConfigError
from .core import connectivity, draws, metrics
from .core.mobility import decide
from .live_config import LiveConfig, load_live_config

log = logging.getLogger("cap.replay")


@dataclass
class UavLog:
    uav_id: int
    t_s: np.ndarray  # state times
    pos_enu_m: np.ndarray  # (T, 2)
    phase: list[str]
    cells: list[tuple[float, int, int]] = field(default_factory=list)  # (t_s, ix, iy)
    decisions: list[dict[str, Any]] = field(default_factory=list)
    hello_rx: int = 0
    hello_tx: int = 0
    events: list[dict[str, Any]] = field(default_factory=list)


def _messages(path: Path, log_time_order: bool = True):
    """(topic, log_time_ns, data) of every message; a truncated file is read to its end.
    `log_time_order=False`: in the order they were written."""
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            reader.get_summary()
            for _schema, channel, msg in reader.iter_messages(log_time_order=log_time_order):
                yield channel.topic, msg.log_time, msg.data
            return
        except Exception:  # unfinished file: fall back to streaming
            f.seek(0)
    from mcap.records import Channel, Message

    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and record.channel_id in channels:
                    yield channels[record.channel_id], record.log_time, record.data
        except Exception:  # the cut: keep what was complete
            return


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """A file's metadata records by name (the last of a name wins; a truncated file is read
    to its cut)."""
    from mcap.records import Metadata

    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Metadata):
                    out[record.name] = dict(record.metadata)
        except Exception:  # the cut: keep what was complete
            pass
    return out


def uav_files(run_dir: Path) -> dict[int, list[Path]]:
    """Each UAV's files (a restarted companion's uav3-1.mcap after uav3.mcap), by UAV id."""
    files, ignored = run_files(run_dir)
    for p in ignored:
        log.warning("ignored %s: not a companion log of the run (uav<K>.mcap or "
                    "uav<K>-<N>.mcap)", p.name)
    if not files:
        raise FileNotFoundError(f"{run_dir}: no uav*.mcap files")
    return {uav: sorted(paths, key=_restart_of) for uav, paths in sorted(files.items())}


def utc_of(path: Path) -> Callable[[int], int]:
    """log_time -> UTC ns for one file, new (anchored) or old (simulated ns) alike."""
    meta = read_metadata(path).get("run", {})
    shift = timebase.utc_anchor_ns(meta) - timebase.log_anchor_ns(meta)
    return lambda log_time: int(log_time) + shift


def read_config(run_dir: Path) -> LiveConfig:
    """The resolved config the run recorded (run_dir/config.yaml or an MCAP attachment)."""
    path = run_dir / "config.yaml"
    if path.exists():
        return load_live_config(path)
    for mcap_path in (p for paths in run_files(run_dir)[0].values() for p in paths):
        with open(mcap_path, "rb") as f:
            try:
                for att in make_reader(f).iter_attachments():
                    if att.name == "config.yaml":
                        return load_live_config(yaml.safe_load(att.data.decode()))
            except Exception:  # try the next file
                continue
    raise FileNotFoundError(f"{run_dir}: no config.yaml and no MCAP attachment with one")


# A run's companion logs: uav3.mcap, and uav3-1.mcap, uav3-2.mcap of restarted companions.
RUN_FILE = re.compile(r"uav(?P<uav>[0-9]+)(?:-[0-9]+)?\.mcap")


def run_files(run_dir: Path) -> tuple[dict[int, list[Path]], list[Path]]:
    """The companion logs of a run by UAV id, and the other .mcap files beside them (a
    salvage's uav2.salvaged.mcap, its kept uav2.truncated.mcap, a copy), which are not
    part of the run and are left out."""
    files: dict[int, list[Path]] = {}
    ignored = []
    for p in sorted(run_dir.glob("*.mcap")):
        m = RUN_FILE.fullmatch(p.name)
        if m is None:
            if p.name != "sim.mcap":
                ignored.append(p)
            continue
        files.setdefault(int(m["uav"]), []).append(p)
    return files, ignored


def _uav_of(path: Path) -> int:
    """uav3.mcap and a restarted companion's uav3-1.mcap both belong to UAV 3."""
    m = RUN_FILE.fullmatch(path.name)
    if m is None:
        raise ValueError(f"{path.name} is not a companion log (uav<K>.mcap, uav<K>-<N>.mcap)")
    return int(m["uav"])


def _restart_of(path: Path) -> int:
    parts = path.stem.split("-")
    return int(parts[1]) if len(parts) > 1 else 0


def read_uav(paths: list[Path]) -> UavLog:
    """One UAV's log from its file and those of restarted companions, in time order."""
    uav_id = _uav_of(paths[0])
    t, pos, phase = [], [], []
    log = UavLog(uav_id, np.zeros(0), np.zeros((0, 2)), [])
    prefix = f"/uav{uav_id}/"
    messages = (m for p in paths for m in _messages(p))
    for topic, _log_time, data in messages:
        kind = topic.removeprefix(prefix)
        if kind == "state":
            d = json.loads(data)
            t.append(d["t_s"])
            pos.append(d["pos_enu_m"])
            phase.append(d["phase"])
        elif kind == "cells":
            d = json.loads(data)
            log.cells.append((d["t_s"], d["cell"][0], d["cell"][1]))
        elif kind == "decision":
            log.decisions.append(json.loads(data))
        elif kind == "hello_rx":
            log.hello_rx += json.loads(data).get("fate") == "queued"
        elif kind == "hello_tx":
            log.hello_tx += 1
        elif kind == "events":
            d = json.loads(data)
            try:
                log.events.append(json.loads(d["message"]))
            except (KeyError, ValueError):
                continue
    order = np.argsort(np.array(t, dtype=np.float64), kind="stable")
    log.t_s = np.array(t, dtype=np.float64)[order]
    log.pos_enu_m = np.array(pos, dtype=np.float64).reshape(-1, 2)[order]
    log.phase = [phase[i] for i in order]
    return log


def read_run(run_dir: Path) -> tuple[LiveConfig, list[UavLog]]:
    cfg = read_config(run_dir)
    files = uav_files(run_dir)
    return cfg, [read_uav(files[k]) for k in sorted(files)]


def positions_at(log: UavLog, t_s: np.ndarray) -> np.ndarray:
    """Last logged position at or before each time (NaN before the first)."""
    idx = np.searchsorted(log.t_s, t_s, side="right") - 1
    out = np.full((len(t_s), 2), np.nan)
    ok = idx >= 0
    out[ok] = log.pos_enu_m[idx[ok]]
    return out


_RUN0 = np.zeros(1, np.int64)


def compute_metrics(cfg: LiveConfig, logs: list[UavLog]) -> dict[str, Any]:
    """The paper's metrics of a live run, over the mission (start .. end or last log)."""
    grid = cfg.swarm.grid
    start = cfg.mission.start_s
    last = max(float(lg.t_s[-1]) for lg in logs if lg.t_s.size) if logs else start
    end = min(cfg.mission.end_s, last)
    entries = sorted((t, x, y) for lg in logs for (t, x, y) in lg.cells if t <= end)
    cover = metrics.CoverageCounter(1, grid.n_cells_y, grid.n_cells_x)
    curve_t, curve_v = [], []
    for t, x, y in entries:
        if cover.enter(_RUN0, np.array([[x, y]]), t - start)[0]:
            curve_t.append(t - start)
            curve_v.append(float(cover.coverage[0]))
    counts, covered, tc = cover.counts[0], int(cover.covered[0]), float(cover.tc_s[0])
    samples = np.arange(start, end + 1e-9, cfg.swarm.metric_period_s)
    pos = np.stack([positions_at(lg, samples) for lg in logs], axis=1)  # (T, N, 2)
    flying = ~np.isnan(pos).any(axis=(1, 2))
    ncc = anc = bs_connected = math.nan
    if flying.any():
        links = connectivity.adjacency(pos[flying], cfg.swarm.tx_m)
        ncc = float(connectivity.n_components(links).mean())
        anc = float(connectivity.mean_degree(links).mean())
        bs_connected = float(connectivity.base_station_fraction(
            pos[flying], cfg.swarm.base_station_enu_m, cfg.swarm.tx_m).mean())
    fairness = float(metrics.jain_fairness(counts[None])[0])
    return {
        "n_uavs": len(logs), "model": cfg.model.name, "param": cfg.model.param,
        "speed_m_s": cfg.speed_m_s, "mission_start_s": start, "mission_s": end - start,
        "tc_s": None if math.isnan(tc) else round(tc, 3),
        "coverage": covered / grid.n_cells, "fairness": fairness, "ncc": ncc, "anc": anc,
        "bs_connected": bs_connected,
        "samples": int(flying.sum()), "decisions": sum(len(lg.decisions) for lg in logs),
        "hellos_sent": sum(lg.hello_tx for lg in logs),
        "hellos_received": sum(lg.hello_rx for lg in logs),
        "coverage_curve": {"t_s": curve_t[::10], "coverage": curve_v[::10]},
    }


def check_decisions(cfg: LiveConfig, logs: list[UavLog]) -> dict[str, Any]:
    """Re-run each logged decision from its logged inputs; count agreements."""
    key = draws.run_key(cfg.seed)
    checked = agreed = 0
    mismatches = []
    for lg in logs:
        for rec in lg.decisions:
            sit = decision_log.situation(rec, cfg.swarm, cfg.speed_m_s, cfg.n_uavs, key,
                                         lg.uav_id)
            dec = decide(cfg.model, sit.rules, sit.obs)
            checked += 1
            # Every computed field, as the log spells it (NaN is null in JSON): a record
            # whose P', K, alpha or W were altered fails even when its choice stands.
            again = json.loads(encode_json(decision_log.result_fields(dec)))
            differ = [k for k in decision_log.RESULT_FIELDS if again[k] != rec.get(k)]
            agreed += not differ
            if differ and len(mismatches) < 10:
                mismatches.append({"uav": lg.uav_id, "t_s": rec["t_s"], "fields": differ,
                                   "logged": rec["choice"], "replayed": int(dec.choice[0])})
    return {"checked": checked, "agreed": agreed, "mismatches": mismatches}


def plot_run(cfg: LiveConfig, logs: list[UavLog], out_png: Path,
             result: dict[str, Any] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = cfg.swarm.grid
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(14, 6.5),
                                  gridspec_kw={"width_ratios": [1.1, 1]})
    counts = np.zeros((grid.n_cells_y, grid.n_cells_x))
    for lg in logs:
        for t, x, y in lg.cells:
            if 0 <= x < grid.n_cells_x and 0 <= y < grid.n_cells_y and t <= cfg.mission.end_s:
                counts[y, x] += 1
    ax.imshow(counts, origin="lower", extent=(0, grid.width_m, 0, grid.height_m),
              cmap="Greys", alpha=0.5)
    for lg in logs:
        sel = np.array([p == "SEARCH" for p in lg.phase], bool)
        if sel.any():
            ax.plot(lg.pos_enu_m[sel, 0], lg.pos_enu_m[sel, 1], lw=0.5)
    ax.set_xlim(-200, grid.width_m + 200)
    ax.set_ylim(-200, grid.height_m + 200)
    ax.set_aspect("equal")
    ax.set_title(f"{len(logs)} UAVs, {cfg.model.name} ({cfg.model.param:g}), "
                 f"{cfg.speed_m_s:g} m/s: trajectories over cell entry counts")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    res = result or compute_metrics(cfg, logs)
    curve = res["coverage_curve"]
    ax2.plot(curve["t_s"], np.array(curve["coverage"]) * 100)
    ax2.axhline(90, color="grey", ls=":")
    tc = res["tc_s"]
    ax2.set_title(f"coverage; Tc = {tc:.0f} s" if tc is not None else "coverage (90 % not reached)")
    ax2.set_xlabel("mission time (s)")
    ax2.set_ylabel("cells scanned (%)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def _serve(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .adapters.foxglove_live import LiveView, parse_host_port
    from .serve import run_channels, serve_run

    try:
        host, port = parse_host_port(args.foxglove)
    except ValueError as exc:
        print(f"cap-replay: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    view = LiveView(host, port, name=f"cap-replay {args.run_dir.name}",
                    channels=run_channels(args.run_dir))
    print(f"cap-replay: serving {args.run_dir} on ws://{host}:{view.port} "
          f"at {args.speed:g}x", flush=True)
    try:
        print(json.dumps(serve_run(args.run_dir, view, args.speed, stop, args.once)))
    finally:
        view.close()
    return 0


def _whatif(args: argparse.Namespace) -> int:
    from .config import ConfigError
    from .whatif import model_of, whatif

    params: dict[str, Any] = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            print(f"cap-replay: --param {item!r}: NAME=VALUE", file=sys.stderr)
            return 2
        params[name] = yaml.safe_load(value)
    if args.beta is not None:
        params["beta"] = args.beta
    if args.f is not None:
        params["flock_weight"] = args.f
    try:
        other = model_of(args.model, params)
    except ConfigError as exc:
        print(f"cap-replay: {exc}", file=sys.stderr)
        return 2
    print(encode_json(whatif(args.run_dir, other, args.out)).decode())
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cap-replay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    for name, what in (("metrics", "Tc, F, NCC, ANC -> RUN_DIR/metrics.json"),
                       ("plot", "trajectories and coverage -> RUN_DIR/run.png"),
                       ("check", "re-decide every logged decision from its logged inputs")):
        sub.add_parser(name, help=what).add_argument("run_dir", type=Path)
    t = sub.add_parser("tlog", help="a UAV's MAVLink traffic as a .tlog")
    t.add_argument("run_dir", type=Path)
    t.add_argument("--uav", type=int, required=True, help="UAV id")
    t.add_argument("-o", "--out", type=Path, help="default RUN_DIR/uav<K>.tlog")
    m = sub.add_parser("merge", help="the whole run in one MCAP file, for Foxglove")
    m.add_argument("run_dir", type=Path)
    m.add_argument("-o", "--out", type=Path, help="default RUN_DIR/run.mcap")
    w = sub.add_parser("whatif", help="what another model would have chosen at every "
                       "logged decision, from the same inputs")
    w.add_argument("run_dir", type=Path)
    w.add_argument("--model", required=True, help="cap, pheromone or cacoc2")
    w.add_argument("--beta", type=float, help="CAP beta")
    w.add_argument("--f", type=float, help="CACOC2 flocking weight")
    w.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="any other parameter of the model (repeatable)")
    w.add_argument("-o", "--out", type=Path,
                   help="prefix of the CSV and PNG (default RUN_DIR/whatif-MODEL-PARAM)")
    r = sub.add_parser("rerun", help="re-fly each companion from its recorded inputs and "
                       "compare every output, bit for bit")
    r.add_argument("run_dir", type=Path)
    r.add_argument("--uav", type=int, help="only this UAV's files")
    v = sub.add_parser("serve", help="play a finished run into a Foxglove WebSocket server")
    v.add_argument("run_dir", type=Path)
    v.add_argument("--speed", type=float, default=10.0, help="x vehicle time (default 10)")
    v.add_argument("--foxglove", default="127.0.0.1:8765", metavar="[HOST:]PORT",
                   help="where to serve (default 127.0.0.1:8765; port 0: any free one)")
    v.add_argument("--once", action="store_true", help="one pass, then exit")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="cap-replay: %(message)s")
    try:
        if args.command == "serve":
            return _serve(args)
        if args.command == "rerun":
            from .rerun import rerun_run

            results = rerun_run(args.run_dir, args.uav)
            for res in results:
                print(encode_json(res).decode())
            if any("error" in res for res in results):
                return 2
            return 0 if all(res["identical"] for res in results) else 1
        if args.command == "whatif":
            return _whatif(args)
        if args.command == "merge":
            from .merge import merge_run

            print(json.dumps(merge_run(args.run_dir, args.out or args.run_dir / "run.mcap")))
            return 0
        if args.command == "tlog":
            from .tlog import export_tlog

            res = export_tlog(args.run_dir, args.uav,
                              args.out or args.run_dir / f"uav{args.uav}.tlog")
            print(json.dumps(res))
            return 0
        cfg, logs = read_run(args.run_dir)
    except (FileNotFoundError, ConfigError) as exc:
        print(f"cap-replay: {exc}", file=sys.stderr)
        return 2
    if args.command == "metrics":
        res = compute_metrics(cfg, logs)
        (args.run_dir / "metrics.json").write_text(json.dumps(res, indent=1))
        print(json.dumps({k: v for k, v in res.items() if k != "coverage_curve"}))
    elif args.command == "plot":
        print(plot_run(cfg, logs, args.run_dir / "run.png"))
    else:
        res = check_decisions(cfg, logs)
        print(json.dumps(res))
        return 0 if res["checked"] == res["agreed"] else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
