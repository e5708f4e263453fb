"""Plants: the continuous robot by RK4, noise, mismatch, limits, and Monte Carlo runs."""

import numpy as np
import pytest

from app.config import Config
from app.report import solution_json
from app.session import build_scenario, plant_spec, solve
from solvers import get_model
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
    plant = Plant(get_model("unicycle3"), 0.1, PlantSpec(limits=(0.5, 1.0), mismatch=(1.1, 0.9)))
    np.testing.assert_allclose(plant.applied(np.array([2.0, -3.0])), [0.55, -0.9])
    np.testing.assert_allclose(plant.applied(np.array([0.2, 0.5])), [0.22, 0.45])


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
    np.testing.assert_allclose(first.ilqr.controls, law, atol=1e-12)
    doc = solution_json(first)
    assert doc["plant"]["kind"] == "continuous" and doc["plant"]["noise"] is True and doc["plant"]["seed"] == 11


def test_limits_are_respected_in_the_closed_loop():
    config = Config({"plant.limits.enabled": True, "plant.limits.v_max": 1.0, "plant.limits.omega_max": 0.5})
    solution = solve(build_scenario(config))
    plant = Plant(solution.scenario.problem.model, 0.1, plant_spec(config))
    for result in (solution.lqr, solution.ilqr):
        applied = np.array([plant.applied(u) for u in result.controls])
        assert np.abs(applied[:, 0]).max() <= 1.0 and np.abs(applied[:, 1]).max() <= 0.5
        assert np.abs(result.states[1:, 3]).max() <= 1.0 + 1e-12, "diffdrive7's v state holds the applied v"
    assert np.abs(solution.lqr.controls).max() > 1.0, "LQR commands more than the limits give: it saturates"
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
    assert closed.info["window_iterations"][0] == full.iterations
    assert max(closed.info["window_iterations"][1:]) <= 2, "the shifted plan is already optimal"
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
