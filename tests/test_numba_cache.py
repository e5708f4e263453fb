"""The compiled kernels load from numba's cache in a fresh process, and the cache stops growing.

Three fresh processes solve both models through the CLI (300 waypoints: the numba backend and
the compiled closed loop) with one numba cache folder; the first compiles, the next two load
every kernel from the cache, compile nothing, add no file and give the same numbers."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from solvers import fast

if not fast.AVAILABLE:
    pytest.skip("numba is not installed", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import json, sys
from app.cli import main
from solvers import fast, get_model

costs = {}
for model, extra in (("diffdrive7", []), ("unicycle3", ["--set", "plant.limits.enabled=true"])):
    out = f"{sys.argv[1]}/{model}.json"
    settings = ["--set", "path.waypoints=300", "--set", f"model={model}", *extra]
    assert main(["solve", "--quiet", *settings, "--json", out]) == 0
    with open(out) as f:
        costs[model] = json.load(f)["controllers"]["ilqr"]["cost"]
kernels = {"backward": fast.kernels().backward, "cost_change": fast.kernels().cost_change}
kernels.update({f"rollout {name}": fast.compiled_rollout(get_model(name)) for name in ("diffdrive7", "unicycle3")})
stats = {
    name: {"hits": sum(k.stats.cache_hits.values()), "misses": sum(k.stats.cache_misses.values()),
           "signatures": len(k.signatures)}
    for name, k in kernels.items()
}
print(json.dumps({"stats": stats, "costs": costs, "setup_time_s": fast.setup_time_s()}))
"""


def fresh_process(cache: Path, out: Path) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def cache_files(cache: Path) -> list[str]:
    return sorted(p.name for p in cache.rglob("*") if p.is_file())


def test_a_fresh_process_loads_every_kernel_from_the_cache(tmp_path):
    cache = tmp_path / "numba-cache"
    runs, files = [], []
    for _ in range(3):
        runs.append(fresh_process(cache, tmp_path))
        files.append(cache_files(cache))
    first, later = runs[0], runs[1:]
    assert set(first["stats"]) == {"backward", "cost_change", "rollout diffdrive7", "rollout unicycle3"}
    assert all(s["misses"] == 1 and s["hits"] == 0 for s in first["stats"].values()), first["stats"]
    assert files[0] and any(name.endswith(".nbc") for name in files[0])
    for run, names in zip(later, files[1:], strict=True):
        # one signature per kernel, loaded, none compiled
        assert all(s == {"hits": 1, "misses": 0, "signatures": 1} for s in run["stats"].values()), run["stats"]
        assert names == files[0]  # no cache growth
        assert run["costs"] == first["costs"]  # the cached code computes what the compiled one did
        assert run["setup_time_s"] > 0.0


ROLLOUT = """
import numpy as np
from solvers import fast, get_model

model = get_model("unicycle3")
kernel = fast.compiled_rollout(model)
X, U, X_new, U_new = np.zeros((3, 3)), np.ones((2, 2)), np.empty((3, 3)), np.empty((2, 2))
kernel(np.zeros(3), X, U, np.zeros((2, 2)), np.zeros((2, 2, 3)), 0.0, 0.1, np.full(2, np.inf), X_new, U_new)
expected = np.zeros(3)
for u in U:
    out = np.empty(3)
    model.step_into(expected, u, 0.1, out)
    expected = out
print(sum(kernel.stats.cache_misses.values()), bool(np.array_equal(X_new[-1], expected)))
"""


def test_an_edit_of_a_models_step_recompiles_the_cached_rollout(tmp_path):
    """numba's cache of the rollout follows the model's `step_into` (its own file is fast.py)."""
    import shutil

    shutil.copytree(ROOT / "solvers", tmp_path / "solvers", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)}

    def run() -> str:
        done = subprocess.run(
            [sys.executable, "-c", ROLLOUT], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
        )
        assert done.returncode == 0, done.stderr
        return done.stdout.split()

    assert run() == ["1", "True"]  # compiled
    assert run() == ["0", "True"]  # loaded
    models = tmp_path / "solvers" / "models.py"
    source = models.read_text()
    assert source.count("out[2] = x[2] + u[1] * dt") == 1
    models.write_text(source.replace("out[2] = x[2] + u[1] * dt", "out[2] = x[2] + 2.0 * u[1] * dt"))
    assert run() == ["1", "True"]  # the edited step, compiled: not the stale cached rollout
    assert run() == ["0", "True"]


def test_solve_reports_the_kernel_setup_apart_from_the_solve(tmp_path):
    """A solve long enough for numba: `setup_time_s` (kernel loading) is its own field, and
    iLQR's `solve_time_s` does not contain it."""
    from app.config import Config
    from app.report import solution_json
    from app.session import build_scenario, solve
    from solvers import fast

    solution = solve(build_scenario(Config({"path.waypoints": 300})))
    doc = solution_json(solution)
    assert "setup_time_s" in doc and doc["setup_time_s"] >= 0.0
    assert fast.setup_time_s() >= doc["setup_time_s"]
    assert solve(build_scenario(Config({"path.waypoints": 300}))).setup_time_s == 0.0, "loaded once per process"


API = """
import json
from solvers import ILQROptions, fast, ilqr
from app.config import Config
from app.session import build_scenario

problem = build_scenario(Config({"path.waypoints": 300})).problem
options = ILQROptions(backend="numba", ddp=True)
first, second = ilqr(problem, options=options), ilqr(problem, options=options)
print(json.dumps({"setup": [first.stats.setup_time_s, second.stats.setup_time_s], "loaded": fast.setup_time_s(),
                  "costs": [first.cost, second.cost]}))
"""


def test_the_solvers_api_reports_kernel_loading_apart_from_the_solve(tmp_path):
    """`ilqr()` on numba in a fresh process: the first solve's `setup_time_s` is the kernels' loading (all of
    this process's, counted before its solve clock starts), the second's 0 (the same problem, the same J)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}  # a cold cache: compiling, seconds
    done = subprocess.run([sys.executable, "-c", API], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    run = json.loads(done.stdout.strip().splitlines()[-1])
    first, second = run["setup"]
    assert first > 0.0 and second == 0.0
    assert first == pytest.approx(run["loaded"], rel=1e-9)  # every kernel loaded in the first solve's setup
    assert run["costs"][0] == run["costs"][1]
