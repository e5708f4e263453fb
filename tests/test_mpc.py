"""MPC and the plant argument: what a stopped run reports, why MPC's status is what it is, what a
`plant=` must be, and the `Status` docstring's references."""

import importlib
import re
from pathlib import Path

import numpy as np
import pytest

import solvers
from solvers import ILQROptions, PlantSpec, Signal, Status, ilqr, per_waypoint_lqr, tvlqr
from solvers.mpc import mpc
from solvers.plants import Plant

from conftest import load_reference


@pytest.fixture(scope="module")
def problem():
    return load_reference("bell_diffdrive7_N100")[0]


def test_a_stopped_mpc_on_a_plant_reports_what_the_robot_ran(problem):
    spec = PlantSpec(actuator_noise=(0.2, 0.2), mismatch=(0.5, 0.5), seed=3)
    plant = Plant(problem.model, problem.dt, spec)
    plant(problem.x0, problem.ur[0])  # a plant that already ran a period: only this run's periods count
    before = len(plant.history)
    result = mpc(problem, 10, plant=plant, progress=lambda k, n: Signal.STOP if k == 5 else None)
    ran = np.array(plant.history[before:])
    assert result.status is Status.STOPPED and len(ran) == 5
    np.testing.assert_array_equal(result.controls[:5], ran)
    assert np.all(np.isnan(result.controls[5:])) and np.all(np.isnan(result.commands[5:]))
    assert np.all(np.isnan(result.states[6:])) and np.all(np.isfinite(result.states[:6]))
    assert np.abs(result.controls[:5] - result.commands[:5]).min() > 0.0, "mismatch: the applied are not commanded"
    np.testing.assert_array_equal(result.plan_controls[:5], result.commands[:5])
    assert result.reason == "stopped by the caller before window k=5 of 99"


def test_a_finished_mpc_on_a_plant_reports_the_applied_controls(problem):
    plant = Plant(problem.model, problem.dt, PlantSpec(actuator_noise=(0.05, 0.05), mismatch=(0.9, 1.1), seed=1))
    result = mpc(problem, 10, plant=plant)
    np.testing.assert_array_equal(result.controls, np.array(plant.history))
    np.testing.assert_array_equal(result.states[1:, 3:5], result.controls, "diffdrive7's next v, omega: the applied")


def test_mpc_status_comes_with_the_window_and_the_count_that_set_it(problem):
    x0 = problem.x0.copy()
    x0[:3] += (1.0, -1.0, 2.5)
    result = mpc(problem.with_x0(x0), 10, ILQROptions(ddp=True, max_iterations=1))
    statuses = result.stats.mpc.window_statuses
    assert result.status is Status.MAX_ITERATIONS
    first, count = statuses.index(Status.MAX_ITERATIONS), statuses.count(Status.MAX_ITERATIONS)
    assert 0 < count < len(statuses), "some windows converge within one iteration, some do not"
    assert result.reason == (
        f"window k={first}: reached max_iterations=1; {count} of {len(statuses)} windows at max_iterations"
    )


def test_a_converged_mpc_names_its_worst_window_too(problem):
    result = mpc(problem, 10)
    statuses = result.stats.mpc.window_statuses
    worst = result.status
    assert worst.converged
    match = re.fullmatch(r"window k=(\d+): (.+); (\d+) of 99 windows at (\w+)", result.reason)
    assert match, result.reason
    assert statuses[int(match[1])] is worst and int(match[3]) == statuses.count(worst) and match[4] == worst.value
    assert all(s is not worst for s in statuses[: int(match[1])]), "the first window at the worst status"


def callable_plant(problem):
    return lambda x, u: problem.step(x, u)


@pytest.mark.parametrize(
    "run",
    [
        lambda p, plant: ilqr(p, options=ILQROptions(init="nominal", max_iterations=3), plant=plant),
        lambda p, plant: per_waypoint_lqr(p, plant=plant),
        lambda p, plant: tvlqr(p, plant=plant),
        lambda p, plant: mpc(p, 10, plant=plant),
    ],
    ids=["ilqr", "per_waypoint_lqr", "tvlqr", "mpc"],
)
def test_a_plant_without_observe_and_history_is_refused_by_name(problem, run):
    with pytest.raises(TypeError, match=r"^plant: expected a solvers\.Plant .*got function without observe, history"):
        run(problem, callable_plant(problem))


def test_the_project_plant_is_a_solvers_plant_and_a_step_function_is_not(problem):
    assert isinstance(Plant(problem.model, problem.dt, PlantSpec()), solvers.Plant)
    assert not isinstance(callable_plant(problem), solvers.Plant)
    assert solvers.PlantSpec is PlantSpec


def test_the_status_docstring_names_functions_that_exist():
    names = re.findall(r"`(\w+)\.(\w+)`", Status.__doc__)
    assert ("lqr", "closed_loop_sensitivity") in names and ("problem", "closed_loop_escape") in names
    modules = {path.stem for path in Path(solvers.__file__).parent.glob("*.py")}
    for owner, attribute in names:  # a module of solvers or a class it exports (not `stats.reason`, a field)
        if owner in modules:
            assert hasattr(importlib.import_module(f"solvers.{owner}"), attribute), f"{owner}.{attribute}"
        elif owner[0].isupper():
            assert hasattr(getattr(solvers, owner), attribute), f"{owner}.{attribute}"
