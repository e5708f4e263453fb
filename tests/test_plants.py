"""Plants: the continuous robot by RK4, noise, mismatch, limits, and Monte Carlo runs."""

from dataclasses import replace

import numpy as np
import pytest

from app.config import Config
from app.report import solution_json
from app.session import build_scenario, plant_spec, solve
from solvers import MODELS, BackendChoice, get_model
from solvers.montecarlo import monte_carlo, summarize
from solvers.plants import Plant, PlantSpec, rk4_unicycle


def exact_unicycle(pose, v, omega, t):
    """The continuous unicycle at constant (v, omega), in closed form."""
    x, y, th = pose
    th1 = th + omega * t
    return np.array([x + v / omega * (np.sin(th1) - np.sin(th)), y - v / omega * (np.cos(th1) - np.cos(th)), th1])


def test_rk4_converges_at_fourth_order_to_the_continuous_robot():
    pose, v, omega, dt = np.array([0.3, -0.2, 0.4]), 1.5, 2.5, 0.5
    exact = exact_unicycle(pose, v, omega, dt)
    errors = [np.abs(rk4_unicycle(pose, v, omega, dt, s) - exact).max() for s in (1, 2, 4, 8)]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > 12) and np.all(ratios < 20), ratios  # 2^4 = 16 per halving
    assert errors[-1] < 1e-6


@pytest.mark.parametrize("name", ["unicycle3", "diffdrive7"])
def test_continuous_plant_approaches_the_discrete_model_as_dt_shrinks(name):
    """Euler (the model) and the exact flow differ by O(dt^2) per step."""
    model = get_model(name)
    x = np.array([0.0, 0.0, 0.3, 1.0, 0.8, 0.0, 0.0][: model.n])
    u = np.array([1.0, 0.8])
    gaps = []
    for dt in (0.1, 0.05, 0.025):
        plant = Plant(model, dt, PlantSpec(kind="continuous", substeps=20))
        gaps.append(np.abs(plant(x, u) - model.step(x, u, dt)).max())
    assert gaps[0] / gaps[1] == pytest.approx(4, rel=0.1) and gaps[1] / gaps[2] == pytest.approx(4, rel=0.1)
    np.testing.assert_array_equal(plant(x, u)[3:], model.step(x, u, 0.025)[3:])  # non-pose states as in the model


def test_limits_and_mismatch_shape_what_reaches_the_robot():
    model, spec = get_model("unicycle3"), PlantSpec(limits=(0.5, 1.0), mismatch=(1.1, 0.9))
    np.testing.assert_allclose(Plant(model, 0.1, spec).actuate(np.array([2.0, -3.0])), [0.55, -0.9])
    np.testing.assert_allclose(Plant(model, 0.1, spec).actuate(np.array([0.2, 0.5])), [0.22, 0.45])


def test_noise_is_reproducible_for_a_seed():
    spec = PlantSpec(process_noise=(0.01, 0.01, 0.005), actuator_noise=(0.05, 0.05), seed=3)
    model, x, u = get_model("diffdrive7"), np.zeros(7), np.array([1.0, 0.1])
    a, b = Plant(model, 0.1, spec), Plant(model, 0.1, spec)
    np.testing.assert_array_equal([a(x, u) for _ in range(5)], [b(x, u) for _ in range(5)])
    c = Plant(model, 0.1, PlantSpec(process_noise=(0.01, 0.01, 0.005), seed=4))
    assert not np.allclose(a(x, u), c(x, u))


NOISY = {
    "plant.kind": "continuous",
    "plant.process_noise.x": 0.01,
    "plant.process_noise.y": 0.01,
    "plant.process_noise.theta": 0.005,
    "plant.actuator_noise.v": 0.05,
    "plant.seed": 11,
}


def test_solve_on_a_noisy_continuous_plant_is_reproducible_and_reported():
    config = Config(NOISY)
    first, again = solve(build_scenario(config)), solve(build_scenario(config))
    np.testing.assert_array_equal(first.ilqr.states, again.ilqr.states)
    assert not np.allclose(first.ilqr.states, first.ilqr.plan_states), "the plant is not the model"
    law = first.ilqr.plan_controls + np.einsum(
        "kij,kj->ki", first.ilqr.gains, first.ilqr.states[:-1] - first.ilqr.plan_states[:-1]
    )
    np.testing.assert_allclose(first.ilqr.commands, law, atol=1e-12)  # no sensor noise: the law sees x
    assert not np.allclose(first.ilqr.controls, first.ilqr.commands), "the actuator noise is in what ran"
    doc = solution_json(first)
    assert doc["plant"]["kind"] == "continuous" and doc["plant"]["noise"] is True and doc["plant"]["seed"] == 11
    np.testing.assert_array_equal(doc["controllers"]["ilqr"]["commands"], first.ilqr.commands)


def test_limits_are_respected_in_the_closed_loop_and_reports_show_what_was_applied():
    """Issue 12 item 1: controls, effort and J are of the applied (saturated) controls."""
    config = Config({"plant.limits.enabled": True, "plant.limits.v_max": 1.0, "plant.limits.omega_max": 0.5})
    solution = solve(build_scenario(config))
    problem = solution.scenario.problem
    for result in (solution.lqr, solution.ilqr):
        assert np.abs(result.controls[:, 0]).max() <= 1.0 and np.abs(result.controls[:, 1]).max() <= 0.5
        np.testing.assert_array_equal(result.controls, np.clip(result.commands, [-1.0, -0.5], [1.0, 0.5]))
        np.testing.assert_array_equal(result.states[1:, 3:5], result.controls, "diffdrive7's v, omega: the applied")
        assert result.metrics["control_effort"] == pytest.approx(0.1 * np.sum(result.controls**2), rel=1e-12)
        assert result.cost == pytest.approx(float(problem.cost(result.states, result.controls)), rel=1e-12)
        doc = solution_json(solution)["controllers"][result.name]
        np.testing.assert_array_equal(doc["controls"], result.controls)
        assert doc["metrics"]["control_effort"] == result.metrics["control_effort"]
    assert np.abs(solution.lqr.commands).max() > 1.0, "LQR commands more than the limits give: it saturates"
    assert solution.lqr.metrics["control_effort"] < 0.1 * np.sum(solution.lqr.commands**2)
    assert np.abs(solution.ilqr.plan_controls[:, 0]).max() <= 1.0 + 1e-12, "iLQR plans within the limits"
    assert np.abs(solution.ilqr.plan_controls[:, 1]).max() <= 0.5 + 1e-12


def test_monte_carlo_is_the_same_serial_and_in_processes():
    config = Config(NOISY)
    solution = solve(build_scenario(config))
    controllers = {"lqr": solution.lqr, "ilqr": solution.ilqr}
    problem, spec = solution.scenario.problem, plant_spec(config)
    serial = monte_carlo(problem, controllers, spec, runs=12, jobs=1)
    parallel = monte_carlo(problem, controllers, spec, runs=12, jobs=2)
    for name in controllers:
        for key, values in serial[name].items():
            np.testing.assert_array_equal(values, parallel[name][key])
    assert len(set(serial["ilqr"]["cost"])) == 12, "every run meets other noise"
    summary = summarize(serial["ilqr"])
    assert summary["cost"]["mean"] <= summary["cost"]["p95"] <= summary["cost"]["worst"]
    # run 0 is the solve's own closed loop (same seed)
    assert serial["ilqr"]["cost"][0] == pytest.approx(solution.ilqr.cost, rel=1e-12)


def test_mpc_without_noise_reproduces_the_full_horizon_plan():
    from solvers import ILQROptions, ilqr
    from solvers.mpc import mpc

    from conftest import load_reference

    problem, _ = load_reference("bell_diffdrive7_N100")
    tight = ILQROptions(tolerance=0.0, gradient_tolerance=1e-9, max_iterations=500, ddp=True, init="nominal")
    full = ilqr(problem, options=tight)
    closed = mpc(problem, horizon=problem.N - 1, options=tight)
    np.testing.assert_allclose(closed.states, full.plan_states, atol=1e-7)
    np.testing.assert_allclose(closed.controls, full.plan_controls, atol=1e-6)
    assert closed.stats.mpc.window_iterations[0] == full.iterations
    assert max(closed.stats.mpc.window_iterations[1:]) <= 2, "the shifted plan is already optimal"
    short = mpc(problem, horizon=10, options=tight)
    assert short.cost > full.cost, "a short horizon sees less of the path"


def test_mpc_on_a_noisy_plant_is_reproducible():
    from solvers.mpc import mpc

    from conftest import load_reference

    problem, _ = load_reference("bell_unicycle3_N100")
    spec = PlantSpec(kind="continuous", process_noise=(0.01, 0.01, 0.005), seed=5)
    a = mpc(problem, 15, plant=Plant(problem.model, problem.dt, spec))
    b = mpc(problem, 15, plant=Plant(problem.model, problem.dt, spec))
    np.testing.assert_array_equal(a.states, b.states)
    assert np.all(np.isfinite(a.states)) and a.metrics["final_position_error"] < 0.1


ROBOT = {  # everything a real robot adds at once
    "plant.process_noise.x": 0.01,
    "plant.process_noise.y": 0.01,
    "plant.process_noise.theta": 0.005,
    "plant.actuator_noise.v": 0.05,
    "plant.actuator_noise.omega": 0.05,
    "plant.sensor_noise.x": 0.02,
    "plant.sensor_noise.y": 0.02,
    "plant.sensor_noise.theta": 0.01,
    "plant.delay_steps": 2,
    "plant.actuator_lag": 0.15,
    "plant.limits.enabled": True,
    "plant.limits.v_max": 1.3,
    "plant.limits.omega_max": 1.0,
    "plant.mismatch.v_scale": 1.05,
    "plant.mismatch.omega_scale": 0.95,
    "plant.seed": 7,
}


def simulate(model: str, kind: str, x0, plan_X, plan_U, K, dt: float, c: Config, seed: int):
    """An independent simulation of the robot, scalar Python: the documented period (sensor,
    law, delay, lag, actuator noise, saturation, mismatch, motion, process noise) and the
    documented noise streams (children process, actuator, sensor of SeedSequence(seed)); the
    continuous robot moves along the exact arc. Returns states, applied controls, commands."""
    process, actuator, sensor = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    std = {
        "process": [c["plant.process_noise.x"], c["plant.process_noise.y"], c["plant.process_noise.theta"]],
        "sensor": [c["plant.sensor_noise.x"], c["plant.sensor_noise.y"], c["plant.sensor_noise.theta"]],
        "actuator": [c["plant.actuator_noise.v"], c["plant.actuator_noise.omega"]],
    }
    limits = [c["plant.limits.v_max"], c["plant.limits.omega_max"]] if c["plant.limits.enabled"] else [1e300] * 2
    scale = [c["plant.mismatch.v_scale"], c["plant.mismatch.omega_scale"]]
    tau, delay = c["plant.actuator_lag"], c["plant.delay_steps"]
    x, states, commands, applied, level = list(x0), [list(x0)], [], [], None
    for k in range(len(plan_U)):
        seen = list(x)
        for i, e in enumerate(sensor.standard_normal(3)):
            seen[i] += e * std["sensor"][i]
        u = [plan_U[k][j] + sum(K[k][j][i] * (seen[i] - plan_X[k][i]) for i in range(len(x))) for j in range(2)]
        commands.append(u)
        arrived = commands[max(0, k - delay)]
        if level is None or tau == 0:
            level = list(arrived)
        else:
            level = [lv + (1 - np.exp(-dt / tau)) * (a - lv) for lv, a in zip(level, arrived, strict=True)]
        noise = actuator.standard_normal(2)
        a = [min(max(level[j] + noise[j] * std["actuator"][j], -limits[j]), limits[j]) * scale[j] for j in range(2)]
        applied.append(a)
        v, w = (x[3], x[4]) if model == "diffdrive7" else (a[0], a[1])
        if kind == "continuous" and abs(w) > 1e-9:
            pose = list(exact_unicycle(x[:3], v, w, dt))
        else:
            pose = [x[0] + v * np.cos(x[2]) * dt, x[1] + v * np.sin(x[2]) * dt, x[2] + w * dt]
        x = pose + ([a[0], a[1], a[0] - x[3], a[1] - x[4]] if model == "diffdrive7" else [])
        for i, e in enumerate(process.standard_normal(3)):
            x[i] += e * std["process"][i]
        states.append(list(x))
    return np.array(states), np.array(applied), np.array(commands)


@pytest.mark.parametrize("model,kind", [("unicycle3", "model"), ("diffdrive7", "model"), ("diffdrive7", "continuous")])
def test_sensor_noise_delay_and_lag_match_an_independent_simulation_for_both_controllers(model, kind):
    config = Config({**ROBOT, "model": model, "plant.kind": kind, "plant.substeps": 40})
    solution = solve(build_scenario(config))
    problem = solution.scenario.problem
    atol = 1e-10 if kind == "model" else 1e-6  # RK4 against the exact arc
    for result in (solution.lqr, solution.ilqr):  # the same seed: both meet the same realization
        X, A, C = simulate(
            model, kind, problem.x0, result.plan_states, result.plan_controls, result.gains, problem.dt, config, 7
        )
        np.testing.assert_allclose(result.states, X, atol=atol)
        np.testing.assert_allclose(result.controls, A, atol=atol)
        np.testing.assert_allclose(result.commands, C, atol=atol * 100)
    assert solution.lqr.metrics["rms_position_error"] > 0.0


def test_each_new_plant_effect_changes_the_closed_loop():
    base = solve(build_scenario(Config({"plant.seed": 3}))).ilqr
    for key, value in (("plant.sensor_noise.x", 0.05), ("plant.delay_steps", 3), ("plant.actuator_lag", 0.3)):
        other = solve(build_scenario(Config({"plant.seed": 3, key: value}))).ilqr
        assert np.abs(other.states - base.states).max() > 1e-3, key
    delayed = solve(build_scenario(Config({"plant.delay_steps": 3}))).ilqr
    np.testing.assert_array_equal(delayed.controls[3:], delayed.commands[:-3])  # u_k runs at k + 3
    np.testing.assert_array_equal(delayed.controls[:3], np.repeat(delayed.commands[:1], 3, axis=0))


@pytest.mark.parametrize("kind", ["model", "continuous"])
@pytest.mark.parametrize("model", sorted(MODELS))
def test_batched_closed_loops_have_the_bits_of_the_one_at_a_time_loop(kind, model):
    """Each backend ran as chosen (numpy even where numba is installed), and every model's compiled
    loop (its own step, its own speeds on the pose) is the numpy loop to round-off."""
    from solvers import fast
    from solvers.closedloops import closed_loops
    from solvers.sim import plant_loop

    config = Config({**ROBOT, "plant.kind": kind, "model": model})
    solution = solve(build_scenario(config))
    problem, spec, r = solution.scenario.problem, plant_spec(config), solution.lqr
    seeds = range(20, 26)
    numpy, numba = BackendChoice("numpy"), BackendChoice("numba")
    batch = closed_loops(problem, r.plan_states, r.plan_controls, r.gains, spec, seeds, backend=numpy)
    assert batch.backend == "numpy"
    for i, seed in enumerate(seeds):
        one = plant_loop(
            problem, r.plan_states, r.plan_controls, r.gains, Plant(problem.model, 0.1, replace(spec, seed=seed))
        )
        for got, want in zip((batch.states[i], batch.controls[i], batch.commands[i]), one, strict=True):
            np.testing.assert_array_equal(got, want)
    assert len({float(c) for c in batch.measures(problem)["cost"]}) == len(seeds)
    if fast.AVAILABLE:
        compiled = closed_loops(problem, r.plan_states, r.plan_controls, r.gains, spec, seeds, backend=numba)
        assert compiled.backend == "numba"
        np.testing.assert_allclose(compiled.states, batch.states, rtol=0, atol=1e-12)
        np.testing.assert_allclose(compiled.controls, batch.controls, rtol=0, atol=1e-12)


def test_monte_carlo_with_mpc_reruns_mpc_on_every_seed():
    from app.session import ilqr_options
    from solvers.montecarlo import RecedingHorizon

    config = Config({**NOISY, "path.waypoints": 30, "mpc.enabled": True, "mpc.horizon": 8})
    solution = solve(build_scenario(config))
    controllers = {"ilqr": solution.ilqr, "mpc": RecedingHorizon(8, ilqr_options(config), solution.ilqr.plan_controls)}
    values = monte_carlo(solution.scenario.problem, controllers, plant_spec(config), runs=3, jobs=1)
    assert values["mpc"]["cost"][0] == pytest.approx(solution.mpc.cost, rel=1e-12), "run 0: the solve's own seed"
    assert len(set(values["mpc"]["cost"])) == 3


def test_a_model_must_say_which_speeds_move_its_pose():
    """A new model without `speed_states` cannot be made (it would get another model's rule)."""
    from solvers import Model, Unicycle3

    methods = {k: v for k, v in vars(Unicycle3).items() if not k.startswith("__") and k != "speed_states"}
    with pytest.raises(TypeError, match="speed_states"):
        type("Bare", (Model,), methods)()


def test_the_continuous_plant_moves_the_pose_by_the_models_speed_states_not_its_name():
    from solvers import DiffDrive7, fast
    from solvers.closedloops import closed_loops
    from solvers.plants import move, pose_speeds

    from conftest import load_reference

    class ControlsMovePose(DiffDrive7):  # still named "diffdrive7"
        speed_states = None

    x, a = np.array([0.1, -0.2, 0.3, 1.0, 0.8, 0.0, 0.0]), np.array([0.4, -0.5])
    spec, dt = PlantSpec(kind="continuous", substeps=20), 0.1
    for model, (v, omega) in ((DiffDrive7(), (1.0, 0.8)), (ControlsMovePose(), (0.4, -0.5))):
        assert tuple(map(float, pose_speeds(model, x, a))) == (v, omega)
        moved = move(model, dt, spec, x, a, np.zeros(3))
        np.testing.assert_array_equal(moved[:3], rk4_unicycle(x[:3], v, omega, dt, 20))
    # the batched loops, numpy and compiled, take the rule from the model as well
    problem = load_reference("bell_diffdrive7_N100")[0]
    problem = replace(problem, model=ControlsMovePose())
    K = np.zeros((problem.N - 1, 2, 7))
    noisy = PlantSpec(kind="continuous", actuator_noise=(0.05, 0.05))
    backends = ("numpy", "numba") if fast.AVAILABLE else ("numpy",)
    loops = {b: closed_loops(problem, problem.r, problem.ur, K, noisy, range(3), BackendChoice(b)) for b in backends}
    for b, run in loops.items():
        assert run.backend == b
        pose = rk4_unicycle(run.states[:, :-1, :3], run.controls[..., 0], run.controls[..., 1], problem.dt, 10)
        np.testing.assert_allclose(run.states[:, 1:, :3], pose, rtol=0, atol=1e-12, err_msg=b)


def test_monte_carlo_runs_the_fixed_controllers_on_the_callers_backend(tmp_path):
    """In a fresh process: an explicit numpy choice runs the numpy loops (the numba kernel is never
    imported, with numba installed or not); a choice of numba at every horizon runs the kernel."""
    import subprocess
    import sys
    from pathlib import Path

    child = """
import sys
sys.path.insert(0, "tests")
from conftest import load_reference
from solvers import BackendChoice, PlantSpec, fast, per_waypoint_lqr
from solvers.montecarlo import monte_carlo
problem = load_reference("bell_diffdrive7_N100")[0]
lqr = per_waypoint_lqr(problem, backend=BackendChoice("numpy"))
choice = BackendChoice(sys.argv[1]) if sys.argv[1] != "preloaded" else BackendChoice.preloaded()
values = monte_carlo(problem, {"lqr": lqr}, PlantSpec(process_noise=(0.01, 0.01, 0.0)), 4, jobs=1, backend=choice)
print(len(values["lqr"]["cost"]), "solvers.closedloops_kernel" in sys.modules, fast.AVAILABLE)
"""
    root = Path(__file__).resolve().parents[1]
    for choice in ("numpy", "preloaded"):
        done = subprocess.run([sys.executable, "-c", child, choice], cwd=root, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        runs, kernel, numba = done.stdout.split()
        assert runs == "4"
        assert kernel == ("True" if choice == "preloaded" and numba == "True" else "False"), (choice, done.stdout)
