"""The parallel-in-time passes (`solvers.scan`, `ParallelBackend`) against the sequential
recursions written out here, the sequential backward pass, the model's own rollouts, and a
finite-difference Newton step."""

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers import ILQROptions, closed_loop, cost_gradient, ilqr, linearize, per_waypoint_gains, rollout
from solvers.backends import BackendChoice, Expansion, NumpyBackend, ParallelBackend
from solvers.riccati import backward_pass
from solvers.scan import affine_scan, closed_loop_scan, costates, log_growth, riccati_scan

from conftest import load_reference
from test_solvers import _small_problem


def sequential_riccati(A, B, lxx, lux, luu, lx, lu, Pf, pf):
    """The textbook backward recursion, one step at a time (the reference for `riccati_scan`):
    `k, K` and the smallest eigenvalue of any `Quu`."""
    T, n, m = B.shape
    P, p = Pf, pf
    k_all, K_all = np.empty((T, m)), np.empty((T, m, n))
    lowest = np.inf
    for t in range(T - 1, -1, -1):
        Quu = luu[t] + B[t].T @ P @ B[t]
        lowest = min(lowest, np.linalg.eigvalsh(Quu).min())
        Qux = lux[t] + B[t].T @ P @ A[t]
        Qu = lu[t] + B[t].T @ p
        K_all[t] = -np.linalg.solve(Quu, Qux)
        k_all[t] = -np.linalg.solve(Quu, Qu)
        P = lxx[t] + A[t].T @ P @ A[t] + Qux.T @ K_all[t]
        P = 0.5 * (P + P.T)
        p = lx[t] + A[t].T @ p + Qux.T @ k_all[t]
    return k_all, K_all, lowest


def random_lq(rng, T, n, m, cross=True):
    A = np.eye(n) + 0.1 * rng.normal(size=(T, n, n))
    B = rng.normal(size=(T, n, m))
    G = rng.normal(size=(T, n + m, n + m))
    H = G @ np.swapaxes(G, 1, 2) + 0.1 * np.eye(n + m)  # positive definite stage Hessians
    lux = H[:, n:, :n] if cross else np.zeros((T, m, n))
    Pf = np.eye(n) * rng.uniform(0.5, 5)
    lx, lu, pf = rng.normal(size=(T, n)), rng.normal(size=(T, m)), rng.normal(size=n)
    return A, B, H[:, :n, :n], lux, H[:, n:, n:], lx, lu, Pf, pf


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), T=st.integers(1, 150), n=st.integers(1, 8))
def test_affine_scan_is_the_recursion(seed, T, n):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(T, n, n)) / np.sqrt(n)
    c, y0 = rng.normal(size=(T, n)), rng.normal(size=n)
    y = [y0]
    for k in range(T):
        y.append(M[k] @ y[-1] + c[k])
    expected = np.array(y)
    scale = np.abs(expected).max() + 1.0
    np.testing.assert_allclose(affine_scan(M, c, y0), expected, rtol=0, atol=1e-12 * scale)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), T=st.integers(1, 400), n=st.integers(1, 8), spread=st.floats(0.01, 3.0))
def test_log_growth_is_the_log_of_the_products(seed, T, n, spread):
    """Against the plain loop: multiply one matrix at a time, renormalize, add up the logarithms."""
    rng = np.random.default_rng(seed)
    M = np.eye(n) + spread * rng.normal(size=(T, n, n))
    P, log, expected = np.eye(n), 0.0, []
    for k in range(T):
        P = M[k] @ P
        scale = np.abs(P).max()
        log, P = log + np.log(scale), P / scale
        expected.append(log)
    np.testing.assert_allclose(log_growth(M), expected, rtol=0, atol=1e-10 * (1.0 + np.abs(expected).max()))


def test_log_growth_neither_overflows_nor_hides_a_zero_or_a_nan():
    M = np.broadcast_to(3.0 * np.eye(3), (2000, 3, 3)).copy()  # 3^2000 overflows a float
    np.testing.assert_allclose(log_growth(M), np.log(3.0) * np.arange(1, 2001), rtol=1e-12)
    M[700] = 0.0
    zero = log_growth(M)
    assert np.isfinite(zero[:700]).all() and np.all(zero[700:] == -np.inf)
    M[700] = np.nan
    assert np.isfinite(log_growth(M)[:700]).all() and np.isnan(log_growth(M)[700:]).all()


def test_costates_are_the_adjoint_recursion():
    rng = np.random.default_rng(3)
    A, lx, terminal = np.eye(4) + 0.1 * rng.normal(size=(57, 4, 4)), rng.normal(size=(57, 4)), rng.normal(size=4)
    lam = [terminal]
    for k in range(56, -1, -1):
        lam.insert(0, lx[k] + A[k].T @ lam[0])
    np.testing.assert_allclose(costates(A, lx, terminal), np.array(lam), rtol=1e-12, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1), T=st.integers(1, 120), n=st.integers(1, 7), m=st.integers(1, 3), cross=st.booleans()
)
def test_riccati_scan_is_the_sequential_recursion(seed, T, n, m, cross):
    data = random_lq(np.random.default_rng(seed), T, n, m, cross)
    k_ref, K_ref, _ = sequential_riccati(*data)
    lq = riccati_scan(*data)
    assert lq is not None
    scale = max(1.0, np.abs(K_ref).max(), np.abs(k_ref).max())
    np.testing.assert_allclose(lq.K, K_ref, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(lq.k, k_ref, rtol=0, atol=1e-9 * scale)


def test_riccati_scan_refuses_an_indefinite_subproblem():
    A, B, lxx, lux, luu, lx, lu, Pf, pf = random_lq(np.random.default_rng(0), 40, 3, 2, cross=False)
    lxx = lxx.copy()
    lxx[10] -= 500.0 * np.eye(3)  # a strongly concave stage makes Quu indefinite upstream
    assert sequential_riccati(A, B, lxx, lux, luu, lx, lu, Pf, pf)[2] < 0.0
    assert riccati_scan(A, B, lxx, lux, luu, lx, lu, Pf, pf) is None


def test_riccati_scan_refuses_a_singular_block_map():
    # T = 4 in two blocks of two; a concave terminal cost makes the last block's map singular
    # (I + Pf C = 0, C = 2 for the block) and the recursion's Quu zero two steps back
    ones = np.ones((4, 1, 1))
    data = (ones, ones, 0 * ones, 0 * ones, ones, np.zeros((4, 1)), np.zeros((4, 1)), -0.5 * np.eye(1), np.zeros(1))
    with pytest.raises(np.linalg.LinAlgError):  # Quu = 0 two steps back
        sequential_riccati(*data)
    assert riccati_scan(*data) is None


def test_parallel_backward_pass_matches_the_sequential_one(reference):
    problem, _ = reference
    U = problem.ur + 0.05 * np.random.default_rng(1).normal(size=problem.ur.shape)
    X = rollout(problem, U)
    A, B = linearize(problem, X, U)
    sequential = NumpyBackend().backward(Expansion(problem, X, U, A, B), 0.0, False)
    parallel = ParallelBackend().backward(Expansion(problem, X, U, A, B), 0.0, False)
    np.testing.assert_allclose(parallel.K, sequential.K, rtol=0, atol=1e-10 * np.abs(sequential.K).max())
    np.testing.assert_allclose(parallel.k, sequential.k, rtol=0, atol=1e-10 * np.abs(sequential.k).max())
    np.testing.assert_allclose(parallel.gradient, sequential.gradient, rtol=0, atol=1e-10)
    # both predict the same change of J for the full step
    assert sum(parallel.dV) == pytest.approx(sum(sequential.dV), rel=1e-9)


@pytest.mark.parametrize("name", ["unicycle3", "diffdrive7"])
def test_parallel_ddp_step_is_the_newton_step(name):
    """With the second-order terms the step solves H dU = -g, H the Hessian of J(U) by finite
    differences of the adjoint gradient; its expected change is J's quadratic model."""
    problem = _small_problem(np.random.default_rng(7), name, 12)
    U = problem.ur + 0.05 * np.random.default_rng(2).normal(size=problem.ur.shape)
    X = rollout(problem, U)
    A, B = linearize(problem, X, U)
    bp = ParallelBackend().backward(Expansion(problem, X, U, A, B), 0.0, True)
    step = bp.step[1].ravel()
    g = cost_gradient(problem, U).ravel()
    h = 1e-6
    H = np.empty((g.size, g.size))
    for i in range(g.size):
        e = np.zeros(g.size)
        e[i] = h
        e = e.reshape(U.shape)
        H[:, i] = (cost_gradient(problem, U + e) - cost_gradient(problem, U - e)).ravel()
    H = 0.5 * ((H + H.T) / (2 * h))
    np.testing.assert_allclose(step, np.linalg.solve(H, -g), rtol=1e-5, atol=1e-7)
    assert bp.dV[0] == pytest.approx(g @ step, rel=1e-12)
    assert bp.dV[1] == pytest.approx(0.5 * step @ H @ step, rel=1e-5)


@pytest.mark.parametrize("name", ["unicycle3", "diffdrive7"])
def test_newton_rollouts_are_the_model_rollouts(name):
    from app.config import Config
    from app.session import build_scenario

    problem = build_scenario(Config({"path.waypoints": 1500, "model": name})).problem
    T, m, n = problem.ur.shape[0], problem.model.m, problem.model.n
    A, B = linearize(problem, problem.r, problem.ur)
    K, _ = per_waypoint_gains(A, B, problem.Q, problem.R)

    def sequential(gains):
        X, U = np.empty((T + 1, n)), np.empty((T, m))
        X[0] = problem.x0
        for k in range(T):
            U[k] = problem.ur[k] + gains[k] @ (X[k] - problem.r[k])
            X[k + 1] = problem.step(X[k], U[k])
        return X, U

    for gains, guess in ((-K, problem.r), (np.zeros((T, m, n)), np.broadcast_to(problem.x0, (T + 1, n)))):
        X_ref, U_ref = sequential(gains)
        X, U = closed_loop_scan(problem.model, problem.dt, problem.x0, problem.r, problem.ur, gains, guess=guess)
        np.testing.assert_allclose(X, X_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(U, U_ref, rtol=0, atol=1e-10)


def test_newton_rollout_reports_non_convergence():
    problem, _ = load_reference("bell_unicycle3_N100")
    U = problem.ur + 0.05 * np.random.default_rng(1).normal(size=problem.ur.shape)
    X = rollout(problem, U)
    A, B = linearize(problem, X, U)
    bp = backward_pass(problem, X, U, A, B)
    # the full step from this far start, Newton started from the old trajectory: it diverges
    assert closed_loop_scan(problem.model, problem.dt, problem.x0, X, U, bp.K, bp.k, max_iterations=8) is None


def test_parallel_backend_takes_the_sequential_steps():
    # the large early steps here are ones Newton cannot roll out: rejected as unfaithful, as the
    # sequential backend rejects them (the plain-loop fallback itself: tests/test_speed_paths.py)
    problem, data = load_reference("bell_unicycle3_N500")
    options = ILQROptions(backend="parallel", ddp=True, tolerance=0.0, gradient_tolerance=1e-9, init="nominal")
    result = ilqr(problem, options=options)
    sequential = ilqr(problem, options=replace(options, backend="numpy"))
    assert result.status.converged
    # the same steps until J has converged to round-off (the tail to |dJ/dU| < 1e-9 is round-off's business)
    settled = int(np.argmax(np.abs(np.array(sequential.cost_history) - sequential.cost) <= 1e-10 * sequential.cost))
    assert settled > 5
    np.testing.assert_allclose(result.cost_history[:settled], sequential.cost_history[:settled], rtol=1e-9)
    assert np.abs(cost_gradient(problem, result.plan_controls)).max() < 1e-8
    assert result.cost == pytest.approx(data["optimum"]["J"], rel=1e-9)
    assert np.all(np.diff(result.cost_history) <= 0.0)


def test_core_install_uses_the_parallel_passes_on_long_horizons():
    core = BackendChoice().without("numba")  # what "auto" picks without numba
    problem, _ = load_reference("bell_unicycle3_N500")
    assert core.select(_small_problem(np.random.default_rng(0), "unicycle3", 49)).name == "numpy"
    assert core.select(_small_problem(np.random.default_rng(0), "unicycle3", 50)).name == "parallel"
    assert core.select(problem, limits=np.ones(2)).name == "numpy"  # box constraints: sequential only
    with pytest.raises(ValueError, match="ilqr.backend: 'parallel' has no control-limited"):
        BackendChoice("parallel").select(problem, limits=np.ones(2))
    U = problem.ur + 0.01
    X = rollout(problem, U, backend=core)  # through closed_loop_scan
    expected = [problem.x0]
    for k in range(U.shape[0]):
        expected.append(problem.step(expected[-1], U[k]))
    np.testing.assert_allclose(X, np.array(expected), rtol=0, atol=1e-11)
    gains = np.full((U.shape[0], 2, 3), 0.1)
    Xc, Uc = closed_loop(problem, X, U, -gains, backend=core)  # the plan itself: feedback never acts
    np.testing.assert_allclose(Xc, X, rtol=0, atol=1e-11)
    np.testing.assert_allclose(Uc, U, rtol=0, atol=1e-11)
