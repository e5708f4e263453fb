"""Numbers a controls engineer can trust (issue 12): each result checked against an independent
computation — scipy's L-BFGS-B on the controls with the adjoint gradient, finite differences,
the unclamped Riccati recursion, hand-computed metrics."""

import itertools
import json
import os
import stat
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize

from app.cli import main
from app.config import Config, ConfigError
from app.metrics import metric
from app.report import TABLE_KEYS, comparison_rows
from app.session import build_scenario, ilqr_options, rerun_on_plant, solve
from solvers import (
    ILQROptions,
    ProblemError,
    Signal,
    Status,
    TrackingProblem,
    cost_gradient,
    fast,
    ilqr,
    linearize,
    per_waypoint_lqr,
    rollout,
)
from solvers.backends import Expansion
from solvers.lqr import DIVERGED_SENSITIVITY
from solvers.mpc import mpc
from solvers.problem import GRADIENT_SLACK, closed_loop_escape
from solvers.riccati import backward_pass
from solvers.starts import CAREFUL, careful_mu, initial_guesses

BACKENDS = ["numpy", "parallel"] + (["numba"] if fast.AVAILABLE else [])


def lbfgs(problem, U0: np.ndarray) -> float:
    """J at scipy's L-BFGS-B optimum of J(U) from `U0`, with the adjoint gradient."""
    T, m = U0.shape

    def f(u):  # J and its adjoint gradient (`cost_gradient`) on one rollout
        U = u.reshape(T, m)
        X = rollout(problem, U)
        return float(problem.cost(X, U)), Expansion.at(problem, X, U).adjoint[1].ravel()

    options = {"maxiter": 3000, "gtol": 1e-7, "ftol": 1e-13, "maxcor": 20}
    return float(scipy.optimize.minimize(f, U0.ravel(), jac=True, method="L-BFGS-B", options=options).fun)


def scenario(**updates):
    return build_scenario(Config().replace(updates))


# item 2: the feedback that runs on the plant where the plan sits at a control bound
def test_limited_ilqr_feeds_back_on_clamped_controls_and_does_better_on_a_noisy_plant():
    noisy = {
        "plant.limits.enabled": True,
        "plant.limits.v_max": 1.2,
        "plant.limits.omega_max": 2.0,
        **{f"plant.process_noise.{s}": 0.02 for s in ("x", "y", "theta")},
        **{f"plant.actuator_noise.{c}": 0.05 for c in ("v", "omega")},
    }
    sc = scenario(**noisy)
    problem = sc.problem
    result = ilqr(problem, options=ilqr_options(sc.config))
    at_bound = np.isclose(np.abs(result.plan_controls[:, 0]), 1.2)
    assert at_bound.sum() > 50, "the plan holds v at its bound on most knots"
    A, B = linearize(problem, result.plan_states, result.plan_controls)
    unclamped = backward_pass(problem, result.plan_states, result.plan_controls, A, B).K
    np.testing.assert_allclose(result.gains, unclamped, rtol=1e-9, atol=1e-12)
    assert np.abs(result.gains[at_bound, 0]).max() > 0.1, "v gets feedback where the plan is at its bound"
    # the box-QP pass's law (no feedback on clamped rows) against the shipped one, same plan, same noise
    box = backward_pass(problem, result.plan_states, result.plan_controls, A, B, limits=np.array([1.2, 2.0])).K
    assert np.all(box[at_bound, 0] == 0.0)
    clamped = replace(result, law=replace(result.law, gains=box))
    runs = range(30)
    shipped = np.mean([rerun_on_plant(sc, result, i).cost for i in runs])
    zeroed = np.mean([rerun_on_plant(sc, clamped, i).cost for i in runs])
    assert shipped < 0.95 * zeroed, (shipped, zeroed)


# item 3: DDP no longer stalls with mu bouncing; it reaches the L-BFGS-B optimum
def test_ddp_reaches_the_lbfgs_optimum_on_the_long_coarse_unicycle_path():
    sc = scenario(
        **{"model": "unicycle3", "dt": 1.0, "path.waypoints": 300, "lqr.mode": "tvlqr"},
        **{"initial_offset.dx": 0.3, "initial_offset.dy": -5, "initial_offset.dtheta": 2},
    )
    problem = sc.problem
    result = ilqr(problem, options=ilqr_options(sc.config))
    assert result.status.converged, result.reason
    assert result.iterations < 100
    assert result.cost < 190.0, "it stalled at J = 14156.8 before; L-BFGS-B from the nominal start: 187.862"
    assert (
        np.abs(cost_gradient(problem, result.plan_controls)).max() < GRADIENT_SLACK * 1e-6
    )  # the adjoint, independently


# items 4 and 5: one config, one answer on every backend, within 1% of the best L-BFGS-B optimum
PI = 3.14159  # (-5, -5, -PI): the CLI-vs-dashboard case; (-5, 5, 3): the nominal start's worse optimum
LARGE_OFFSETS = [(-5.0, -5.0, -PI), (-5.0, 5.0, 3.0), (5.0, -5.0, PI), (5.0, 5.0, -3.0), (0.3, -5.0, 2.0),
                 (5.0, 0.0, PI), (-5.0, 3.0, -2.0), (0.0, 5.0, 1.5)]  # fmt: skip
GRID = [(model, dt, offset) for model in ("unicycle3", "diffdrive7") for dt in (0.1, 0.05) for offset in LARGE_OFFSETS]


def starts_of(result) -> dict:
    """iLQR's start outcomes by start name."""
    return {s.start: s for s in result.stats.ilqr.starts}


def offset_scenario(model: str, dt: float, offset: tuple[float, float, float]):
    dx, dy, dtheta = offset
    return scenario(
        model=model, dt=dt, **{"initial_offset.dx": dx, "initial_offset.dy": dy, "initial_offset.dtheta": dtheta}
    )


@pytest.mark.parametrize(("model", "dt", "offset"), GRID)
def test_every_backend_gives_the_same_answer_within_1_percent_of_lbfgs(model, dt, offset):
    sc = offset_scenario(model, dt, offset)
    problem, options = sc.problem, ilqr_options(sc.config)
    results = {b: ilqr(problem, options=replace(options, backend=b)) for b in BACKENDS}
    statuses = {r.status for r in results.values()}
    assert len(statuses) == 1 and statuses.pop().converged, {b: r.status for b, r in results.items()}
    costs = np.array([r.cost for r in results.values()])
    assert costs.max() - costs.min() <= 1e-6 * costs.min(), costs
    assert len({r.stats.ilqr.init for r in results.values()}) == 1
    best_lbfgs = min(lbfgs(problem, U) for _, U in initial_guesses(problem, "best"))
    assert costs.max() <= 1.01 * best_lbfgs, (costs.max(), best_lbfgs)
    # init best keeps the lowest final cost of its runs on the whole horizon
    starts = results["numpy"].stats.ilqr.starts
    assert results["numpy"].cost == pytest.approx(min(s.cost for s in starts if s.knots == problem.N))


def test_the_careful_start_reaches_the_lbfgs_optimum_where_the_nominal_newton_step_is_cut():
    sc = offset_scenario("unicycle3", 0.1, (-5.0, 5.0, 3.0))
    problem, options = sc.problem, ilqr_options(sc.config)
    optimum = lbfgs(problem, np.array(problem.ur))  # 622.58
    nominal = ilqr(problem, options=replace(options, init="nominal"))
    assert nominal.status.converged and nominal.cost > 1.05 * optimum, "the plain start: another optimum (665.26)"
    assert starts_of(nominal)["nominal"].first_step < 1.0  # its full Newton step was cut
    best = ilqr(problem, options=options)
    assert best.stats.ilqr.init == CAREFUL and best.status.converged
    assert best.cost == pytest.approx(optimum, rel=1e-6)
    assert np.abs(cost_gradient(problem, best.plan_controls)).max() <= GRADIENT_SLACK * options.gradient_tolerance
    # scaling the whole cost scales the careful mu: the same iterates, the same optimum
    scaled = replace(problem, Q=10 * problem.Q, R=10 * problem.R, Qf=10 * problem.Qf)
    assert careful_mu(scaled) == pytest.approx(10 * careful_mu(problem))
    assert ilqr(scaled, options=options).cost == pytest.approx(10 * best.cost, rel=1e-6)


TIGHT = ILQROptions(tolerance=0.0, gradient_tolerance=1e-6, max_iterations=3000, ddp=True)


def long_bell(model_name: str, N: int) -> TrackingProblem:
    """benchmarks/compare_solvers.py's tracking problem: the bell at N waypoints (parameter spacing,
    dt 0.1) from the offset (0.3, -0.3, 0.3), the benchmark's weights."""
    sys.path.append(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from compare_solvers import tracking_problem

    return tracking_problem(model_name, N)


def test_the_careful_start_reaches_ipopts_optimum_on_a_long_path_where_every_newton_step_is_full():
    # the bell at 1,000 waypoints (parameter spacing, dt 0.1), offset (0.3, -0.3, 0.3): the plain nominal start
    # takes every step in full and ends at 8.4795, IPOPT (and L-BFGS-B) from the same start at 7.5839
    problem, options = long_bell("unicycle3", 1000), TIGHT
    plain = ilqr(problem, options=replace(options, init="nominal"))
    assert starts_of(plain)["nominal"].first_step == 1.0 and plain.status.converged
    best = ilqr(problem, options=options)
    assert best.status.converged and best.stats.ilqr.init == CAREFUL
    assert best.cost < 0.95 * plain.cost
    assert best.cost <= 1.001 * lbfgs(problem, np.array(problem.ur))


@pytest.mark.parametrize(("model", "N"), [("unicycle3", 1000), ("diffdrive7", 2000)])
def test_init_best_chooses_the_basin_on_the_transient_window(model, N):
    # the two starts end in different optima here (u3: the LQR start 12% above; d7: the careful one 11% above),
    # and the optima differ only in the first knots: best solves both on a window of them, then the whole
    # horizon from the better one continued by the LQR closed loop
    problem = long_bell(model, N)
    best = ilqr(problem, options=TIGHT)
    window, whole = best.stats.ilqr.starts[:2], best.stats.ilqr.starts[2:]
    assert {s.start for s in window} == {"lqr", CAREFUL} and window[0].knots == window[1].knots < N // 2
    assert len(whole) == 1 and whole[0].knots == N and whole[0].start == best.stats.ilqr.init
    assert whole[0].start == min(window, key=lambda s: s.cost).start
    assert best.status.converged and whole[0].iterations <= 5
    # the same answer as both starts run on the whole horizon, each to its own optimum
    from_lqr = ilqr(problem, options=replace(TIGHT, init="lqr"))
    careful = ilqr(problem, options=replace(TIGHT, init="nominal", mu_init=careful_mu(problem)))
    assert max(from_lqr.cost, careful.cost) > 1.1 * min(from_lqr.cost, careful.cost)
    assert best.cost <= min(from_lqr.cost, careful.cost) * (1 + 1e-9)
    assert np.abs(cost_gradient(problem, best.plan_controls)).max() <= TIGHT.gradient_tolerance


def test_a_window_run_cut_by_max_iterations_is_said_in_the_reason():
    problem = long_bell("unicycle3", 1000)
    result = ilqr(problem, options=replace(TIGHT, max_iterations=3))
    window = [s for s in result.stats.ilqr.starts if s.knots < problem.N]
    assert len(window) == 2 and all(s.status == Status.MAX_ITERATIONS for s in window)
    assert result.reason.endswith("on the transient window the lqr and nominal (careful) starts reached max_iterations")
    assert result.stats.ilqr.all_iterations == 3 + 3 + result.iterations


def test_a_cancel_in_the_transient_window_gives_a_plan_for_the_whole_horizon():
    problem = long_bell("unicycle3", 1000)
    result = ilqr(problem, options=TIGHT, callback=lambda info: Signal.STOP if info.iteration == 2 else None)
    assert result.status == Status.STOPPED
    window, whole = result.stats.ilqr.starts  # the cancelled run, and its plan continued (evaluated, no iteration)
    assert window.status == Status.STOPPED and window.knots < 1000 and window.iterations == 2
    assert whole.knots == 1000 and whole.iterations == 0 and whole.cost == pytest.approx(result.cost, rel=1e-12)
    assert result.stats.ilqr.all_iterations == 2
    assert f"on the transient window (knots 0-{window.knots - 1}; iterations: lqr start 2)" in result.reason
    assert result.plan_states.shape == (1000, 3) and result.plan_controls.shape == (999, 2)
    assert np.allclose(result.plan_states, rollout(problem, result.plan_controls), atol=1e-9)


def test_init_best_runs_the_lqr_and_the_careful_nominal_start():
    sc = scenario()
    result = ilqr(sc.problem, options=ilqr_options(sc.config))
    assert set(starts_of(result)) == {"lqr", CAREFUL}
    plain = ilqr(sc.problem, options=replace(ilqr_options(sc.config), init="nominal"))
    assert result.cost == pytest.approx(plain.cost, rel=1e-9)  # the default case: one optimum


def test_a_cancelled_start_runs_no_further_start():
    sc = scenario()
    seen = []

    def cancel_in_the_first_start(info):
        seen.append(info.iteration)
        return Signal.STOP if info.iteration == 1 else None

    result = ilqr(sc.problem, options=ilqr_options(sc.config), callback=cancel_in_the_first_start)
    assert result.status == Status.STOPPED and seen == [1]
    starts = result.stats.ilqr.starts  # the cancelled run on the window, then its plan evaluated on the whole horizon
    assert [s.iterations for s in starts] == [1, 0] and starts[0].status == Status.STOPPED
    assert starts[-1].knots == sc.problem.N and starts[-1].cost == pytest.approx(result.cost, rel=1e-12)


def test_init_best_keeps_the_lower_final_cost_not_the_lower_start():
    sc = scenario(model="unicycle3", **{"initial_offset.dx": 3, "initial_offset.dy": -3, "initial_offset.dtheta": -3})
    problem, options = sc.problem, ilqr_options(sc.config)
    lqr_start = dict(initial_guesses(problem, "lqr"))["lqr"]
    assert problem.cost(rollout(problem, lqr_start), lqr_start) < problem.cost(rollout(problem, problem.ur), problem.ur)
    from_lqr = ilqr(problem, options=replace(options, init="lqr"))
    from_nominal = ilqr(problem, options=replace(options, init="nominal"))
    best = ilqr(problem, options=options)
    assert from_nominal.cost < 0.9 * from_lqr.cost, "the cheaper start ends in the worse optimum"
    assert best.cost <= from_nominal.cost * (1 + 1e-9)
    assert set(starts_of(best)) == {"lqr", CAREFUL}
    whole = [s.cost for s in best.stats.ilqr.starts if s.knots == problem.N]
    assert best.cost == pytest.approx(min(whole), rel=1e-6)
    assert best.cost <= 1.01 * lbfgs(problem, np.array(problem.ur))


# item 6: the status says which test stopped it; a loose tolerance does not make a large gradient converged
def test_a_loose_cost_tolerance_is_not_converged_with_a_large_gradient():
    sc = scenario(
        model="unicycle3",
        **{"initial_offset.dx": 5, "initial_offset.dy": -5, "initial_offset.dtheta": 3.14159, "ilqr.tolerance": 0.1},
    )
    problem = sc.problem
    result = ilqr(problem, options=ilqr_options(sc.config))
    gradient = np.abs(cost_gradient(problem, result.plan_controls)).max()  # independently of the solver
    assert result.status in (Status.CONVERGED_COST_CHANGE, Status.CONVERGED_GRADIENT)
    assert gradient <= GRADIENT_SLACK * sc.config["ilqr.gradient_tolerance"]
    assert result.cost == pytest.approx(lbfgs(problem, np.array(problem.ur)), rel=1e-6)
    tight = ilqr(problem, options=replace(ilqr_options(sc.config), tolerance=1e-15, gradient_tolerance=1e-7))
    assert tight.status == Status.CONVERGED_GRADIENT and tight.reason.startswith("gradient")
    assert json.loads(json.dumps({"s": tight.status})) == {"s": "converged_gradient"}


def test_the_iteration_limit_is_reported_as_such():
    sc = scenario(model="unicycle3", **{"initial_offset.dy": -5, "ilqr.max_iterations": 3})
    result = ilqr(sc.problem, options=ilqr_options(sc.config))
    assert result.status == Status.MAX_ITERATIONS and not result.status.converged


# item 7: MPC reports its windows
def test_mpc_reports_windows_cut_by_the_iteration_limit_and_refuses_blind_horizons():
    sc = scenario(**{"path.waypoints": 30, "ilqr.max_iterations": 1, "initial_offset.dy": 0.5})
    result = mpc(sc.problem, 10, ilqr_options(sc.config))
    cut = sum(s == Status.MAX_ITERATIONS for s in result.stats.mpc.window_statuses)
    assert cut > 0 and result.stats.mpc.windows_at_max_iterations == cut
    assert result.status == Status.MAX_ITERATIONS
    relaxed = mpc(sc.problem, 10, replace(ilqr_options(sc.config), max_iterations=100))
    assert relaxed.status.converged and relaxed.stats.mpc.windows_at_max_iterations == 0
    with pytest.raises(ProblemError, match="mpc.horizon"):
        mpc(sc.problem, 1, ilqr_options(sc.config))  # diffdrive7: the pose moves 2 steps after a control
    with pytest.raises(ConfigError, match="mpc.horizon"):
        Config().replace({"mpc.enabled": True, "mpc.horizon": 1})
    assert mpc(scenario(model="unicycle3", **{"path.waypoints": 10}).problem, 1).status.converged


# item 9: metrics that exclude the knots no controller can change
def test_after_start_metrics_leave_out_the_unreachable_knots():
    for model, first in (("unicycle3", 1), ("diffdrive7", 2)):
        sc = scenario(model=model)
        result = solve(sc).ilqr
        X, r = result.states, sc.problem.r
        error = np.sqrt((X[:, 0] - r[:, 0]) ** 2 + (X[:, 1] - r[:, 1]) ** 2)
        assert result.metrics["max_position_error"] == pytest.approx(np.hypot(0.3, 0.3), rel=1e-9)  # knot 0
        assert result.metrics["max_position_error_after_start"] == pytest.approx(error[first:].max(), rel=1e-12)
        assert result.metrics["rms_position_error_after_start"] == pytest.approx(
            np.sqrt(np.mean(error[first:] ** 2)), rel=1e-12
        )
    lqr, il = solve(scenario()).lqr, solve(scenario()).ilqr
    assert lqr.metrics["max_position_error"] == il.metrics["max_position_error"]
    assert lqr.metrics["max_position_error_after_start"] != il.metrics["max_position_error_after_start"]


# item 10: +-pi heading offsets are one pose
def test_plus_and_minus_pi_heading_offsets_are_one_problem():
    plus, minus = (scenario(**{"initial_offset.dtheta": s * np.pi}) for s in (1.0, -1.0))
    np.testing.assert_array_equal(plus.problem.x0, minus.problem.x0)
    a, b = solve(plus), solve(minus)
    assert a.ilqr.cost == b.ilqr.cost and a.lqr.cost == b.lqr.cost
    assert plus.problem.x0[2] - plus.problem.r[0, 2] == pytest.approx(-np.pi)


# item 11: a diverged LQR closed loop says so
def test_a_chaotic_lqr_closed_loop_is_reported_as_diverged():
    sc = scenario(
        **{"path.waypoints": 199, "initial_offset.dx": -5, "initial_offset.dy": -5, "initial_offset.dtheta": 3}
    )
    lqr = solve(sc).lqr
    assert lqr.status == Status.DIVERGED and lqr.stats.lqr.sensitivity > DIVERGED_SENSITIVITY
    # independently: a 1e-12 m change of x0 moves the trajectory by far more than 1e-12
    problem = sc.problem
    moved = per_waypoint_lqr(problem.with_x0(problem.x0 + np.r_[1e-12, np.zeros(problem.model.n - 1)]))
    assert np.abs(moved.states - lqr.states).max() > 1e-12 * np.sqrt(DIVERGED_SENSITIVITY)
    calm = solve(scenario()).lqr
    assert calm.status == Status.OK and calm.stats.lqr.sensitivity < 1e3
    problem = scenario().problem
    nudged = per_waypoint_lqr(problem.with_x0(problem.x0 + np.r_[1e-9, np.zeros(problem.model.n - 1)]))
    assert np.abs(nudged.states - calm.states).max() <= 1.01e-9 * calm.stats.lqr.sensitivity


# a closed loop that runs away on the plant says so, whatever the solve's status (new-user trial, 2026-12-15)
def test_a_closed_loop_that_runs_away_on_the_plant_is_reported_and_never_better(capsys):
    sets = {"plant.delay_steps": 3, "cost.Q.x": 1000, "cost.Q.y": 1000}  # 0.3 s of delay against stiff gains
    solution = solve(scenario(**sets))
    for result in (solution.lqr, solution.ilqr):
        assert result.closed_loop == Status.DIVERGED and "ran" in result.closed_loop_reason
        # independently of the verdict: farther from the path than the path is large
        error = np.hypot(*(result.states[:, :2] - solution.scenario.problem.r[:, :2]).T)
        size = np.hypot(*np.ptp(solution.scenario.problem.r[:, :2], axis=0))
        assert error.max() > size
    assert solution.ilqr.status.converged  # the solve itself converged: only the closed loop ran away
    rows = {row[0]: row for row in comparison_rows(solution)}
    assert rows["closed loop"][1:3] == ("diverged", "diverged")
    assert all(row[-1] == "" for label, row in rows.items() if label not in ("status", "closed loop"))
    args = ["solve", *itertools.chain.from_iterable(("--set", f"{k}={v}") for k, v in sets.items())]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "LQR: closed loop diverged: the robot ran" in printed and "e+" in printed  # 4 digits, not 30
    calm = solve(scenario())
    assert calm.lqr.closed_loop == calm.ilqr.closed_loop == Status.OK and "closed loop" not in calm.results()["ilqr"]


def test_monte_carlo_counts_the_runs_that_ran_away(capsys):
    runaway = ["--set", "plant.delay_steps=3", "--set", "cost.Q.x=1000", "--set", "cost.Q.y=1000"]
    noisy = ["--set", "plant.sensor_noise.x=0.01", "--runs", "4", "--jobs", "1", "--quiet"]
    assert main(["compare", *runaway, *noisy]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    share = next(r for r in rows if r[:3] == ["ran", "away", "from"])
    assert share[share.index("mean") + 1 :] == ["1.000", "1.000"]  # LQR, iLQR: every run; no "better" (empty)
    cost = next(r for r in rows if r[:3] == ["cost", "J", "mean"])
    assert len(cost) == 5, "no controller is better when every run of each ran away"
    assert main(["compare", *noisy]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()]
    share = next(r for r in rows if r[:3] == ["ran", "away", "from"])
    assert share[share.index("mean") + 1 :] == ["0.000", "0.000", "≈"]


def test_the_table_of_a_noisy_plant_says_it_is_one_draw(capsys):
    assert main(["solve", "--set", "plant.sensor_noise.x=0.03", "--set", "plant.seed=7"]) == 0
    assert "one closed loop per controller on the noisy plant (seed 7)" in capsys.readouterr().out
    assert main(["solve"]) == 0
    assert "noisy plant" not in capsys.readouterr().out


def test_closed_loop_escape_names_what_ran_away():
    problem = scenario().problem
    X, U = problem.r.copy(), problem.ur.copy()
    assert closed_loop_escape(problem, X, U) is None
    U[5, 1] = 2000.0 * max(1.0, np.abs(problem.ur[:, 1]).max())
    assert "control omega reached" in closed_loop_escape(problem, X, U)
    X[7, 0] = np.nan
    assert closed_loop_escape(problem, X, problem.ur) == "the closed loop is not finite"


# item 12: the small ones
def test_json_into_a_missing_folder_is_exit_2_and_files_follow_the_umask(tmp_path, capsys):
    assert main(["solve", "--quiet", "--json", str(tmp_path / "missing" / "out.json")]) == 2
    assert "--json" in capsys.readouterr().err
    out = tmp_path / "out.json"
    argv = ["solve", "--quiet", "--json", str(out), "--set", "path.waypoints=20"]
    code = f"import os, sys; os.umask(0o022); from app.cli import main; sys.exit(main({argv!r}))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=os.getcwd())
    assert proc.returncode == 0, proc.stderr
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    assert json.loads(out.read_text())["controllers"]["ilqr"]["status"].startswith("converged")


@pytest.mark.parametrize(
    ("text", "value"),
    list(itertools.product(["true", "yes", "on", "1", "True", "ON"], [True]))
    + list(itertools.product(["false", "no", "off", "0", "False"], [False])),
)
def test_one_rule_for_booleans(text, value):
    from app.cli import parse_assignments

    for key in ("plant.limits.enabled", "ilqr.ddp", "mpc.enabled"):
        assert Config().replace(parse_assignments([f"{key}={text}"]))[key] is value
    with pytest.raises(ConfigError, match="ilqr.ddp"):
        Config().replace({"ilqr.ddp": 2})


def test_config_list_prints_yaml_and_whole_number_ranges(capsys):
    assert main(["config", "--list"]) == 0
    out = capsys.readouterr().out
    rows = out.splitlines()  # each setting: its key and help, then its range and default indented under the help
    lines = {key.split()[0]: f"{key} {facts}" for key, facts in zip(rows[::2], rows[1::2], strict=True)}
    assert all(facts.startswith(" " * 29) and not facts[29].isspace() for facts in rows[1::2])
    assert "default null" in lines["path.file"] and "default false" in lines["plant.limits.enabled"]
    assert "[0, 2147483647]" in lines["plant.seed"]
    assert "None" not in out and "False" not in out and "e+09" not in out
    # trial: --set was ignored silently; the listing now says the value it sets
    assert main(["config", "--list", "--set", "cost.Q.x=20"]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert listed[listed.index(next(r for r in listed if r.startswith("cost.Q.x "))) + 1].endswith(
        "[0, 10000]; default 10.0; here 20.0"
    )
    with pytest.raises(SystemExit) as version:
        main(["--version"])
    assert version.value.code == 0 and capsys.readouterr().out.startswith("tracktune ")


def test_the_better_column_names_no_winner_between_values_that_print_equal():
    solution = solve(scenario())
    rows = {row[0]: row for row in comparison_rows(solution)}
    values = solution.results()
    for label, *cells, better in rows.values():
        if better in ("", "≈"):
            continue
        key = next(k for k in TABLE_KEYS if metric(k).title == label)
        named = better.split(", ")
        by_label = {"LQR": values["lqr"][key], "iLQR": values["ilqr"][key]}
        lowest = min(by_label.values())
        # the named ones are within 1% of the lowest, every other is more than 1% above it (the dashboard's rule)
        assert all(by_label[n] - lowest <= 0.01 * abs(lowest) for n in named)
        assert all(v - lowest > 0.01 * abs(v) for n, v in by_label.items() if n not in named), (label, cells)
    # knot 0's error prints the same for both: no winner
    assert rows["max position error [m]"][-1] == "≈"
    assert rows["status"][1:] == ("ok", "converged_gradient", "")
