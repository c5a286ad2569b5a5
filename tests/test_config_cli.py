import ast
import pathlib
import subprocess
import sys

import pytest

from cap_companion.batch import sweep
from cap_companion.config import ConfigError

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("data, message", [
    ({"experiment": {"runz": 3}}, r"experiment\.runz: unknown key"),
    ({"swarm": {"hello": {"peroid_s": 2}}}, r"swarm\.hello\.peroid_s: unknown key"),
    ({"swarm": {"tx_m": "far"}}, r"swarm\.tx_m: expected a number"),
    ({"swarm": {"tx_m": 0}}, r"tx_m must be > 0"),
    ({"swarm": {"tx_m": -5}}, r"tx_m must be > 0"),
    ({"experiment": {"runs": 2.5}}, r"experiment\.runs: expected an integer"),
    ({"experiment": {"models": [{"name": "cap", "beta": 0}]}}, r"models\[0\].*beta must be"),
    ({"experiment": {"models": [{"name": "cap", "beta": [2, -1]}]}}, r"beta must be a number > 0"),
    ({"experiment": {"models": [{"name": "cap", "betta": 2}]}}, r"models\[0\]\.betta: unknown key"),
    ({"experiment": {"models": [{"name": "boids"}]}}, r"unknown model 'boids'"),
    ({"experiment": {"models": [{"beta": 2}]}}, r"each model needs a name"),
    ({"swarm": {"collision": {"enabled": "yes"}}}, r"collision\.enabled: expected true or false"),
    ({"swarm": {"hello": {"patch_cells": 4}}}, r"patch_cells"),
    ({"swarm": {"pheromone": {"evaporation": 2}}}, r"swarm\.pheromone: pheromone\.evaporation"),
    ({"physics_dt_s": 0.3}, r"physics_dt_s must divide"),
])
def test_bad_config_fails_with_a_message_naming_the_key(data, message):
    with pytest.raises(ConfigError, match=message):
        sweep.load_batch_config(data)


def test_sweep_expands_models_and_parameters():
    cfg = sweep.load_batch_config({"experiment": {
        "runs": 2, "n_uavs": [20, 40], "speeds_m_s": 20,
        "models": [{"name": "cap", "beta": [0.5, 2]}, {"name": "pheromone"},
                   {"name": "cacoc2", "flock_weight": [0.3, 0.9], "flock_force": "centroid"}]}})
    names = [(s.model.name, s.model.param, s.n_uavs, s.speed_m_s) for s in cfg.scenarios()]
    assert len(names) == 5 * 2
    assert ("cacoc2", 0.9, 40, 20.0) in names
    assert cfg.scenarios()[-1].model.flock_force == "centroid"
    assert cfg.seeds() == [1, 2]


def test_paper_config_is_the_papers_sweep():
    cfg = sweep.load_batch_config(ROOT / "configs" / "paper.yaml")
    ex = cfg.experiment
    assert (ex.runs, ex.duration_s, ex.n_uavs, ex.speeds_m_s) == (30, 8000.0, (20, 30, 40),
                                                                  (20.0, 40.0))
    params = sorted((m.name, m.param) for m in ex.models if m.name != "pheromone")
    assert params == [("cacoc2", 0.3), ("cacoc2", 0.6), ("cacoc2", 0.9), ("cap", 0.5),
                      ("cap", 2.0), ("cap", 3.0), ("cap", 4.0)]
    assert any(m.name == "pheromone" for m in ex.models)
    sw = cfg.swarm
    assert (sw.grid.n_cells_x, sw.grid.cell_size_m, sw.tx_m) == (60, 100.0, 1000.0)
    assert (sw.pheromone.evaporation, sw.pheromone.diffusion) == (0.006, 0.006)


def test_cli_reports_a_bad_config_and_exits_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("experiment:\n  runs: 2\n  modls: []\n")
    proc = subprocess.run([sys.executable, "-m", "cap_companion.batch.cli", "run", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "experiment.modls: unknown key" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "cap_companion.batch.cli", "run",
                           str(tmp_path / "missing.yaml")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "cannot read config" in proc.stderr


def test_cli_runs_a_sweep_and_plots_it(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "experiment:\n  runs: 2\n  duration_s: 100\n  n_uavs: [5]\n  speeds_m_s: [20, 40]\n"
        "  models:\n    - {name: cap, beta: [1, 3]}\n    - {name: pheromone}\n")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "cap_companion.batch.cli", "run", str(cfg),
                           "--out", str(out), "--workers", "2", "--runs", "3"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "18 runs" in proc.stdout
    assert len(sweep.read_results(out / "results.csv")) == 18
    proc = subprocess.run([sys.executable, "-m", "cap_companion.batch.cli", "plot", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    for speed in ("20", "40"):
        png = out / f"tradeoff_{speed}ms.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


FORBIDDEN_IN_CORE = {"socket", "asyncio", "time", "mcap", "pymavlink", "selectors", "os",
                     "threading", "subprocess", "logging"}


def test_the_core_imports_no_io():
    for path in (ROOT / "cap_companion" / "core").rglob("*.py"):
        for name in _imported_modules(path, "cap_companion"):
            top = name.split(".")[0]
            assert top not in FORBIDDEN_IN_CORE, f"{path.name} imports {name}"
            assert top != "sim_vehicle", f"{path.name} imports {name}"
            if top == "cap_companion":  # relative imports too: only the core itself
                assert name.startswith("cap_companion.core"), f"{path.name} imports {name}"


def test_progress_line_shows_a_dash_while_no_uav_searches():
    from cap_companion import swarm
    from cap_companion.live_config import load_live_config

    cfg = load_live_config(pathlib.Path(__file__).resolve().parents[1] / "configs" / "demo.yaml")
    snap = {"t_s": 3067.6, "coverage": 0.95, "ncc": float("nan"), "anc": float("nan"),
            "hellos_per_s": 110.8, "phases": {"RTL": 20}, "wall_s": 161.0}
    line = swarm._progress_line(snap, cfg)
    assert "NCC    -  ANC    -" in line and "nan" not in line and "[RTL:20]" in line
    line = swarm._progress_line({**snap, "ncc": 5.0, "anc": 2.54}, cfg)
    assert "NCC  5.0  ANC  2.5" in line


def _imported_modules(path: pathlib.Path, package: str,
                      root: pathlib.Path = ROOT) -> list[str]:
    """Absolute names of every module `path` (a file of `package` under `root`) imports,
    anywhere in the file: relative imports resolved, and importlib.import_module("...") /
    __import__("...") with a literal name."""
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = [package, *path.relative_to(root / package).parts[:-1]]
                assert node.level <= len(parts), f"{path}: relative import beyond {package}"
                base = parts[: len(parts) - node.level + 1]
                module = [*base, node.module] if node.module else base
                names.append(".".join(module))
                # `from .. import dynamics` imports the module <package>.dynamics
                names += [".".join([*module, a.name]) for a in node.names]
            else:
                names.append(node.module or "")
        elif (isinstance(node, ast.Call) and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
              and ast.unparse(node.func) in ("importlib.import_module", "import_module",
                                             "__import__")):
            names.append(node.args[0].value)
    return names


def test_the_import_scan_resolves_relative_and_dynamic_imports(tmp_path):
    """The direction tests below would pass vacuously if the scan missed an import form."""
    pkg = tmp_path / "sim_vehicle" / "autopilot"
    pkg.mkdir(parents=True)
    src = pkg / "state.py"
    src.write_text("from .. import dynamics\nfrom ..params import ParamTable\n"
                   "from .outcomes import Event\n"
                   "def f():\n    import importlib\n"
                   "    return importlib.import_module('cap_companion.core.grid')\n")
    names = _imported_modules(src, "sim_vehicle", tmp_path)
    assert {"sim_vehicle.dynamics", "sim_vehicle.params", "sim_vehicle.autopilot.outcomes",
            "cap_companion.core.grid"} <= set(names)


def _imports_of_package(package: str) -> list[tuple[str, str]]:
    return [(str(path.relative_to(ROOT)), name)
            for path in sorted((ROOT / package).rglob("*.py"))
            for name in _imported_modules(path, package)]


def test_the_simulator_imports_nothing_of_the_companion():
    """Imports run one way: cap_companion may use sim_vehicle (its airframe and guidance
    models), never the reverse; what both need is in swarm_shared or mavlink_vocab."""
    bad = [(p, n) for p, n in _imports_of_package("sim_vehicle")
           if n.split(".")[0] == "cap_companion"]
    assert not bad


@pytest.mark.parametrize("package", ["mavlink_vocab", "swarm_shared"])
def test_the_shared_packages_import_neither_package(package):
    bad = [(p, n) for p, n in _imports_of_package(package)
           if n.split(".")[0] in ("cap_companion", "sim_vehicle")]
    assert not bad


def test_the_companion_link_does_not_borrow_the_simulators_code():
    for path in (ROOT / "cap_companion" / "adapters").rglob("*.py"):
        for name in _imported_modules(path, "cap_companion"):
            assert not name.startswith("sim_vehicle"), (path.name, name)
