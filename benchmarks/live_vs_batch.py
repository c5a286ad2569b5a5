"""Live vs batch: one configuration through `cap-swarm` (real processes, MAVLink, UDP) and
through the batch simulator (30 seeds), and whether the live run's Tc, NCC and ANC fall
within the spread (min..max) of the batch runs.

The batch runs use the live config's swarm, model, UAV count, speed and seed layout, with
the mission length as duration. The live swarm starts its search after takeoff and a hold,
loitering where it climbed out rather than at the batch's start layout, and decides from
GLOBAL_POSITION_INT at 2 Hz instead of a 0.5 s physics step; those are the differences
that the comparison is about. A second batch runs with the command delay the live run
measured (median vehicle seconds from a decision's position to its goto's ACK), since a
simulator's speedup multiplies the link's and the companion's latency.

    .venv/bin/python benchmarks/live_vs_batch.py [--config configs/demo.yaml] [--runs 30]
The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cap_companion import swarm  # noqa: E402
from cap_companion.batch import sweep  # noqa: E402
from cap_companion.batch.world import Scenario  # noqa: E402
from cap_companion.live_config import LiveConfig, load_live_config  # noqa: E402


def command_delays_vehicle_s(run_dir: Path) -> np.ndarray:
    """Vehicle seconds from each accepted goto's decision position to its ACK, all UAVs."""
    out = []
    for path in sorted(run_dir.glob("uav*.mcap")):
        with open(path, "rb") as f:
            for _schema, channel, msg in make_reader(f).iter_messages():
                if not channel.topic.endswith("/command_outcome"):
                    continue
                rec = json.loads(msg.data)
                if (rec["kind"] == "goto" and rec["result"] == 0
                        and rec.get("acked_after_vehicle_s") is not None):
                    out.append(rec["acked_after_vehicle_s"])
    return np.array(out, dtype=np.float64)


def run_batch(cfg: LiveConfig, seeds: list[int],
              command_delay_s: float) -> tuple[list[dict], float]:
    scenario = Scenario(model=cfg.model, n_uavs=cfg.n_uavs, speed_m_s=cfg.speed_m_s,
                        duration_s=cfg.mission.duration_s, swarm=cfg.swarm,
                        hello_loss_probability=cfg.radio.loss_probability,
                        command_delay_s=command_delay_s)
    t0 = time.perf_counter()
    tasks = [sweep.Task(scenario, tuple(seeds[i::2])) for i in range(2)]
    rows = [r for _, rs in sweep.execute(tasks, workers=min(2, os.cpu_count() or 1))
            for r in rs]
    return rows, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "demo.yaml"))
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--keep", type=Path, help="keep the live run in this directory")
    args = ap.parse_args()
    cfg = load_live_config(args.config)

    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "live"
        live = swarm.run(cfg, out, out.name, quiet=True)
        delays = command_delays_vehicle_s(out)
    delay_s = float(np.median(delays)) if delays.size else 0.0
    report: dict = {"config": str(Path(args.config).name), "n_uavs": cfg.n_uavs,
                    "model": cfg.model.name, "param": cfg.model.param,
                    "speed_m_s": cfg.speed_m_s, "mission_s": cfg.mission.duration_s,
                    "batch_runs": args.runs, "live_wall_s": live["wall_s"],
                    "live_speedup": cfg.sim.speedup,
                    "live_goto_acked_after_vehicle_s": {
                        "n": int(delays.size),
                        **({f"p{q}": round(float(np.percentile(delays, q)), 3)
                            for q in (10, 50, 90)} if delays.size else {})}}
    # The batch as the paper idealises it (commands take effect at once), and with the
    # command delay the live run measured (vehicle seconds from a decision's position to
    # its ACK): how much of a difference the link's latency at this speedup explains.
    for label, delay in (("batch", 0.0), ("batch_delayed", delay_s)):
        rows, wall = run_batch(cfg, seeds=[cfg.seed + k for k in range(args.runs)],
                               command_delay_s=delay)
        report[f"{label}_wall_s"] = round(wall, 1)
        report[f"{label}_command_delay_s"] = delay
        within = {}
        for key in ("tc_s", "ncc", "anc", "fairness", "coverage"):
            values = np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])
            values = values[np.isfinite(values)]
            lv = live[key]
            lv = math.nan if lv is None else float(lv)
            b = report[f"{label}_{key}"] = {
                "mean": round(float(values.mean()), 3) if values.size else None,
                "std": round(float(values.std(ddof=1)), 3) if values.size > 1 else None,
                "min": round(float(values.min()), 3) if values.size else None,
                "max": round(float(values.max()), 3) if values.size else None,
                "reached": int(values.size)}
            report[f"live_{key}"] = None if math.isnan(lv) else round(lv, 3)
            if key in ("tc_s", "ncc", "anc"):
                within[key] = bool(values.size and values.min() <= lv <= values.max())
            print(f"{label:13s} {key:9s} live {report[f'live_{key}']!s:>9}   mean {b['mean']!s:>9} "
                  f"sd {b['std']!s:>7}  [{b['min']} .. {b['max']}]"
                  + (f"  within: {within[key]}" if key in within else ""))
        report[f"live_within_{label}_spread"] = within
    print(f"live gotos ACKed after (vehicle s): {report['live_goto_acked_after_vehicle_s']}")
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
