"""Solvers against independent results: the CasADi + IPOPT optima and LQR costs of the
reference problems, scipy's DARE, finite differences, and the problem's own equations."""

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers import (
    ILQROptions,
    LQRUndefinedError,
    ProblemError,
    Signal,
    TrackingProblem,
    backward_pass,
    cost_gradient,
    get_model,
    ilqr,
    linearize,
    per_waypoint_lqr,
    rollout,
    tvlqr,
)
from solvers.dare import dare_reduced

TIGHT = {
    False: ILQROptions(tolerance=0.0, gradient_tolerance=1e-7, max_iterations=2000, init="nominal"),
    True: ILQROptions(tolerance=0.0, gradient_tolerance=1e-10, max_iterations=500, init="nominal", ddp=True),
}
GRADIENT_BOUND = {False: 1e-5, True: 1e-8}


def assert_closed_loop_consistent(problem, result):
    """States follow the model under the applied controls, and the controls follow the law."""
    X, U = result.states, result.controls
    np.testing.assert_array_equal(X[0], problem.x0)
    np.testing.assert_allclose(X[1:], problem.step(X[:-1], U), rtol=0, atol=1e-12)
    law = result.plan_controls + np.einsum("kij,kj->ki", result.gains, X[:-1] - result.plan_states[:-1])
    np.testing.assert_allclose(U, law, rtol=0, atol=1e-12)
    assert result.cost == pytest.approx(float(problem.cost(X, U)), rel=1e-14)


def assert_gains_match_scipy_dare(problem, gains, every, rtol=1e-10):
    """Per-waypoint LQR gains `(N-1, m, n)` (and the batched DARE) against scipy's DARE at every `every`-th knot."""
    A, B = linearize(problem, problem.r, problem.ur)
    S_batch, converged = dare_reduced(A, B, problem.Q, problem.R)
    assert converged.all()
    for k in range(0, problem.N - 1, every):
        S = scipy.linalg.solve_discrete_are(A[k], B[k], problem.Q, problem.R)
        K = np.linalg.solve(problem.R + B[k].T @ S @ B[k], B[k].T @ S @ A[k])
        np.testing.assert_allclose(gains[k], -K, rtol=rtol, atol=1e-12)
        np.testing.assert_allclose(S_batch[k], S, rtol=rtol, atol=1e-12)


def test_reference_is_dynamically_consistent(reference):
    problem, data = reference
    X = rollout(problem, problem.ur, x0=problem.r[0])
    assert np.abs(X - problem.r).max() < 1e-12


@pytest.mark.parametrize("backend", ["numpy", "auto", "parallel"])
@pytest.mark.parametrize("ddp", [False, True], ids=["ilqr", "ddp"])
def test_ilqr_reaches_the_ipopt_optimum_from_the_nominal_start(reference, ddp, backend):
    problem, data = reference
    result = ilqr(problem, options=replace(TIGHT[ddp], backend=backend))
    J_star = data["optimum"]["J"]
    assert result.status.converged, result.reason
    assert abs(result.cost - J_star) <= 1e-8 * J_star
    gradient = cost_gradient(problem, result.plan_controls)
    assert np.abs(gradient).max() < GRADIENT_BOUND[ddp]
    np.testing.assert_allclose(result.plan_controls, data["optimum"]["controls"], atol=1e-4)
    history = np.array(result.cost_history)
    assert np.all(np.diff(history) <= 0.0)
    assert history[0] == pytest.approx(data["initial_guess"]["J"], rel=1e-12)
    assert_closed_loop_consistent(problem, result)
    # on the model the closed loop of the optimal plan is the plan itself
    np.testing.assert_allclose(result.states, result.plan_states, atol=1e-12)


def test_per_waypoint_lqr_matches_scipy_dare_and_reference_cost(reference):
    problem, data = reference
    result = per_waypoint_lqr(problem)
    assert_gains_match_scipy_dare(problem, result.gains, every=7)
    assert list(result.stats.lqr.undefined_knots) == data["lqr"]["undefined_knots"] == []
    assert result.cost == pytest.approx(data["lqr"]["cost"], rel=1e-10)
    np.testing.assert_array_equal(result.plan_states, problem.r)
    assert_closed_loop_consistent(problem, result)


@pytest.mark.parametrize("model", ["unicycle3", "diffdrive7"])
def test_a_barely_weighted_state_gives_scipys_gains_at_every_knot(model):
    """Q.y = 1e-8: a closed-loop mode near the unit circle, where the batched doubling takes ~20
    steps before its steps shrink quadratically; a knot is taken from it only with a small DARE
    residual (else scipy's DARE), so every gain is scipy's."""
    from app.config import Config
    from app.session import build_scenario
    from solvers.dare import DARE_RESIDUAL, dare_batch, dare_residual

    problem = build_scenario(Config({"model": model, "cost.Q.y": 1e-8})).problem
    A, B = linearize(problem, problem.r, problem.ur)
    S, converged = dare_batch(A, B, problem.Q, problem.R)
    assert converged.any() and np.all(dare_residual(A, B, problem.Q, problem.R, S)[converged] <= DARE_RESIDUAL)
    gains = per_waypoint_lqr(problem).gains
    for k in range(problem.N - 1):
        P = scipy.linalg.solve_discrete_are(A[k], B[k], problem.Q, problem.R)
        K = np.linalg.solve(problem.R + B[k].T @ P @ B[k], B[k].T @ P @ A[k])
        np.testing.assert_allclose(gains[k], -K, rtol=1e-9, atol=1e-10 * np.abs(K).max())


def test_tvlqr_gains_solve_the_finite_horizon_riccati_recursion(reference):
    problem, _ = reference
    result = tvlqr(problem)
    A, B = linearize(problem, problem.r, problem.ur)
    P = problem.Qf
    for k in range(problem.N - 2, -1, -1):  # textbook recursion, independent of backward_pass
        K = np.linalg.solve(problem.R + B[k].T @ P @ B[k], B[k].T @ P @ A[k])
        P = problem.Q + A[k].T @ P @ A[k] - A[k].T @ P @ B[k] @ K
        np.testing.assert_allclose(result.gains[k], -K, rtol=1e-9, atol=1e-10)
    assert_closed_loop_consistent(problem, result)


def test_default_start_reaches_a_local_optimum_no_worse_than_lqr(reference):
    problem, data = reference
    lqr = per_waypoint_lqr(problem)
    result = ilqr(problem, options=ILQROptions(tolerance=0.0, gradient_tolerance=1e-7, max_iterations=2000), lqr=lqr)
    assert result.status.converged
    assert result.cost <= lqr.cost
    assert np.abs(cost_gradient(problem, result.plan_controls)).max() < 1e-5
    known = [m["J"] for m in data["local_minima"]["minima"]]
    assert min(abs(result.cost - J) / J for J in known) < 1e-8, "ends on one of the known local minima"
    assert_closed_loop_consistent(problem, result)


def test_adjoint_gradient_matches_finite_differences_and_backward_pass():
    problem = _small_problem(np.random.default_rng(3), "diffdrive7", N=12)
    U = problem.ur + 0.1 * np.random.default_rng(4).normal(size=problem.ur.shape)
    gradient = cost_gradient(problem, U)
    h = 1e-6
    fd = np.empty_like(U)
    for idx in np.ndindex(U.shape):
        Up, Um = U.copy(), U.copy()
        Up[idx] += h
        Um[idx] -= h
        fd[idx] = (problem.cost(rollout(problem, Up), Up) - problem.cost(rollout(problem, Um), Um)) / (2 * h)
    np.testing.assert_allclose(gradient, fd, rtol=1e-6, atol=1e-7)
    X = rollout(problem, U)
    bp = backward_pass(problem, X, U, *linearize(problem, X, U))
    np.testing.assert_allclose(bp.gradient, gradient, rtol=1e-12, atol=1e-13)


def test_cost_change_is_exact_difference():
    problem = _small_problem(np.random.default_rng(5), "unicycle3", N=20)
    U = problem.ur.copy()
    X = rollout(problem, U)
    U2 = U + 1e-3
    X2 = rollout(problem, U2)
    assert problem.cost_change(X, U, X2, U2) == pytest.approx(problem.cost(X2, U2) - problem.cost(X, U), rel=1e-9)


def test_callback_stop_ends_with_best_iterate():
    problem, _ = _reference_unicycle()
    seen = []

    def callback(info):
        seen.append(info.cost)
        return Signal.STOP if info.iteration == 2 else None

    result = ilqr(problem, options=ILQROptions(init="nominal"), callback=callback)
    assert result.status == "stopped" and result.iterations == 2
    assert result.cost_history[-1] == pytest.approx(seen[-1]) and result.cost == pytest.approx(
        min(result.cost_history), rel=1e-12
    )


def test_the_callback_gets_each_iterate_with_its_own_cost_and_gradient():
    problem, _ = _reference_unicycle()
    seen = []
    ilqr(problem, options=ILQROptions(init="nominal", ddp=True), callback=lambda info: seen.append(info) and None)
    assert len(seen) >= 3
    for info in seen:
        X = rollout(problem, info.U)
        assert info.cost == pytest.approx(problem.cost(X, info.U), rel=1e-9)
        gradient = np.abs(cost_gradient(problem, info.U)).max()
        assert info.gradient_norm == pytest.approx(gradient, rel=1e-6, abs=1e-8)  # abs: round-off near the optimum


def test_warm_start_from_the_optimum_needs_no_iterations():
    problem, data = _reference_unicycle()
    first = ilqr(problem, options=TIGHT[True])
    again = ilqr(problem, U_init=first.plan_controls, options=ILQROptions(gradient_tolerance=1e-6))
    assert again.stats.ilqr.init == "given" and again.iterations == 0
    assert again.cost == pytest.approx(first.cost, rel=1e-11)  # the same controls rolled out by the loop and by Newton


def test_ddp_takes_gauss_newton_steps_where_its_hessian_is_indefinite():
    # crocoddyl's regulation problem from rest: DDP's early second-order models are poor
    problem = TrackingProblem(
        get_model("unicycle3"),
        0.1,
        np.zeros((101, 3)),
        np.zeros((100, 2)),
        100 * np.eye(3),
        np.eye(2),
        100 * np.eye(3),
        np.array([-1.0, -1.0, 1.0]),
    )
    options = replace(TIGHT[True], backend="numpy")
    retried = ilqr(problem, options=options)
    plain = ilqr(problem, options=replace(options, gauss_newton_retry=False))
    assert retried.stats.ilqr.gauss_newton_steps >= 1 and plain.stats.ilqr.gauss_newton_retries == 0
    assert retried.status.converged and plain.status.converged
    assert retried.cost == pytest.approx(plain.cost, rel=1e-12)
    assert np.all(np.diff(retried.cost_history) <= 0.0)


def test_unknown_line_search_is_refused():
    with pytest.raises(ValueError, match="ilqr.line_search"):
        ILQROptions(line_search="exact")


def test_max_iterations_status():
    problem, _ = _reference_unicycle()
    result = ilqr(problem, options=ILQROptions(tolerance=0, gradient_tolerance=0, max_iterations=3, init="nominal"))
    assert result.status == "max_iterations" and result.iterations == 3 and len(result.cost_history) <= 4


def test_failed_status_when_regularization_runs_out():
    # Full steps only, far from the reference: every full step leaves its linear prediction (the trust region
    # rejects it), mu rises past a low mu_max, and the schedule must end in "failed".
    problem, _ = _reference_unicycle()
    far = problem.with_x0(problem.x0 + np.array([-5.0, 5.0, 3.0]))
    options = ILQROptions(tolerance=0, gradient_tolerance=0, init="nominal", step_sizes=(1.0,), mu_max=1e-3)
    result = ilqr(far, options=options)
    assert result.status == "failed" and "mu_max=0.001" in result.reason
    assert result.stats.ilqr.starts[0].first_step == 0.0  # no step was taken
    assert np.isfinite(result.cost) and result.cost == pytest.approx(result.cost_history[-1], rel=1e-12)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"step_sizes": (0.25, 0.5, 1.0)}, "step_sizes"),  # smallest first: backtracking would take the smallest
        ({"step_sizes": ()}, "step_sizes"),
        ({"step_sizes": (2.0, 1.0)}, "step_sizes"),
        ({"armijo": 2.0}, "armijo"),
        ({"armijo": 0.0}, "armijo"),
        ({"max_iterations": -1}, "max_iterations"),
        ({"max_iterations": 2.5}, "max_iterations"),
        ({"tolerance": -1e-6}, "tolerance"),
        ({"gradient_tolerance": float("nan")}, "gradient_tolerance"),
        ({"mu_factor": 1.0}, "mu_factor"),
        ({"mu_min": 0.0}, "mu_min"),
        ({"mu_init": 1e11}, "mu_init"),  # above mu_max: the first accepted step would end in "failed"
    ],
)
def test_options_out_of_range_name_the_field(change, field):
    with pytest.raises(ValueError, match=rf"^ilqr\.{field}: expected "):
        ILQROptions(**change)


def test_stop_in_the_reference_uses_documented_fallback():
    """A repeated waypoint: zero reference speed, the lateral direction is uncontrollable there."""
    model = get_model("unicycle3")
    dt, N = 0.1, 30
    xs = np.concatenate([np.linspace(0, 1.5, 15), [1.5, 1.5], np.linspace(1.6, 3.0, 13)])
    r = np.column_stack([xs, np.zeros(N), np.zeros(N)])
    ur = np.column_stack([np.diff(xs) / dt, np.zeros(N - 1)])
    problem = TrackingProblem(
        model, dt, r, ur, np.diag([10, 10, 1.0]), np.diag([0.1, 0.1]), np.diag([100, 100, 10.0]), r[0] + [0, 0.1, 0]
    )
    result = per_waypoint_lqr(problem)
    facts = result.stats.lqr
    assert facts.undefined_knots == (14, 15)
    assert facts.fallback == "hold_previous_gain"
    assert "spectral radius" in facts.undefined_reasons[14] or "DARE" in facts.undefined_reasons[14]
    np.testing.assert_array_equal(result.gains[14], result.gains[13])
    np.testing.assert_array_equal(result.gains[15], result.gains[13])
    assert np.all(np.isfinite(result.states)) and result.metrics["final_position_error"] < 0.05
    assert_closed_loop_consistent(problem, result)


def test_zero_position_weight_makes_per_waypoint_lqr_a_clear_error():
    problem, _ = _reference_unicycle()
    blind = TrackingProblem(
        problem.model, problem.dt, problem.r, problem.ur, np.diag([0, 0, 1.0]), problem.R, problem.Qf, problem.x0
    )
    with pytest.raises(LQRUndefinedError, match="undefined at every knot") as info:
        per_waypoint_lqr(blind)
    assert info.value.field == "Q"
    # TVLQR and iLQR remain defined (the terminal weight still sees x and y)
    assert np.isfinite(tvlqr(blind).cost)
    assert ilqr(blind, options=ILQROptions(init="best")).status.converged


@pytest.mark.parametrize(
    "field, change, message",
    [
        ("r", {"r": "nan"}, "NaN"),
        ("ur", {"ur": "shape"}, "shape"),
        ("Q", {"Q": "shape"}, "shape"),
        ("R", {"R": "singular"}, "positive definite"),
        ("Qf", {"Qf": "asym"}, "symmetric"),
        ("x0", {"x0": "nan"}, "NaN"),
        ("dt", {"dt": "neg"}, "positive"),
    ],
)
def test_bad_inputs_name_the_argument(field, change, message):
    problem, _ = _reference_unicycle()
    args = dict(
        model=problem.model,
        dt=problem.dt,
        r=problem.r,
        ur=problem.ur,
        Q=problem.Q,
        R=problem.R,
        Qf=problem.Qf,
        x0=problem.x0,
    )
    kind = change[field]
    value = np.array(args[field], dtype=float) if field != "dt" else args[field]
    if kind == "nan":
        value = value.copy()
        value.flat[0] = np.nan
    elif kind == "shape":
        value = value[:-1]
    elif kind == "singular":
        value = np.diag([0.1, 0.0])
    elif kind == "asym":
        value = value.copy()
        value[0, 1] = 1.0
    elif kind == "neg":
        value = -0.1
    args[field] = value
    with pytest.raises(ProblemError, match=message) as info:
        TrackingProblem(**args)
    assert info.value.field == field and str(info.value).startswith(f"{field}:")


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    name=st.sampled_from(["unicycle3", "diffdrive7"]),
    N=st.integers(3, 40),
    ddp=st.booleans(),
    backend=st.sampled_from(["auto", "parallel"]),
)
def test_ilqr_never_increases_the_cost_and_beats_its_start(seed, name, N, ddp, backend):
    problem = _small_problem(np.random.default_rng(seed), name, N)
    result = ilqr(problem, options=ILQROptions(ddp=ddp, max_iterations=50, backend=backend))
    assert result.status.converged or result.status == "max_iterations"
    assert np.all(np.diff(result.cost_history) <= 0.0)
    assert result.cost <= result.cost_history[0] * (1 + 1e-12)
    assert np.all(np.isfinite(result.states))
    assert result.cost <= per_waypoint_lqr(problem).cost * (
        1 + 1e-12
    )  # the default start is the better of LQR and nominal
    assert_closed_loop_consistent(problem, result)


def _reference_unicycle():
    from conftest import load_reference

    return load_reference("bell_unicycle3_N100")


def _small_problem(rng, name, N):
    """A random smooth path, its forward-difference reference, random weights and offset."""
    model = get_model(name)
    dt = 0.1
    speeds = rng.uniform(0.2, 2.0, N - 1)
    headings = np.cumsum(np.concatenate([[rng.uniform(-np.pi, np.pi)], rng.normal(0, 0.2, N - 1)]))
    steps = np.column_stack([np.cos(headings[:-1]), np.sin(headings[:-1])]) * speeds[:, None] * dt
    positions = np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])
    headings[-1] = headings[-2]
    turn_rates = np.diff(headings) / dt
    r, ur = model.lift_reference(positions, headings, speeds, turn_rates)
    q = rng.uniform(0.1, 20, model.n)
    x0 = r[0].copy()
    x0[:3] += rng.normal(0, 0.3, 3)
    return TrackingProblem(model, dt, r, ur, np.diag(q), np.diag(rng.uniform(0.01, 1, model.m)), np.diag(10 * q), x0)


def test_box_qp_matches_brute_force():
    from solvers.riccati import _ASSIGNMENTS, box_qp

    rng = np.random.default_rng(9)
    for _ in range(200):
        M = rng.normal(size=(2, 2))
        H = M @ M.T + 0.1 * np.eye(2)
        g = rng.normal(size=2) * 3
        lower, upper = -rng.uniform(0, 1, 2), rng.uniform(0, 1, 2)
        x, free = box_qp(H, g, lower, upper)
        grid = np.stack(np.meshgrid(np.linspace(lower[0], upper[0], 201), np.linspace(lower[1], upper[1], 201)), -1)
        values = 0.5 * np.einsum("...i,ij,...j->...", grid, H, grid) + grid @ g
        assert 0.5 * x @ H @ x + g @ x <= values.min() + 1e-12
        assert np.all(x >= lower - 1e-12) and np.all(x <= upper + 1e-12)
        np.testing.assert_array_equal(free, (x > lower + 1e-12) & (x < upper - 1e-12))
    assert 2 not in _ASSIGNMENTS, "two controls take the scalar path"


def test_control_limited_ilqr_respects_the_box_and_is_stationary():
    problem, _ = _reference_unicycle()
    limits = (1.3, 0.8)
    results = [
        ilqr(
            problem,
            options=ILQROptions(
                tolerance=0, gradient_tolerance=1e-8, max_iterations=500, ddp=ddp, control_limits=limits
            ),
        )
        for ddp in (False, True)
    ]
    for result in results:
        assert result.status.converged
        assert np.all(np.abs(result.plan_controls) <= np.array(limits) + 1e-12)
        assert np.abs(result.plan_controls[:, 0]).max() == pytest.approx(1.3), "the limit is active"
        g = cost_gradient(problem, result.plan_controls)  # KKT: projected gradient vanishes
        U = result.plan_controls
        assert np.abs(np.clip(U - g, -np.array(limits), np.array(limits)) - U).max() < 1e-6
        assert np.all(np.diff(result.cost_history) <= 0)
    assert results[0].cost == pytest.approx(results[1].cost, rel=1e-9), "iLQR and DDP agree"
    free = ilqr(problem, options=ILQROptions(tolerance=0, gradient_tolerance=1e-8, max_iterations=500))
    assert results[1].cost > free.cost, "the box costs something"


def test_dare_value_gives_only_a_stabilizing_cost_to_go():
    """With a weight of 0 on y (Q semidefinite) the doubling converges to a solution that leaves the lateral
    mode unstabilized (spectral radius 1): `dare_value` must not take it (scipy has none either), as
    `per_waypoint_gains` does not; with the weight back every knot's value is scipy's."""
    import scipy.linalg

    from solvers.lqr import STABLE_RADIUS, dare_value, per_waypoint_gains

    problem, _ = _reference_unicycle()
    A, B = linearize(problem, problem.r, problem.ur)
    blind = np.diag([10.0, 0.0, 1.0])
    _, undefined = per_waypoint_gains(A[:60], B[:60], np.diag([10.0, 1.0, 1.0]), problem.R)
    assert not undefined
    for k in (10, 50):
        S, converged = dare_reduced(A[k : k + 1], B[k : k + 1], blind, problem.R)
        K = np.linalg.solve(problem.R + B[k].T @ S[0] @ B[k], B[k].T @ S[0] @ A[k])
        if converged[0]:  # the case to guard against: a converged doubling that does not stabilize
            assert np.abs(np.linalg.eigvals(A[k] - B[k] @ K)).max() >= STABLE_RADIUS
        assert dare_value(A[k], B[k], blind, problem.R) is None
        value = dare_value(A[k], B[k], problem.Q, problem.R)
        np.testing.assert_allclose(value, scipy.linalg.solve_discrete_are(A[k], B[k], problem.Q, problem.R),
                                   rtol=1e-9, atol=1e-9)  # fmt: skip
