"""Monte Carlo and tuning on a real Dask cluster: a `dask scheduler` and two `dask worker`
processes started here on 127.0.0.1 (free ports) and stopped at the end; the results must be
those of a local run."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.config import Config
from app.executors import open_pool
from app.session import build_scenario, plant_spec, solve
from solvers.montecarlo import monte_carlo

pytest.importorskip("distributed")

NOISY = {
    "path.waypoints": 40,
    "plant.kind": "continuous",
    "plant.process_noise.x": 0.01,
    "plant.sensor_noise.y": 0.02,
    "plant.actuator_noise.v": 0.05,
    "plant.delay_steps": 1,
    "plant.actuator_lag": 0.1,
    "plant.seed": 3,
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dask_command() -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    return [str(exe)] if exe.exists() else [shutil.which("dask") or "dask"]


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = tmp_path_factory.mktemp("dask")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    common = {"env": env, "cwd": logs, "stdin": subprocess.DEVNULL}
    procs = [
        subprocess.Popen(
            [*dask_command(), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=open(logs / "scheduler.log", "w"),
            stderr=subprocess.STDOUT,
            **common,
        )
    ]
    for i in range(2):
        procs.append(
            subprocess.Popen(
                [*dask_command(), "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--no-nanny", "--local-directory", str(logs / f"w{i}")],
                stdout=open(logs / f"worker{i}.log", "w"), stderr=subprocess.STDOUT, **common,
            )
        )  # fmt: skip
    try:
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_monte_carlo_on_the_cluster_equals_the_local_run(scheduler):
    config = Config(NOISY)
    solution = solve(build_scenario(config))
    controllers = {"lqr": solution.lqr, "ilqr": solution.ilqr}
    problem, spec = solution.scenario.problem, plant_spec(config)
    local = monte_carlo(problem, controllers, spec, runs=30, jobs=1, keep_paths=2)
    with open_pool(scheduler=scheduler) as pool:
        assert pool.workers == 2
        remote = monte_carlo(
            problem, controllers, spec, runs=30, executor=pool.executor, workers=pool.workers, keep_paths=2
        )
    for name in controllers:
        for key, values in local[name].items():
            np.testing.assert_array_equal(remote[name][key], values)
    assert len(set(local["ilqr"]["cost"])) == 30


def test_tuning_on_the_cluster_equals_the_local_run(scheduler):
    pytest.importorskip("optuna")
    from app.tune import TuneSpec, run_tuning

    spec = TuneSpec(free=("cost.Q.x", "cost.R.v"), runs=3, trials=6, batch=3, seed=2)
    local = run_tuning(Config(NOISY), spec)
    with open_pool(scheduler=scheduler) as pool:
        remote = run_tuning(Config(NOISY), spec, executor=pool.executor)
    assert [t.params for t in remote.trials] == [t.params for t in local.trials]
    assert [t.values for t in remote.trials] == [t.values for t in local.trials]
    assert remote.heldout == local.heldout


def test_cli_compare_on_the_cluster_writes_the_local_numbers(scheduler, tmp_path):
    sets = sum((["--set", f"{k}={v}"] for k, v in NOISY.items()), [])
    assert main(["compare", *sets, "--runs", "8", "--jobs", "1", "--quiet", "--json", str(tmp_path / "a.json")]) == 0
    assert (
        main(["compare", *sets, "--runs", "8", "--scheduler", scheduler, "--quiet", "--json", str(tmp_path / "b.json")])
        == 0
    )
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert a["values"] == b["values"] and a["summary"] == b["summary"]


def test_an_unreachable_scheduler_is_exit_2_in_bounded_time(tmp_path):
    address = f"tcp://127.0.0.1:{free_port()}"  # nobody listens there
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "compare", "--runs", "2", "--scheduler", address, "--quiet",
         "--set", "plant.process_noise.x=0.01"],
        capture_output=True, text=True, timeout=120,  # a hang fails here
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert f"tracktune: --scheduler: cannot reach the Dask scheduler at {address}" in proc.stderr
    assert "Traceback" not in proc.stderr
    noisy = ["--set", "plant.process_noise.x=0.01"]
    assert main(["compare", "--runs", "2", "--scheduler", "127.0.0.1:8786", *noisy]) == 2  # not an address
