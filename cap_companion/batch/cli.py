"""`cap-batch`: run a sweep of batch simulations, and draw the paper's figures from it."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from cap_companion.config import ConfigError

from .sweep import Progress, dask_client, load_batch_config, run_sweep


def _run(args: argparse.Namespace) -> int:
    overrides = {}
    if args.runs is not None:
        overrides["runs"] = args.runs
    if args.duration_s is not None:
        overrides["duration_s"] = args.duration_s
    cfg = load_batch_config(args.config, overrides)
    if args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: needs at least 1 worker")
    if args.dask:
        dask_client(args.dask).close()  # fail at once, before any output is written
    out = Path(args.out) if args.out else Path("logs") / f"batch-{Path(args.config).stem}"
    scenarios = cfg.scenarios()
    total = len(scenarios) * cfg.experiment.runs
    where = f"Dask at {args.dask}" if args.dask else f"{args.workers} local worker(s)"
    print(f"cap-batch: {len(scenarios)} configurations x {cfg.experiment.runs} runs "
          f"({cfg.experiment.duration_s:g} s simulated each) on {where} -> {out}")
    progress = Progress(total)
    t0 = time.monotonic()
    run_sweep(cfg, out, workers=args.workers, dask_address=args.dask, progress=progress.advance)
    progress.close()
    wall = time.monotonic() - t0
    print(f"cap-batch: {total} runs in {wall:.1f} s ({total / wall:.2f} runs/s); "
          f"wrote {out / 'results.csv'}, {out / 'summary.csv'}, {out / 'config.yaml'}")
    _print_summary(out / "summary.csv")
    return 0


def _print_summary(path: Path) -> None:
    from .sweep import read_results

    rows = read_results(path)
    print(f"{'model':10s} {'param':>5s} {'uavs':>4s} {'m/s':>4s} {'Tc s':>14s} {'F':>7s} "
          f"{'NCC':>6s} {'ANC':>6s}")
    for r in rows:
        reached = f"{r['tc_reached']}/{r['runs']}"
        tc = f"{float(r['tc_s_mean']):.0f}" if r["tc_s_mean"] else "-"
        print(f"{r['model']:10s} {r['param']:>5s} {r['n_uavs']:>4s} {r['speed_m_s']:>4s} "
              f"{tc + ' (' + reached + ')':>14s} {_num(r['fairness_mean']):>7s} "
              f"{_num(r['ncc_mean']):>6s} {_num(r['anc_mean']):>6s}")


def _num(text: str) -> str:
    return f"{float(text):.3f}" if text else "-"


def _table(args: argparse.Namespace) -> int:
    from .sweep import read_results

    rows = read_results(Path(args.dir) / "summary.csv")
    print("| model | param | UAVs | m/s | Tc (s) | reached | F | NCC | ANC | BS-connected |")
    print("|---|---|---|---|---|---|---|---|---|---|")

    def cell(r: dict, col: str, digits: int) -> str:
        # Summaries written before a column existed lack it.
        mean, sem = r.get(f"{col}_mean", ""), r.get(f"{col}_sem", "")
        if not mean:
            return "-"
        return f"{float(mean):.{digits}f} ± {float(sem):.{digits}f}" if sem else \
            f"{float(mean):.{digits}f}"

    for r in sorted(rows, key=lambda r: (float(r["speed_m_s"]), int(r["n_uavs"]), r["model"],
                                         float(r["param"] or 0))):
        print(f"| {r['model']} | {r['param'] or '-'} | {r['n_uavs']} | {r['speed_m_s']} | "
              f"{cell(r, 'tc_s', 0)} | {r['tc_reached']}/{r['runs']} | "
              f"{cell(r, 'fairness', 3)} | {cell(r, 'ncc', 2)} | {cell(r, 'anc', 2)} | "
              f"{cell(r, 'bs_connected', 3)} |")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from .plots import plot_sweep

    written = plot_sweep(Path(args.dir))
    for p in written:
        print(f"cap-batch: wrote {p}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cap-batch", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a sweep from a YAML config")
    run.add_argument("config", help="YAML config (e.g. configs/paper.yaml)")
    run.add_argument("--runs", type=int, help="runs per configuration (overrides the config)")
    run.add_argument("--duration-s", type=float, help="simulated seconds per run (overrides)")
    run.add_argument("--out", help="output directory (default logs/batch-<config name>)")
    run.add_argument("--workers", type=int, default=1, help="local worker processes")
    run.add_argument("--dask", metavar="ADDRESS", help="run on an existing Dask scheduler")
    run.set_defaults(func=_run)
    plot = sub.add_parser("plot", help="draw the paper's figures 3-4 from a sweep directory")
    plot.add_argument("dir", help="directory with summary.csv")
    plot.set_defaults(func=_plot)
    table = sub.add_parser("table", help="print a sweep's summary as a Markdown table")
    table.add_argument("dir", help="directory with summary.csv")
    table.set_defaults(func=_table)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"cap-batch: config error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"cap-batch: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # an unreachable Dask scheduler, an unwritable --out
        print(f"cap-batch: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
