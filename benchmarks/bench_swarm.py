"""The live swarm's speed limit on this machine: for 20 and 40 UAVs, the largest speedup at
which one sim-vehicle plus N cap-companion processes run with the simulated clock lagging
less than 2 % and more than 99 % of in-range hellos delivered; and CPU and memory per
companion at that speedup.

Each trial is a real `cap-swarm` run (configs/demo.yaml with the UAV count and speedup
changed; 60 s of hold then a `--mission-s` search). Measured from the run's own files:
  lag        /sim/clock in sim.mcap: lag accrued during the search / its simulated length;
  delivery   hellos sent while both UAVs searched and were within Tx of each other (their
             logged positions at the hello's time) that the receiver logged as accepted;
  behind     how far each companion runs behind its vehicle: for every state record of the
             search, the simulator's clock at the moment the companion acted on the telemetry
             (host monotonic clock, interpolated in /sim/clock) minus the telemetry's time;
             the 99th percentile over all companions, in simulated seconds;
  resources  psutil samples of every companion process during the search (CPU % of one
             core, RSS).
A trial passes when lag < 2 %, delivery > 99 % and companions stay within 1 simulated second
of their vehicles (p99): a swarm whose clock keeps pace but whose companions act on stale
telemetry has not kept up.
Speedups are tried in increasing order and the search stops at the first that fails.

    .venv/bin/python benchmarks/bench_swarm.py [--sizes 20,40] [--speedups 5,10,15,20,30]
        [--config SWARM.yaml] [--unsigned-hellos]
The last line is JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "configs" / "demo.yaml"
sys.path.insert(0, str(ROOT))

from cap_companion import replay, swarm  # noqa: E402
from cap_companion.live_config import load_live_config  # noqa: E402

LAG_LIMIT = 0.02
DELIVERY_LIMIT = 0.99
BEHIND_LIMIT_S = 1.0


def _sample(stop: threading.Event, samples: list[tuple[float, float, float]]) -> None:
    procs: dict[int, psutil.Process] = {}
    me = psutil.Process()
    while not stop.is_set():
        for child in me.children(recursive=True):
            try:
                if child.pid not in procs and "cap-companion" in " ".join(child.cmdline()):
                    procs[child.pid] = child
                    child.cpu_percent(None)
            except psutil.Error:
                continue
        time.sleep(1.0)
        for p in list(procs.values()):
            try:
                samples.append((time.monotonic(), p.cpu_percent(None),
                                p.memory_info().rss / 2**20))
            except psutil.Error:
                procs.pop(p.pid, None)


def _sim_clock(run_dir: Path) -> list[dict]:
    with open(run_dir / "sim.mcap", "rb") as f:
        return [json.loads(m.data)
                for _s, _c, m in make_reader(f).iter_messages(topics=["/sim/clock"])]


def _lag_fraction(clock: list[dict], start_s: float, end_s: float) -> float:
    """Lag accrued during the search, per simulated second of it. Start-up (N processes
    importing numpy at once) is not part of the steady state being measured."""
    window = [c for c in clock if start_s <= c["t_s"] <= end_s]
    if len(window) < 2:
        return math.nan
    return (window[-1]["lag_s"] - window[0]["lag_s"]) / (window[-1]["t_s"] - window[0]["t_s"])


@dataclasses.dataclass
class _Records:
    """What the measures need from the companions' logs, read in one pass."""

    states: list[tuple[float, float]]  # (t_s, monotonic_s) of every state record
    sent: list[tuple[int, int, float, tuple[float, float]]]  # (uav, seq, t_s, pos)
    got: set[tuple[int, int, int]]  # (sender, seq, receiver) that reached a receiver


def _scan(run_dir: Path) -> _Records:
    rec = _Records([], [], set())
    for k, path in ((k, p) for k, paths in sorted(replay.run_files(run_dir)[0].items())
                    for p in paths):
        for topic, _t, data in replay._messages(path):
            if topic == f"/uav{k}/state":
                d = json.loads(data)
                rec.states.append((d["t_s"], d["monotonic_s"]))
            elif topic == f"/uav{k}/hello_tx":
                d = json.loads(data)
                rec.sent.append((k, d["seq"], d["t_s"], tuple(d["pos_enu_m"])))
            elif topic == f"/uav{k}/hello_rx":
                d = json.loads(data)
                if d.get("fate") in ("queued", "range", "loss"):
                    rec.got.add((d["uav_id"], d["seq"], k))
    return rec


def _behind_s(states: list[tuple[float, float]], clock: list[dict], start_s: float,
              end_s: float) -> tuple[float, float]:
    """Median and 99th percentile over the search of (sim time when acted on) - (telemetry
    time)."""
    mono = np.array([c["monotonic_s"] for c in clock])
    sim_t = np.array([c["t_s"] for c in clock])
    behind = [float(np.interp(m, mono, sim_t)) - t for t, m in states
              if start_s <= t <= end_s and mono[0] <= m <= mono[-1]]
    if not behind:
        return math.nan, math.nan
    return float(np.median(behind)), float(np.percentile(behind, 99))


def _search_wall(clock: list[dict], start_s: float, end_s: float) -> tuple[float, float]:
    window = [c["monotonic_s"] for c in clock if start_s <= c["t_s"] <= end_s]
    return (window[0], window[-1]) if window else (math.inf, -math.inf)


def _delivery(run_dir: Path, rec: _Records, tx_m: float) -> tuple[float, int]:
    """Share of in-range hellos (both searching) that the receiver accepted."""
    _, logs = replay.read_run(run_dir)
    sent, got = rec.sent, rec.got
    by_id = {lg.uav_id: lg for lg in logs}
    expected = delivered = 0
    for sender, seq, t_s, pos in sent:
        for rx, lg in by_id.items():
            if rx == sender:
                continue
            i = np.searchsorted(lg.t_s, t_s, side="right") - 1
            # Both must be searching, and the receiver still a while longer, to count.
            if i < 0 or lg.phase[i] != "SEARCH" or lg.t_s[-1] < t_s + 5:
                continue
            if math.dist(lg.pos_enu_m[i], pos) > tx_m * 0.98:
                continue  # near the edge of range a 0.5 s old position can differ
            expected += 1
            delivered += (sender, seq, rx) in got
    return (delivered / expected if expected else math.nan), expected


def trial(n: int, speedup: float, mission_s: float, tmp: Path, config: Path = DEMO,
          hello_keys: bool | None = None) -> dict:
    cfg = load_live_config(config)
    sim = dataclasses.replace(cfg.sim, speedup=speedup)
    if hello_keys is not None:
        sim = dataclasses.replace(sim, hello_keys=hello_keys)
    cfg = dataclasses.replace(
        cfg, n_uavs=n, sim=sim, mission=dataclasses.replace(cfg.mission, duration_s=mission_s))
    run_dir = tmp / f"n{n}-s{speedup:g}"
    samples: list[tuple[float, float, float]] = []
    stop = threading.Event()
    sampler = threading.Thread(target=_sample, args=(stop, samples), daemon=True)
    sampler.start()
    t0 = time.monotonic()
    try:
        res = swarm.run(cfg, run_dir, run_dir.name, quiet=True)
    finally:
        stop.set()
        sampler.join()
    start_s, end_s = cfg.mission.start_s, cfg.mission.end_s
    clock = _sim_clock(run_dir)
    lag = _lag_fraction(clock, start_s, end_s)
    rec = _scan(run_dir)
    behind_p50_s, behind_s = _behind_s(rec.states, clock, start_s, end_s)
    delivery, expected = _delivery(run_dir, rec, cfg.swarm.tx_m)
    wall_lo, wall_hi = _search_wall(clock, start_s, end_s)
    cpu = [c for t, c, _ in samples if wall_lo <= t <= wall_hi]
    rss = [r for t, _, r in samples if wall_lo <= t <= wall_hi]
    ok = (lag < LAG_LIMIT and delivery > DELIVERY_LIMIT and behind_s <= BEHIND_LIMIT_S
          and res["ended"] == "mission complete")
    return {"n_uavs": n, "speedup": speedup, "ok": bool(ok), "lag_fraction": round(lag, 4),
            "hello_delivery": round(delivery, 4), "in_range_hellos": expected,
            "companion_behind_p50_s": round(behind_p50_s, 3),
            "companion_behind_p99_s": round(behind_s, 3),
            "companion_cpu_pct_mean": round(float(np.mean(cpu)), 1) if cpu else None,
            "companion_rss_mb_mean": round(float(np.mean(rss)), 1) if rss else None,
            "wall_s": round(time.monotonic() - t0, 1), "ended": res["ended"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="20,40")
    ap.add_argument("--speedups", default="5,10,15,20,30")
    ap.add_argument("--mission-s", type=float, default=200.0)
    ap.add_argument("--config", type=Path, default=DEMO, help="swarm file (default: the demo)")
    ap.add_argument("--unsigned-hellos", action="store_true",
                    help="no per-UAV Ed25519 hello keys (sim.hello_keys: false): the cost of "
                         "signing, which every receiver verifies")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    speedups = sorted(float(s) for s in args.speedups.split(","))
    summary: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            best = None
            for s in speedups:
                r = trial(n, s, args.mission_s, Path(tmp), args.config,
                          False if args.unsigned_hellos else None)
                print(json.dumps(r), flush=True)
                if not r["ok"]:
                    break
                best = r
            summary[str(n)] = {"max_speedup": best["speedup"] if best else None,
                               "at_max": best}
    out = {"config": str(args.config), "hello_keys": not args.unsigned_hellos,
           "lag_limit": LAG_LIMIT, "delivery_limit": DELIVERY_LIMIT,
           "behind_limit_s": BEHIND_LIMIT_S,
           **{f"max_speedup_{n}_uavs": summary[str(n)]["max_speedup"] for n in sizes},
           "detail": summary}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
