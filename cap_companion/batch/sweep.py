"""Sweeps: models x parameters x UAV counts x speeds x seeds, run in chunks on workers.

A configuration's runs use seeds base_seed + k (k = 0..runs-1), the same for every
configuration, so models are compared on the same start layouts. A run's seed fixes its
result; chunking and the worker count only decide where it is computed.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cap_companion.config import ConfigError, dump_yaml, load_dataclass, read_yaml
from cap_companion.core import metrics
from cap_companion.core.mobility import CapModel, Model
from cap_companion.core.params import SwarmParams
from cap_companion.model_config import load_model, model_class
from sim_vehicle.dynamics import AirframeParams
from sim_vehicle.guidance import GuidanceParams

from .point_mass import PointMassParams
from .world import Scenario, simulate

RESULT_COLUMNS = (
    "model", "param", "n_uavs", "speed_m_s", "seed", "tc_s", "fairness", "ncc", "anc",
    "coverage", "decisions", "hellos_sent", "hellos_delivered", "escapes", "bs_connected",
)
SUMMARY_COLUMNS = (
    "model", "param", "n_uavs", "speed_m_s", "runs", "tc_reached", "tc_s_mean", "tc_s_sem",
    "fairness_mean", "fairness_sem", "ncc_mean", "ncc_sem", "anc_mean", "anc_sem",
    "bs_connected_mean", "bs_connected_sem",
)


@dataclass(frozen=True)
class ExperimentSpec:
    runs: int = 30
    seed: int = 1
    duration_s: float = 8000.0
    n_uavs: tuple[int, ...] = (20, 30, 40)
    speeds_m_s: tuple[float, ...] = (20.0, 40.0)
    models: tuple[Model, ...] = (CapModel(2.0),)

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ValueError("runs must be >= 1")
        if not self.duration_s > 0:
            raise ValueError("duration_s must be > 0")
        if not self.n_uavs or any(n < 1 for n in self.n_uavs):
            raise ValueError("n_uavs must list UAV counts >= 1")
        if not self.speeds_m_s or any(not s > 0 for s in self.speeds_m_s):
            raise ValueError("speeds_m_s must list speeds > 0")
        if not self.models:
            raise ValueError("models must list at least one model")


@dataclass(frozen=True)
class BatchConfig:
    experiment: ExperimentSpec = ExperimentSpec()
    swarm: SwarmParams = SwarmParams()
    airframe: AirframeParams = AirframeParams()
    guidance: GuidanceParams = GuidanceParams()
    physics_dt_s: float = 0.5
    hello_loss_probability: float = 0.0
    vehicle_guidance: str = "guided"
    point_mass: PointMassParams = PointMassParams()
    command_delay_s: float = 0.0

    def scenarios(self) -> list[Scenario]:
        ex = self.experiment
        return [
            Scenario(
                model=model, n_uavs=n, speed_m_s=speed, duration_s=ex.duration_s,
                swarm=self.swarm, airframe=self.airframe, guidance=self.guidance,
                physics_dt_s=self.physics_dt_s,
                hello_loss_probability=self.hello_loss_probability,
                vehicle_guidance=self.vehicle_guidance, point_mass=self.point_mass,
                command_delay_s=self.command_delay_s,
            )
            for model, n, speed in itertools.product(ex.models, ex.n_uavs, ex.speeds_m_s)
        ]

    def seeds(self) -> list[int]:
        return [self.experiment.seed + k for k in range(self.experiment.runs)]


def _as_list(value: Any) -> list[Any]:
    return list(value) if isinstance(value, list | tuple) else [value]


def parse_models(entries: Any, path: str = "experiment.models") -> tuple[Model, ...]:
    """Model entries {name: cap, beta: [0.5, 2]} -> one model per parameter combination."""
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path}: expected a list of models, e.g. [{{name: cap, beta: 2}}]")
    models: list[Model] = []
    for i, entry in enumerate(entries):
        where = f"{path}[{i}]"
        model_class(entry, where)
        sweep_keys = [k for k in entry if isinstance(entry[k], list)]
        for combo in itertools.product(*(entry[k] for k in sweep_keys)):
            models.append(load_model({**entry, **dict(zip(sweep_keys, combo, strict=True))},
                                     where))
    return tuple(models)


def load_batch_config(
    source: str | Path | Mapping[str, Any], overrides: Mapping[str, Any] | None = None
) -> BatchConfig:
    """BatchConfig from a YAML file or mapping; `overrides` replace experiment keys."""
    data = dict(read_yaml(source) if isinstance(source, str | Path) else source)
    experiment = dict(data.pop("experiment", {}) or {})
    if not isinstance(experiment, dict):
        raise ConfigError("experiment: expected a mapping")
    models = parse_models(experiment.pop("models")) if "models" in experiment else None
    for key in ("n_uavs", "speeds_m_s"):
        if key in experiment:
            experiment[key] = _as_list(experiment[key])
    experiment.update(overrides or {})
    spec = load_dataclass(ExperimentSpec, experiment, "experiment")
    if models is not None:
        spec = dataclasses.replace(spec, models=models)
    cfg = load_dataclass(BatchConfig, data)
    cfg = dataclasses.replace(cfg, experiment=spec)
    # Validate every scenario now, so a bad combination fails before any run starts.
    try:
        cfg.scenarios()
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    return cfg


def resolved_yaml(cfg: BatchConfig) -> str:
    return dump_yaml(cfg)


# --- execution ------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    scenario: Scenario
    seeds: tuple[int, ...]

    @property
    def cost(self) -> float:
        sc = self.scenario
        return len(self.seeds) * sc.n_uavs * sc.duration_s


# UAVs (each with its own map) one batch world holds at most. With the steps compiled as one
# loop (batch/loop.py) a small batch costs little more per step than a big one, and past
# a few hundred maps (15 KB each) the two workers' maps crowd the shared cache: measured on
# the project's machine on 2026-12-24, 30 runs of 40 UAVs x 4000 s on 2 workers took 16.0-16.8
# s of CPU in chunks of 200 UAVs, 20.2 s in chunks of 100 and 21.1-25.2 s in chunks of 600;
# 20 UAVs x 8000 s 14.8-14.9 s in chunks of 200 against 15.9-16.5 s in chunks of 600.
MAX_UAVS_PER_CHUNK = 200


def make_tasks(cfg: BatchConfig, workers: int) -> list[Task]:
    """Chunks of seeds per scenario, largest first: no chunk holds more than
    MAX_UAVS_PER_CHUNK UAVs (or one run), there are at least as many chunks as workers,
    and a scenario's chunks differ by one run at most. Chunks only decide where a run is
    computed, never its result."""
    scenarios = cfg.scenarios()
    seeds = cfg.seeds()
    tasks = []
    for sc in scenarios:
        runs_per_chunk = max(1, MAX_UAVS_PER_CHUNK // sc.n_uavs)  # whole runs only
        chunks = max(1, math.ceil(workers / len(scenarios)),
                     math.ceil(len(seeds) / runs_per_chunk))
        if len(scenarios) < workers:
            # Few scenarios: as many chunks of each as makes every worker's share the same.
            chunks = math.ceil(chunks / workers) * workers
        chunks = min(chunks, len(seeds))
        # Sizes that differ by one at most: 30 seeds in 4 chunks are 8, 8, 7, 7.
        bounds = [round(i * len(seeds) / chunks) for i in range(chunks + 1)]
        tasks += [Task(sc, tuple(seeds[a:b])) for a, b in itertools.pairwise(bounds)]
    return sorted(tasks, key=lambda t: -t.cost)


def model_param(model: Model) -> str:
    p = model.param
    return "" if math.isnan(p) else f"{p:g}"


def _fmt(value: float | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return f"{value:.6g}"


def run_task(task: Task) -> list[dict[str, Any]]:
    """Simulate one chunk; rows for results.csv."""
    sc = task.scenario
    rows = []
    for r in simulate(sc, list(task.seeds)):
        rows.append({
            "model": sc.model.name, "param": model_param(sc.model), "n_uavs": sc.n_uavs,
            "speed_m_s": f"{sc.speed_m_s:g}", "seed": r.seed, "tc_s": _fmt(r.tc_s),
            "fairness": _fmt(r.fairness), "ncc": _fmt(r.ncc), "anc": _fmt(r.anc),
            "coverage": _fmt(r.coverage), "decisions": r.decisions,
            "hellos_sent": r.hellos_sent, "hellos_delivered": r.hellos_delivered,
            "escapes": r.escapes, "bs_connected": _fmt(r.bs_connected),
        })
    return rows


class Progress:
    """One status line on stderr: runs done, elapsed, estimated time left."""

    def __init__(self, total_runs: int, stream: Any = sys.stderr) -> None:
        self.total, self.done, self.stream = total_runs, 0, stream
        self.t0 = time.monotonic()
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def advance(self, runs: int, label: str) -> None:
        self.done += runs
        elapsed = time.monotonic() - self.t0
        eta = elapsed / self.done * (self.total - self.done) if self.done else float("nan")
        width = 30
        filled = round(width * self.done / self.total)
        bar = "#" * filled + "." * (width - filled)
        line = (f"[{bar}] {self.done}/{self.total} runs  {elapsed:6.0f} s elapsed  "
                f"~{eta:5.0f} s left  last: {label}")
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _task_label(task: Task) -> str:
    sc = task.scenario
    p = model_param(sc.model)
    return f"{sc.model.name}{'=' + p if p else ''} n={sc.n_uavs} v={sc.speed_m_s:g}"


DASK_CONNECT_S = 5.0  # distributed's default waits 30 s before an unreachable scheduler fails


def dask_client(address: str) -> Any:
    """A Dask Client for `address` (tcp://HOST:PORT or HOST:PORT); an OSError naming the
    address when no scheduler answers there."""
    from distributed import Client

    try:
        return Client(address, timeout=DASK_CONNECT_S)
    except (OSError, ValueError) as exc:  # refused, timed out, or not an address at all
        raise OSError(f"cannot reach a Dask scheduler at {address} within "
                      f"{DASK_CONNECT_S:g} s ({type(exc).__name__}: {exc})") from None


def execute(
    tasks: list[Task], workers: int, dask_address: str | None = None
) -> Iterator[tuple[Task, list[dict[str, Any]]]]:
    """Yield (task, rows) as tasks finish, on local processes or a Dask cluster."""
    if dask_address:
        from distributed import as_completed

        with dask_client(dask_address) as client:
            futures = {client.submit(run_task, t, pure=False): t for t in tasks}
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        return
    if workers <= 1:
        for t in tasks:
            yield t, run_task(t)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        pending = {pool.submit(run_task, t): t for t in tasks}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                yield pending.pop(fut), fut.result()


def summarize(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, str]]:
    """Mean and SEM per configuration; Tc over the runs that reached 90 %."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for row in rows:
        key = (row["model"], row["param"], int(row["n_uavs"]), row["speed_m_s"])
        groups.setdefault(key, []).append(row)

    def values(rs: list[Mapping[str, Any]], col: str) -> list[float]:
        # Results written before a column existed lack it: NaN, not an error.
        return [float(r[col]) if r.get(col, "") not in ("", None) else math.nan for r in rs]

    out = []
    for key in sorted(groups, key=lambda k: (k[0], k[2], float(k[3]), k[1])):
        rs = groups[key]
        row = dict(zip(("model", "param", "n_uavs", "speed_m_s"), key, strict=True))
        row["runs"] = len(rs)
        tc = values(rs, "tc_s")
        row["tc_reached"] = sum(1 for v in tc if not math.isnan(v))
        for col in ("tc_s", "fairness", "ncc", "anc", "bs_connected"):
            mean, sem, _ = metrics.mean_sem(values(rs, col))
            row[f"{col}_mean"] = _fmt(mean)
            row[f"{col}_sem"] = _fmt(sem)
        out.append(row)
    return out


def read_results(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_summary(rows: list[Mapping[str, Any]], path: str | Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SUMMARY_COLUMNS)
        w.writeheader()
        w.writerows(summarize(rows))


def run_sweep(
    cfg: BatchConfig, out_dir: str | Path, workers: int = 1, dask_address: str | None = None,
    progress: Callable[[int, str], None] | None = None,
) -> Path:
    """Run every task, streaming rows to out_dir/results.csv; then summary.csv."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(resolved_yaml(cfg))
    tasks = make_tasks(cfg, max(1, workers))
    results_path = out / "results.csv"
    tmp = results_path.with_suffix(".csv.partial")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_COLUMNS)
        writer.writeheader()
        for task, rows in execute(tasks, workers, dask_address):
            writer.writerows(rows)
            f.flush()
            if progress:
                progress(len(rows), _task_label(task))
    os.replace(tmp, results_path)
    rows = read_results(results_path)
    rows.sort(key=lambda r: (r["model"], r["param"], int(r["n_uavs"]), float(r["speed_m_s"]),
                             int(r["seed"])))
    with open(results_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    write_summary(rows, out / "summary.csv")
    return out
