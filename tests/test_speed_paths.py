"""The fast paths added for speed give the answers of the slow ones: MPC's cheap windows
(`TrackingProblem.window`) against windows built and validated from scratch, the scalar
fallback rollout (`scan.closed_loop_steps`) and the line search's rollout (`scan.faithful_rollout`)
against the numpy forward pass, the parallel backend's scalar closed loops on short horizons against
Newton's, the models'
written-out DDP terms (`hessian_terms`) against the contraction of their full second derivatives."""

import numpy as np
import pytest

from solvers import ILQROptions, ilqr, linearize, rollout
from solvers.backends import ParallelBackend, forward_pass, linear_step
from solvers.backends.parallel import PLAIN_LOOP_STEPS
from solvers.models import MODELS, Model
from solvers.mpc import mpc
from solvers.plants import Plant, PlantSpec
from solvers.problem import ProblemError, TrackingProblem
from solvers.riccati import backward_pass
from solvers.scan import closed_loop_scan, closed_loop_steps, faithful_rollout

from conftest import load_reference


def validated_window(problem: TrackingProblem, start: int, end: int, x0: np.ndarray) -> TrackingProblem:
    """The window as MPC built it before: a new, fully validated problem."""
    terminal = problem.Qf if end == problem.N - 1 else problem.Q
    return TrackingProblem(
        problem.model, problem.dt, problem.r[start : end + 1], problem.ur[start:end], problem.Q, problem.R, terminal, x0
    )


@pytest.mark.parametrize("start, end", [(0, 5), (10, 99), (98, 99), (40, 60)])
def test_window_is_the_validated_problem(start, end):
    problem, _ = load_reference("bell_diffdrive7_N100")
    x0 = problem.r[start] + 0.01
    cheap, slow = problem.window(start, end, x0), validated_window(problem, start, end, x0)
    assert cheap.model is slow.model and cheap.dt == slow.dt and cheap.N == end - start + 1
    for name in ("r", "ur", "Q", "R", "Qf", "x0"):
        np.testing.assert_array_equal(getattr(cheap, name), getattr(slow, name))
        assert not getattr(cheap, name).flags.writeable, name
    x0[:] = np.nan  # the window keeps its own copy of the start
    assert np.all(np.isfinite(cheap.x0))


def test_window_refuses_bad_bounds_and_starts():
    problem, _ = load_reference("bell_unicycle3_N100")
    for start, end in ((-1, 5), (5, 5), (0, 100)):
        with pytest.raises(ProblemError, match="window"):
            problem.window(start, end, problem.x0)
    with pytest.raises(ProblemError, match="x0"):
        problem.window(0, 5, np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ProblemError, match="x0"):
        problem.window(0, 5, np.zeros(4))


def receding_horizon(problem: TrackingProblem, horizon: int, options: ILQROptions, plant=None):
    """MPC written out with validated windows: states `(N, n)` and commands `(N-1, m)`."""
    N = problem.N
    step = plant if plant is not None else problem.step
    see = plant.observe if plant is not None else np.asarray
    X, U = np.empty((N, problem.model.n)), np.empty((N - 1, problem.model.m))
    X[0], guess = problem.x0, np.array(problem.ur)
    for k in range(N - 1):
        end = min(k + horizon, N - 1)
        result = ilqr(validated_window(problem, k, end, see(X[k])), U_init=guess[: end - k], options=options)
        U[k] = result.plan_controls[0]
        X[k + 1] = step(X[k], U[k])
        guess = np.concatenate([result.plan_controls[1:], problem.ur[end : min(k + 1 + horizon, N - 1)]])
    return X, U


@pytest.mark.parametrize("name, noisy", [("bell_unicycle3_N100", False), ("bell_diffdrive7_N100", True)])
def test_mpc_with_cheap_windows_is_unchanged(name, noisy):
    problem, _ = load_reference(name)
    options = ILQROptions(max_iterations=30, init="nominal")
    spec = PlantSpec(kind="continuous", process_noise=(0.01, 0.01, 0.005), sensor_noise=(0.01, 0.01, 0.005), seed=3)

    def plant():
        return Plant(problem.model, problem.dt, spec) if noisy else None

    result = mpc(problem, 12, options=options, plant=plant())
    X, U = receding_horizon(problem, 12, options, plant())
    np.testing.assert_allclose(result.states, X, rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.commands if noisy else result.controls, U, rtol=0, atol=1e-12)


def far_step(name: str):
    """A reference problem, a rollout `X, U` far from its optimum, its Jacobians and the
    sequential backward pass there (whose full step Newton cannot roll out from `X`)."""
    problem, _ = load_reference(name)
    U = problem.ur + 0.05 * np.random.default_rng(1).normal(size=problem.ur.shape)
    X = rollout(problem, U)
    A, B = linearize(problem, X, U)
    return problem, X, U, A, B, backward_pass(problem, X, U, A, B)


@pytest.mark.parametrize("name", ["bell_unicycle3_N100", "bell_diffdrive7_N100"])
def test_scalar_fallback_rollout_is_the_forward_pass_and_stops_when_it_leaves_the_bound(name):
    problem, X, U, A, B, bp = far_step(name)
    alpha = 0.5
    Xs, Us, _ = forward_pass(problem, X, U, bp.k, bp.K, np.array([alpha]))
    args = (problem.model, problem.dt, problem.x0, X, U, bp.K, alpha * bp.k)
    states, controls = closed_loop_steps(*args, X, np.inf)
    np.testing.assert_allclose(states, Xs[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(controls, Us[0], rtol=0, atol=1e-12)
    deviation = np.abs(Xs[0] - X).max()
    assert deviation > 1e-3
    assert closed_loop_steps(*args, X, 1.01 * deviation) is not None
    assert closed_loop_steps(*args, X, 0.99 * deviation) is None
    diverging = np.where(np.arange(len(U))[:, None] == 30, np.nan, alpha * bp.k)
    assert closed_loop_steps(*args[:-1], diverging, X, np.inf) is None


@pytest.mark.parametrize("name", sorted(MODELS))
def test_hessian_terms_are_the_contracted_second_derivatives(name):
    model = MODELS[name]
    rng = np.random.default_rng(4)
    X, U, lam = rng.normal(size=(50, model.n)), rng.normal(size=(50, model.m)), rng.normal(size=(50, model.n))
    fast = model.hessian_terms(X, U, 0.1, lam)
    contracted = Model.hessian_terms(model, X, U, 0.1, lam)  # the base class: einsum over `hessians`
    for a, b in zip(fast, contracted, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)
    assert np.abs(contracted[0]).max() > 0.1  # the terms are not all zero


def test_line_search_rollout_falls_back_to_the_plain_loop_and_stops_on_unfaithful_states():
    problem, X, U, A, B, bp = far_step("bell_unicycle3_N100")
    args = (problem.model, problem.dt, problem.x0, X, U, bp.K, bp.k)
    assert closed_loop_scan(*args, guess=X, max_iterations=8) is None  # Newton diverges from X
    Xs, Us, _ = forward_pass(problem, X, U, bp.k, bp.K, np.array([1.0]))
    rolled, plain = faithful_rollout(*args, X, np.inf)
    assert plain
    np.testing.assert_allclose(rolled[0], Xs[0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(rolled[1], Us[0], rtol=0, atol=1e-10)
    deviation = np.abs(Xs[0] - X).max()
    assert faithful_rollout(*args, X, 0.5 * deviation)[0] is None
    rolled, plain = faithful_rollout(*args, X, 1.01 * deviation)
    np.testing.assert_allclose(rolled[0], Xs[0], rtol=0, atol=1e-10)
    # a small step Newton rolls out by itself, the same rollout
    Xs, Us, _ = forward_pass(problem, X, U, bp.k, bp.K, np.array([0.01]))
    predicted = X + 0.01 * linear_step(A, B, bp.k, bp.K)[0]
    rolled, plain = faithful_rollout(*args[:-1], 0.01 * bp.k, predicted, np.inf)
    assert not plain
    np.testing.assert_allclose(rolled[0], Xs[0], rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["bell_unicycle3_N100", "bell_diffdrive7_N100"])
@pytest.mark.parametrize("steps", [1, 12, PLAIN_LOOP_STEPS - 1])
def test_short_closed_loops_of_the_parallel_backend_are_the_newton_ones(name, steps):
    # below PLAIN_LOOP_STEPS the parallel backend rolls closed loops out by the scalar loop: the same
    # states and controls as Newton's (its way on longer horizons), near the optimum and far from it
    full, _ = load_reference(name)
    problem = full.window(0, steps, full.x0)
    U = problem.ur + 0.01 * np.random.default_rng(2).normal(size=problem.ur.shape)
    X = rollout(problem, U)
    A, B = linearize(problem, X, U)
    bp = backward_pass(problem, X, U, A, B)
    backend = ParallelBackend()
    for alpha in (1.0, 0.25, 0.01):
        plan_controls = U + alpha * bp.k
        predicted = X + alpha * linear_step(A, B, bp.k, bp.K)[0]
        newton = closed_loop_scan(
            problem.model, problem.dt, problem.x0, X, plan_controls, bp.K, guess=predicted, tolerance=1e-15
        )
        assert newton is not None
        states, controls = backend.closed_loop(problem, problem.x0, X, plan_controls, bp.K)
        np.testing.assert_allclose(states, newton[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(controls, newton[1], rtol=0, atol=1e-12)
        args = (problem.model, problem.dt, problem.x0, X, U, bp.K, alpha * bp.k, predicted, np.inf)
        plain, (rolled, _) = closed_loop_steps(*args), faithful_rollout(*args)  # Newton's stops at 1e-13
        np.testing.assert_allclose(plain[0], rolled[0], rtol=0, atol=1e-11)
        np.testing.assert_allclose(plain[1], rolled[1], rtol=0, atol=1e-11 * (1.0 + np.abs(bp.K).max()))
    assert np.abs(states - X).max() > 1e-6  # the closed loops are not the plan itself
