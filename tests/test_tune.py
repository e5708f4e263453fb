"""`tracktune tune` and `app.tune.run_tuning`: reproducible, honest about held-out seeds, and
every trial's value re-measured by an independent closed loop."""

import json
import os
import signal
import subprocess
import sys
import threading
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

from app.cli import main
from app.config import Config, ConfigError, load_yaml
from app.session import build_scenario, plant_spec, solve
from app.tune import (
    SAMPLER_NEEDS,
    SAMPLERS,
    Constraint,
    TuneSpec,
    check_tuning,
    run_tuning,
    sampler_missing,
    tuned_yaml,
)
from solvers.plants import Plant
from solvers.problem import tracking_metrics
from solvers.sim import plant_loop

pytest.importorskip("optuna")

ROBOT = {
    "path.waypoints": 30,
    "plant.sensor_noise.x": 0.02,
    "plant.sensor_noise.y": 0.02,
    "plant.actuator_noise.v": 0.05,
    "plant.delay_steps": 1,
    "plant.seed": 4,
}
ROBOT_SETS = sum((["--set", f"{k}={v}"] for k, v in ROBOT.items()), [])
SMALL = TuneSpec(free=("cost.Q.x", "cost.Q.y", "cost.R.v"), runs=3, trials=9, batch=4, seed=1)


def measured(config: Config, controller: str, seeds: range, metric: str) -> float:
    """The mean of a metric over one-at-a-time closed loops of `controller` on the plant."""
    solution = solve(build_scenario(config))
    problem, r = solution.scenario.problem, getattr(solution, controller)
    values = []
    for seed in seeds:
        X, U, _ = plant_loop(
            problem,
            r.plan_states,
            r.plan_controls,
            r.gains,
            Plant(problem.model, problem.dt, plant_spec(config, seed - config["plant.seed"])),
        )
        values.append(float(problem.cost(X, U)) if metric == "cost" else tracking_metrics(problem, X, U)[metric])
    return float(np.mean(values))


@pytest.fixture(scope="module")
def tuned():
    return run_tuning(Config(ROBOT), SMALL)


def test_tuning_is_reproducible_and_its_values_are_what_the_closed_loop_measures(tuned):
    again = run_tuning(Config(ROBOT), SMALL)
    assert [t.params for t in again.trials] == [t.params for t in tuned.trials]
    assert [t.values for t in again.trials] == [t.values for t in tuned.trials]
    assert len(tuned.trials) == 9 and tuned.trials[0].params == {"cost.Q.x": 10.0, "cost.Q.y": 10.0, "cost.R.v": 0.1}
    best = tuned.best[0]
    assert best.values[0] == min(t.values[0] for t in tuned.trials if t.feasible)
    config = Config(ROBOT).replace(best.params)
    assert best.values[0] == pytest.approx(measured(config, "ilqr", range(4, 7), "rms_position_error"), rel=1e-12)
    held = measured(config, "ilqr", range(7, 10), "rms_position_error")  # held-out: seeds plant.seed + K ..
    assert tuned.heldout["tuned"]["rms_position_error"] == pytest.approx(held, rel=1e-12)
    start_held = measured(Config(ROBOT), "ilqr", range(7, 10), "rms_position_error")
    assert tuned.heldout["start"]["rms_position_error"] == pytest.approx(start_held, rel=1e-12)
    assert len({t.values[0] for t in tuned.trials}) > 5, "the search moves"


def test_tuned_yaml_loads_for_solve_and_compare_with_its_provenance(tuned, tmp_path):
    path = tmp_path / "TUNED.yaml"
    path.write_text(tuned_yaml(tuned))
    config = load_yaml(path)
    for key, value in tuned.best[0].params.items():
        assert config[key] == pytest.approx(value, rel=1e-15)
    assert config["plant.delay_steps"] == 1
    doc = __import__("yaml").safe_load(path.read_text())
    prov = doc["provenance"]
    assert (
        prov["objective"] == ["rms_position_error"]
        and prov["train_seeds"] == [4, 6]
        and prov["heldout_seeds"] == [7, 9]
    )
    assert prov["value"]["train"]["rms_position_error"] == tuned.best[0].values[0]
    assert main(["solve", str(path), "--quiet"]) == 0
    assert main(["compare", str(path), "--runs", "2", "--jobs", "1", "--quiet"]) == 0


def test_a_process_pool_gives_the_same_trials():
    with ProcessPoolExecutor(2) as pool:
        pooled = run_tuning(Config(ROBOT), replace(SMALL, trials=5), executor=pool)
    local = run_tuning(Config(ROBOT), replace(SMALL, trials=5))
    assert [t.values for t in pooled.trials] == [t.values for t in local.trials]
    assert pooled.heldout == local.heldout


def test_constraints_are_met_by_the_best_and_lqr_can_be_tuned():
    bound = 0.4
    result = run_tuning(
        Config(ROBOT),
        replace(
            SMALL,
            controller="lqr",
            objectives=("rms_position_error",),
            constraints=(Constraint("control_effort", bound),),
            sampler="tpe",
        ),
    )
    for t in result.trials:
        assert t.feasible == (t.stats["control_effort"] <= bound)
    if result.best:
        assert result.best[0].stats["control_effort"] <= bound
    start = result.trials[0]
    assert start.stats["rms_position_error"] == pytest.approx(
        measured(Config(ROBOT), "lqr", range(4, 7), "rms_position_error"), rel=1e-12
    )


def test_two_objectives_give_a_pareto_front():
    result = run_tuning(
        Config(ROBOT), replace(SMALL, objectives=("rms_position_error", "control_effort"), sampler="random", trials=8)
    )
    front = result.best
    assert front
    feasible = [t for t in result.trials if t.feasible]
    for t in front:
        assert not any(
            o.values[0] <= t.values[0] and o.values[1] <= t.values[1] and o.values != t.values for o in feasible
        )
    for t in feasible:
        if t not in front:
            assert any(f.values[0] <= t.values[0] and f.values[1] <= t.values[1] for f in front)


def test_cancel_keeps_the_best_so_far():
    cancel = threading.Event()

    def progress(done, total, best, trials):
        if done >= 3:
            cancel.set()

    result = run_tuning(Config(ROBOT), replace(SMALL, trials=40, batch=2), progress=progress, cancel=cancel)
    assert result.cancelled and 3 <= len(result.trials) < 40
    assert result.best[0].values[0] == min(t.values[0] for t in result.trials if t.feasible)
    assert "tuned" in result.heldout


@pytest.mark.parametrize(
    "args,argument",
    [
        (["--trials", "0"], "--trials"),
        (["--objective", "nope"], "--objective"),
        (["--constraint", "max_position_error<0.5"], "--constraint"),
        (["--constraint", "unknown<=0.5"], "--constraint"),
        (["--free", "cost.Q.nope"], "--free"),
        (["--free", "ilqr.ddp"], "--free"),
        (["--stat", "median"], "--stat"),
        (["--controller", "pid"], "--controller"),
        (["--jobs", "0"], "--jobs"),
        (["--runs", "5000"], "--runs"),
        (["--sampler", "cmaes", "--objective", "cost", "--objective", "control_effort"], "--sampler"),
    ],
)
def test_bad_input_is_exit_2_naming_the_argument(args, argument, tmp_path, capsys):
    assert main(["tune", "--out", str(tmp_path / "t.yaml"), *args]) == 2
    err = capsys.readouterr().err
    assert f"tracktune: {argument}:" in err and "Traceback" not in err
    assert not (tmp_path / "t.yaml").exists()


def test_cli_writes_tuned_yaml_and_every_trial(tmp_path, capsys):
    out, js = tmp_path / "TUNED.yaml", tmp_path / "trials.json"
    argv = ["tune", "--free", "cost.Q.x", "--free", "cost.R.omega", "--runs", "2", "--trials", "5", "--jobs", "1"]
    argv += [*ROBOT_SETS, "--out", str(out), "--json", str(js)]
    assert main(argv) == 0
    doc = json.loads(js.read_text())
    assert doc["schema"] == "tracktune.tune/1" and len(doc["trials"]) == 5
    assert set(doc["heldout"]) == {"start", "tuned"}
    assert "held-out" in capsys.readouterr().out
    assert load_yaml(out)["cost.Q.x"] == doc["trials"][doc["best"][0]]["params"]["cost.Q.x"]


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_ctrl_c_stops_and_keeps_the_best(tmp_path, jobs):
    """SIGINT to the whole process group, as a terminal sends it (pool workers included)."""
    out = tmp_path / "TUNED.yaml"
    argv = [
        sys.executable,
        "-m",
        "app.cli",
        "tune",
        "--runs",
        "2",
        "--trials",
        "2000",
        "--jobs",
        jobs,
        "--out",
        str(out),
    ]
    argv += ROBOT_SETS
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    seen = ""
    while "6/2000" not in seen:  # progress reached a few trials
        char = proc.stderr.read(1)
        assert char, f"tune ended early: {seen[-300:]}"
        seen += char
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-500:]
    prov = __import__("yaml").safe_load(out.read_text())["provenance"]
    assert prov["cancelled"] is True and 6 <= prov["trials"] < 2000
    assert "cancelled" in stdout


def drive(search, f, evaluations: int, batch: int = 4) -> list[tuple[dict, float]]:
    """Run a `CoordinateSearch` on `f(params) -> value` from its start; every (point, value)."""
    start = {p.key: 10.0**0 for p in search.free}
    seen = [(start, f(start))]
    search.tell([start], [seen[0][1]])
    while len(seen) < evaluations:
        points = search.propose(batch)
        values = [f(p) for p in points]
        search.tell(points, values)
        seen += list(zip(points, values, strict=True))
    return seen


def test_the_coordinate_search_steps_onto_the_minimum_of_a_quadratic_and_downhill_on_a_slope():
    import math

    from app.tune import CoordinateSearch, FreeParam

    free = [FreeParam(f"cost.Q.{s}", 1e-4, 1e4, True, False) for s in ("x", "y", "theta", "v")]
    target, curvature = {"cost.Q.x": 0.3, "cost.Q.y": -0.7, "cost.Q.theta": 0.9}, {"cost.Q.x": 1, "cost.Q.y": 5}

    def f(p):  # a quadratic in log10 of three weights, a slope in the fourth (no curvature: 2h downhill)
        return sum(curvature.get(k, 2) * (math.log10(p[k]) - t) ** 2 for k, t in target.items()) + 0.2 * math.log10(
            p["cost.Q.v"]
        )

    seen = drive(CoordinateSearch(free, {p.key: 1.0 for p in free}, seed=3), f, 2 * len(free) + 3)
    polls, (half, _), (full, _) = seen[1 : 2 * len(free) + 1], *seen[2 * len(free) + 1 :]
    assert sorted(round(abs(math.log10(v)), 12) for p, _ in polls for v in p.values() if v != 1.0) == [0.5] * 8
    for key, t in target.items():  # the parabola through three exact values has its minimum at the target
        assert math.log10(full[key]) == pytest.approx(t, abs=1e-9)
        assert math.log10(half[key]) == pytest.approx(t / 2, abs=1e-9)
    assert math.log10(full["cost.Q.v"]) == pytest.approx(-1.0, abs=1e-12)  # 2h = 1 decade down the slope


def test_the_coordinate_search_halves_its_step_when_an_iteration_finds_nothing_better():
    import math

    from app.tune import CoordinateSearch, FreeParam

    free = [FreeParam(f"cost.R.{s}", 1e-4, 1e3, True, False) for s in ("v", "omega")]
    search = CoordinateSearch(free, {p.key: 1.0 for p in free}, seed=0)
    seen = drive(search, lambda p: sum(math.log10(v) ** 2 for v in p.values()), 1 + 4 + 4, batch=2)
    assert all(v >= seen[0][1] for _, v in seen)
    first, second = seen[1:5], seen[5:9]  # the model step lands on the centre: not evaluated, the step halves
    assert {round(abs(math.log10(v)), 12) for p, _ in first for v in p.values() if v != 1.0} == {0.5}
    assert {round(abs(math.log10(v)), 12) for p, _ in second for v in p.values() if v != 1.0} == {0.25}
    assert search.scale == 0.5


def test_the_default_search_is_the_coordinate_search_and_improves_on_the_start(tuned):
    assert tuned.sampler == "coordinate" == TuneSpec().sampler
    start = tuned.trials[0]
    assert tuned.best[0].values[0] < start.values[0], "nine trials of three weights find a better point"
    moved = [{k for k in t.params if t.params[k] != start.params[k]} for t in tuned.trials[1:7]]
    assert all(len(m) == 1 for m in moved), "an iteration polls one weight at a time"


def test_cli_two_objectives_default_to_a_front_search(tmp_path):
    out, js = tmp_path / "TUNED.yaml", tmp_path / "trials.json"
    argv = ["tune", "--free", "cost.Q.x", "--runs", "2", "--trials", "3", "--jobs", "1", "--quiet", *ROBOT_SETS]
    argv += ["--objective", "rms_position_error", "--objective", "control_effort", "--out", str(out), "--json", str(js)]
    assert main(argv) == 0
    doc = json.loads(js.read_text())
    assert doc["provenance"]["sampler"] == "tpe" and len(doc["trials"]) == 3 and doc["best"]


def refused(argv: list[str], tmp_path, capsys) -> str:
    """Run `tracktune tune ... --out --json` in this process: exit 2, no traceback, nothing written;
    the message."""
    out, js = tmp_path / "TUNED.yaml", tmp_path / "trials.json"
    assert main(["tune", *argv, "--out", str(out), "--json", str(js)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "trials [" not in err, "refused before any trial"
    assert not out.exists() and not js.exists()
    return err


@pytest.mark.parametrize("sampler", sorted(SAMPLER_NEEDS))
def test_a_sampler_whose_package_is_missing_is_refused_before_any_trial(sampler, tmp_path, capsys, monkeypatch):
    """Trial: `--sampler gp` without torch ran 10 random start-up trials, then a traceback, exit 1."""
    module, how = SAMPLER_NEEDS[sampler]
    monkeypatch.setitem(sys.modules, module, None)  # this install without it (an import of it now fails)
    err = refused([*ROBOT_SETS, "--sampler", sampler, "--trials", "14", "--runs", "2"], tmp_path, capsys)
    assert f"tracktune: --sampler: {sampler} needs the package {module}: {how}" in err
    told = []
    with pytest.raises(ConfigError, match=module):
        run_tuning(Config(ROBOT), replace(SMALL, sampler=sampler), progress=lambda *a: told.append(a))
    assert not told, "no trial ran"


def test_every_sampler_offered_is_checked_for_what_it_needs():
    """coordinate, tpe and random need optuna alone; cmaes and gp their package, checked up front."""
    import importlib.util

    for sampler in SAMPLERS:
        need = SAMPLER_NEEDS.get(sampler)
        if need is None:
            assert sampler_missing(sampler) is None
        else:
            assert (sampler_missing(sampler) is None) == (importlib.util.find_spec(need[0]) is not None)


def test_gp_without_torch_is_exit_2_in_a_fresh_process(tmp_path):
    """The trial's command as it ran (a real install without torch), in its own process."""
    pytest.importorskip("optuna")
    if __import__("importlib.util").util.find_spec("torch") is not None:
        pytest.skip("torch is installed: --sampler gp can run here")
    out, js = tmp_path / "x.yaml", tmp_path / "x.json"
    argv = [sys.executable, "-m", "app.cli", "tune", "--set", "plant.process_noise.x=0.01", "--sampler", "gp"]
    argv += ["--trials", "14", "--out", str(out), "--json", str(js)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-500:]
    assert "tracktune: --sampler: gp needs the package torch: pip install torch" in proc.stderr
    assert "Traceback" not in proc.stderr and "trials [" not in proc.stderr
    assert not out.exists() and not js.exists()


def test_a_noise_free_plant_is_refused_as_compare_refuses_it(tmp_path, capsys):
    """Trial: tuning on a noise-free plant ran, train = held-out; compare and the Monte Carlo refuse it."""
    err = refused(["--trials", "4", "--runs", "2"], tmp_path, capsys)
    assert "tracktune: plant: nothing to tune over seeds: the plant is noise-free" in err
    for setting in ("plant.process_noise", "plant.actuator_noise", "plant.sensor_noise"):
        assert setting in err
    assert main(["compare", "--runs", "2", "--quiet"]) == 2
    compare = capsys.readouterr().err.strip().removeprefix("tracktune: plant: ")
    assert compare in err, "the same reason as compare's"
    with pytest.raises(ConfigError, match="noise-free"):
        run_tuning(Config({"path.waypoints": 30, "plant.delay_steps": 2}), SMALL)  # a delay is not noise


def test_mpc_without_mpc_enabled_is_refused_as_export_refuses_it(tmp_path, capsys):
    """Trial: `--controller mpc` with mpc.enabled false ran 31 s and wrote mpc.enabled: false."""
    err = refused([*ROBOT_SETS, "--controller", "mpc", "--trials", "4", "--runs", "2"], tmp_path, capsys)
    assert "tracktune: --controller: mpc: mpc.enabled is false (set it, e.g. --set mpc.enabled=true)" in err
    policy = tmp_path / "policy.json"
    argv = ["export", *ROBOT_SETS, "--controller", "mpc", "--format", "json", "--out", str(policy)]
    assert main(argv) == 2 and not policy.exists()
    assert "mpc.enabled is false (set it, e.g. --set mpc.enabled=true)" in capsys.readouterr().err
    check_tuning(Config({**ROBOT, "mpc.enabled": True}), replace(SMALL, controller="mpc"))  # enabled: accepted


def test_every_refusal_is_said_at_once(tmp_path, capsys):
    """A noise-free plant, MPC off and a bad budget: one exit 2 naming each."""
    err = refused(["--controller", "mpc", "--trials", "0"], tmp_path, capsys)
    assert "tracktune: plant:" in err and "tracktune: --controller:" in err and "tracktune: --trials:" in err


def test_the_cli_s_own_refusals_are_said_with_the_others(tmp_path, capsys):
    """Trial: a bad --constraint or --jobs 0 was said alone, hiding the other reasons."""
    err = refused(["--jobs", "0", "--constraint", "effort<<3", "--objective", "nosuch"], tmp_path, capsys)
    for named in ("--jobs", "--constraint", "--objective", "plant"):
        assert f"tracktune: {named}: " in err, (named, err)
