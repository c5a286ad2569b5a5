"""Batch simulator throughput: 30 runs of 20 UAVs x 8000 s with CAP beta = 2, every UAV with
its own pheromone map, on local worker processes (the same path as `cap-batch run`).

Prints the figures and, last, one JSON line (with the sweep's CPU seconds, `cpu_s`, beside
its wall time). Options: --runs, --uavs, --duration-s, --workers, --beta, --no-host-probe.
The host probe (host_probe.py, before and after the timed sweep) says how much a second
worker gave on this host at the time: the VM's two vCPUs have given anywhere from 1.0x to
2.0x one within a session. Its single-process time says how fast one vCPU was: on
2026-12-24 it went from 0.49 s to 0.83 s within the hour, and this benchmark from 4.2 to
2.3-2.7 runs/s with the same code. `runs_per_s_at_reference_probe` scales the result to a
host whose probe takes REFERENCE_PROBE_S, so runs on hosts of different speed compare.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time

import host_probe

from cap_companion.batch import sweep

# The probe's single-process time on the host where the 4 runs/s target was first met
# (2026-12-24: 4.13-4.53 runs/s there).
REFERENCE_PROBE_S = 0.49


def _cpu_s() -> float:
    """User CPU seconds of this process and of its reaped children (the sweep's workers)."""
    return sum(resource.getrusage(who).ru_utime
               for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--uavs", type=int, default=20)
    ap.add_argument("--duration-s", type=float, default=8000.0)
    ap.add_argument("--speed-m-s", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--beta", type=float, default=2.0)
    ap.add_argument("--no-host-probe", action="store_true")
    args = ap.parse_args()
    probes = [] if args.no_host_probe else [host_probe.pair_speedup()]
    cfg = sweep.load_batch_config({"experiment": {
        "runs": args.runs, "seed": 1, "duration_s": args.duration_s, "n_uavs": [args.uavs],
        "speeds_m_s": [args.speed_m_s], "models": [{"name": "cap", "beta": args.beta}]}})
    # Warm the numba cache and imports outside the timed region, as a long sweep would.
    warm = sweep.load_batch_config({"experiment": {
        "runs": 1, "duration_s": 10, "n_uavs": [2], "speeds_m_s": [20],
        "models": [{"name": "cap", "beta": 2}]}})
    with tempfile.TemporaryDirectory() as tmp:
        sweep.run_sweep(warm, os.path.join(tmp, "warm"), workers=1)
        cpu0 = _cpu_s()
        t0 = time.perf_counter()
        out = sweep.run_sweep(cfg, os.path.join(tmp, "bench"), workers=args.workers)
        wall = time.perf_counter() - t0
        cpu_s = _cpu_s() - cpu0
        rows = sweep.read_results(out / "summary.csv")
    if probes:
        probes.append(host_probe.pair_speedup())
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    peak_rss_mb = max(children.ru_maxrss, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024
    result = {
        "runs": args.runs, "uavs": args.uavs, "sim_s": args.duration_s,
        "speed_m_s": args.speed_m_s, "model": f"cap beta={args.beta:g}",
        "workers": args.workers, "wall_s": round(wall, 2),
        "runs_per_s": round(args.runs / wall, 3),
        "uav_seconds_per_s": round(args.runs * args.uavs * args.duration_s / wall),
        "peak_worker_rss_mb": round(peak_rss_mb, 1),
        # CPU time of the sweep (its worker processes, or this one with 1 worker): on a host
        # whose second vCPU comes and goes it says more about the code than the wall time.
        "cpu_s": round(cpu_s, 2),
        "tc_s_mean": rows[0]["tc_s_mean"], "ncc_mean": rows[0]["ncc_mean"],
        "anc_mean": rows[0]["anc_mean"],
        "host_pair_speedup": [p["pair_speedup"] for p in probes],
        "host_probe_single_s": [p["single_s"] for p in probes],
    }
    if probes:
        probe_s = sum(p["single_s"] for p in probes) / len(probes)
        result["reference_probe_s"] = REFERENCE_PROBE_S
        result["runs_per_s_at_reference_probe"] = round(
            args.runs / wall * probe_s / REFERENCE_PROBE_S, 3)
    print(f"{args.runs} runs x {args.uavs} UAVs x {args.duration_s:g} s on {args.workers} "
          f"workers: {wall:.1f} s wall, {result['runs_per_s']} runs/s, {cpu_s:.1f} s of CPU, "
          f"peak worker RSS {peak_rss_mb:.0f} MB")
    if probes:
        print("a second worker gave " + " and ".join(f"{p['pair_speedup']:.2f}x" for p in probes)
              + " one on this host (host probe before and after); one vCPU took "
              + " and ".join(f"{p['single_s']:.2f} s" for p in probes)
              + f" for the probe: {result['runs_per_s_at_reference_probe']} runs/s on a host "
              f"whose probe takes {REFERENCE_PROBE_S} s")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
