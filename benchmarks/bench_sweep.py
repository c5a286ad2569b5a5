"""The whole paper sweep (configs/paper.yaml: 1440 runs) on local workers, timed, with the
host probe before and after it, and its summary.csv compared byte for byte with the
committed docs/data/paper-summary.csv. Issue 12's target is under 8 minutes on 2 workers.

    .venv/bin/python benchmarks/bench_sweep.py [--config FILE] [--expect SUMMARY] [--workers N]

Takes 10-14 minutes on this project's 2-vCPU machine. The probe's single-process time
(host_probe.py) says how fast a vCPU was; `wall_s_at_reference_probe` scales the wall time
to a host whose probe takes bench_batch.REFERENCE_PROBE_S, as bench_batch.py does, since the
same code has run 1.7 times slower on this host an hour later. Prints the figures and, last,
one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import host_probe
from bench_batch import REFERENCE_PROBE_S

from cap_companion.batch import sweep

ROOT = Path(__file__).resolve().parents[1]


def _cpu_s() -> float:
    return sum(resource.getrusage(who).ru_utime
               for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default=str(ROOT / "configs" / "paper.yaml"))
    ap.add_argument("--expect", default=str(ROOT / "docs" / "data" / "paper-summary.csv"),
                    help="summary.csv the sweep must reproduce byte for byte ('' to skip)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    cfg = sweep.load_batch_config(args.config)
    probes = [host_probe.pair_speedup()]
    with tempfile.TemporaryDirectory() as tmp:
        cpu0 = _cpu_s()
        t0 = time.perf_counter()
        out = sweep.run_sweep(cfg, os.path.join(tmp, "sweep"), workers=args.workers)
        wall = time.perf_counter() - t0
        cpu_s = _cpu_s() - cpu0
        summary = (out / "summary.csv").read_bytes()
    probes.append(host_probe.pair_speedup())
    probe_s = sum(p["single_s"] for p in probes) / len(probes)
    same = None if not args.expect else summary == Path(args.expect).read_bytes()
    result = {
        "config": Path(args.config).name, "runs": len(cfg.scenarios()) * len(cfg.seeds()),
        "workers": args.workers, "wall_s": round(wall, 1), "cpu_s": round(cpu_s, 1),
        "host_pair_speedup": [p["pair_speedup"] for p in probes],
        "host_probe_single_s": [p["single_s"] for p in probes],
        "reference_probe_s": REFERENCE_PROBE_S,
        "wall_s_at_reference_probe": round(wall * REFERENCE_PROBE_S / probe_s, 1),
        "summary_as_expected": same,
    }
    print(f"{result['runs']} runs on {args.workers} workers: {wall:.0f} s wall "
          f"({wall / 60:.1f} min), {cpu_s:.0f} s of CPU; one vCPU took "
          + " and ".join(f"{p['single_s']:.2f} s" for p in probes)
          + f" for the probe: {result['wall_s_at_reference_probe']:.0f} s on a host whose "
          f"probe takes {REFERENCE_PROBE_S} s; summary.csv "
          + ("not compared" if same is None else "as expected" if same else "DIFFERENT"))
    print(json.dumps(result))
    return 0 if same in (None, True) else 1


if __name__ == "__main__":
    sys.exit(main())
