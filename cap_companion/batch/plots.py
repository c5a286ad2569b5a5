"""The paper's figures 3-4 from a sweep's summary.csv: NCC, ANC and F against Tc, one curve
per model and UAV count, SEM error bars on both axes; one figure per speed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from .sweep import read_results

_STYLE = {"cap": ("CAP", "o", "-"), "cacoc2": ("CACOC²", "s", "--"),
          "pheromone": ("Pheromone", "^", ":"), "bscap": ("BS-CAP", "D", "-.")}
_PANELS = (("ncc", "NCC (lower is better)"), ("anc", "ANC (higher is better)"),
           ("fairness", "Coverage fairness F"))


def _f(text: str) -> float:
    return float(text) if text not in ("", None) else float("nan")


def plot_sweep(sweep_dir: Path) -> list[Path]:
    rows = read_results(sweep_dir / "summary.csv")
    written = []
    speeds = sorted({float(r["speed_m_s"]) for r in rows})
    counts = sorted({int(r["n_uavs"]) for r in rows})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for speed in speeds:
        fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
        for ci, n in enumerate(counts):
            for model, (label, marker, line) in _STYLE.items():
                pts = [r for r in rows if r["model"] == model and int(r["n_uavs"]) == n
                       and float(r["speed_m_s"]) == speed]
                if not pts:
                    continue
                pts.sort(key=lambda r: _f(r["param"]) if r["param"] else 0.0)
                tc = [_f(r["tc_s_mean"]) for r in pts]
                tc_err = [_f(r["tc_s_sem"]) for r in pts]
                for ax, (col, ylabel) in zip(axes, _PANELS, strict=True):
                    ax.errorbar(tc, [_f(r[f"{col}_mean"]) for r in pts], xerr=tc_err,
                                yerr=[_f(r[f"{col}_sem"]) for r in pts], marker=marker,
                                linestyle=line, color=colors[ci % len(colors)], capsize=3,
                                label=f"{label}-{n}")
                    for r, x in zip(pts, tc, strict=True):
                        if r["param"]:
                            ax.annotate(r["param"], (x, _f(r[f"{col}_mean"])), fontsize=7,
                                        xytext=(3, 3), textcoords="offset points")
                    ax.set_xlabel("Coverage time Tc (s, 90 %)")
                    ax.set_ylabel(ylabel)
                    ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"Performance curves at {speed:g} m/s (labels: CAP beta, CACOC² f)")
        fig.tight_layout()
        path = sweep_dir / f"tradeoff_{speed:g}ms.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
