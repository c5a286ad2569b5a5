"""`cap-replay whatif RUN_DIR --model cap --beta 4`: what another model (any model, any
parameters) would have chosen at every logged decision, from the same inputs.

Each logged decision is turned back into its rules and Observation (decision_log.situation:
the position, course, neighbours, map window and draw counters the UAV decided from) and
given to the other model's `decide`. Out: how often the two agree, how P' (look-ahead
pheromone), K (connectivity degree) and W (the weight the choice maximises) differ, a CSV
with one row per decision and a plot. The run itself is not re-flown: the situations are
those the logged model led the swarm into.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from swarm_shared.mcap_log import encode_json

from . import decision_log, replay
from .core import draws
from .core.mobility import Model, decide
from .live_config import LiveConfig
from .model_config import load_model

FIELDS = ("uav", "t_s", "logged_choice", "other_choice", "agree", "logged_next_cell",
          "other_next_cell", "max_abs_d_look_ahead", "max_abs_d_degree", "max_abs_d_weight",
          "logged_weight", "other_weight")


def model_of(name: str, params: dict[str, Any]) -> Model:
    """The other model, from a name and its parameters (a ConfigError names a bad one)."""
    return load_model({"name": name, **params}, "--model")


def _max_abs_diff(a: list, b: list) -> float | None:
    """Largest |a - b| over candidates both have a number for (None: none comparable)."""
    x = np.array([np.nan if v is None else v for v in a], np.float64)
    y = np.array([np.nan if v is None else v for v in b], np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    return float(np.abs(x[ok] - y[ok]).max()) if ok.any() else None


def compare(cfg: LiveConfig, logs: list[replay.UavLog], other: Model) -> list[dict[str, Any]]:
    """One row per logged decision: the logged choice, the other model's, and the
    differences in P', K and W (as the log spells them: NaN as None)."""
    key = draws.run_key(cfg.seed)
    rows = []
    for lg in logs:
        for rec in lg.decisions:
            sit = decision_log.situation(rec, cfg.swarm, cfg.speed_m_s, cfg.n_uavs, key,
                                         lg.uav_id)
            dec = json.loads(encode_json(decision_log.result_fields(
                decide(other, sit.rules, sit.obs))))
            rows.append({
                "uav": lg.uav_id, "t_s": rec["t_s"], "logged_choice": rec["choice"],
                "other_choice": dec["choice"], "agree": rec["next_cell"] == dec["next_cell"],
                "logged_next_cell": rec["next_cell"], "other_next_cell": dec["next_cell"],
                "max_abs_d_look_ahead": _max_abs_diff(rec["look_ahead"], dec["look_ahead"]),
                "max_abs_d_degree": _max_abs_diff(rec["degree"], dec["degree"]),
                "max_abs_d_weight": _max_abs_diff(rec["weight"], dec["weight"]),
                "logged_weight": rec["weight"], "other_weight": dec["weight"]})
    return rows


def _mean(values: list[float | None]) -> float | None:
    x = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(x)) if x else None


def summary(rows: list[dict[str, Any]], logged: Model, other: Model) -> dict[str, Any]:
    n = len(rows)
    return {
        "logged_model": logged.name, "logged_param": logged.param,
        "other_model": other.name, "other_param": other.param, "decisions": n,
        "agreement": (sum(r["agree"] for r in rows) / n) if n else None,
        "mean_max_abs_d_look_ahead": _mean([r["max_abs_d_look_ahead"] for r in rows]),
        "mean_max_abs_d_degree": _mean([r["max_abs_d_degree"] for r in rows]),
        "mean_max_abs_d_weight": _mean([r["max_abs_d_weight"] for r in rows]),
    }


def write_csv(rows: list[dict[str, Any]], path: Path) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, list) else v for k, v in r.items()})
    return path


def _label(name: str, param: float) -> str:
    return name if math.isnan(param) else f"{name} ({param:g})"


def plot(rows: list[dict[str, Any]], res: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 5))
    pairs = np.zeros((5, 5))
    for r in rows:
        pairs[r["logged_choice"], r["other_choice"]] += 1
    ax.imshow(pairs, cmap="Blues", origin="lower")
    for i in range(5):
        for j in range(5):
            if pairs[i, j]:
                ax.text(j, i, f"{pairs[i, j]:.0f}", ha="center", va="center", fontsize=8)
    ax.set_xlabel(f"{_label(res['other_model'], res['other_param'])}: candidate chosen")
    ax.set_ylabel(f"logged {_label(res['logged_model'], res['logged_param'])}: "
                  "candidate chosen")
    agree = res["agreement"]
    ax.set_title("same next cell in " + (f"{agree * 100:.1f} %" if agree is not None else "-")
                 + f" of {res['decisions']} decisions")
    t = [r["t_s"] for r in rows]
    for name, label in (("max_abs_d_weight", "W"), ("max_abs_d_look_ahead", "P'"),
                        ("max_abs_d_degree", "K")):
        y = [np.nan if r[name] is None else r[name] for r in rows]
        ax2.plot(t, y, ".", ms=3, label=f"max |d{label}|")
    ax2.set_xlabel("vehicle time (s)")
    ax2.set_ylabel("largest difference over the 5 candidates")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def whatif(run_dir: Path, other: Model, out_prefix: Path | None = None) -> dict[str, Any]:
    """Compare, write `<prefix>.csv` and `<prefix>.png` (default RUN_DIR/whatif-MODEL-PARAM),
    return the summary."""
    cfg, logs = replay.read_run(run_dir)
    rows = compare(cfg, logs, other)
    res = summary(rows, cfg.model, other)
    label = other.name if math.isnan(other.param) else f"{other.name}-{other.param:g}"
    prefix = out_prefix or run_dir / f"whatif-{label}"
    res["csv"] = str(write_csv(rows, Path(f"{prefix}.csv")))
    res["plot"] = str(plot(rows, res, Path(f"{prefix}.png")))
    return res
