"""One conformance suite for every registered backend (`solvers.backends.registered()`): a new
backend is tested by registering it.

Each backend, through the `Backend` interface: the same status and J as the IPOPT optimum of
the reference problems (to 1e-6) and as the numpy backend, with control limits where it serves
them and a refusal naming `ilqr.backend` where it does not; its closed loops equal the plain
loop written out here; its gradient (`gradient`, and the backward pass's) equals finite
differences of J; what a solve on it reports is what ran on it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solvers import BackendChoice, ILQROptions, Status, ilqr, linearize, registered, rollout
from solvers.backends import Expansion, backend_class
from solvers.lqr import tvlqr_gains

from conftest import load_reference
from test_solvers import _small_problem

BACKENDS = registered()
OPTIONS = ILQROptions(tolerance=0.0, gradient_tolerance=1e-7, max_iterations=500, init="nominal")
PROBLEMS = ("bell_unicycle3_N100", "bell_diffdrive7_N100")


def limits_of(problem) -> np.ndarray:
    """Control limits that bind somewhere on the reference (both of them)."""
    return np.array([0.9 * problem.ur[:, 0].max(), 0.6 * np.abs(problem.ur[:, 1]).max()])


def serves(name: str, problem, limits=None) -> bool:
    return backend_class(name).refusal(problem, limits) is None


def backend_for(name: str, problem):
    """The backend `name` for `problem` (the test skips where it cannot serve it, e.g. numba not installed)."""
    if not serves(name, problem):
        pytest.skip(f"{name} {backend_class(name).refusal(problem, None)}")
    return BackendChoice(name).select(problem)


def test_the_suite_sees_every_backend():
    assert {"numpy", "parallel", "numba"} <= set(BACKENDS)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("reference_name", PROBLEMS)
@pytest.mark.parametrize("ddp", [False, True])
def test_a_backend_reaches_the_reference_optimum_with_numpys_status(name, reference_name, ddp):
    problem, data = load_reference(reference_name)
    backend_for(name, problem)
    options = replace(OPTIONS, ddp=ddp)
    result = ilqr(problem, options=replace(options, backend=name))
    numpy = ilqr(problem, options=replace(options, backend="numpy"))
    assert result.stats.ilqr.backend == name and result.stats.ilqr.backend_fallback is None
    assert result.status == numpy.status and result.status.converged, result.reason
    assert result.cost == pytest.approx(numpy.cost, rel=1e-6)
    assert result.cost == pytest.approx(data["optimum"]["J"], rel=1e-6)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("reference_name", PROBLEMS)
def test_a_backend_plans_within_limits_or_refuses_them_by_name(name, reference_name):
    problem, _ = load_reference(reference_name)
    limits = limits_of(problem)
    options = replace(OPTIONS, ddp=True, control_limits=tuple(limits))
    if serves(name, problem, limits):
        result = ilqr(problem, options=replace(options, backend=name))
        numpy = ilqr(problem, options=replace(options, backend="numpy"))
        assert result.stats.ilqr.backend == name
        assert result.status == numpy.status and result.status.converged, result.reason
        assert result.cost == pytest.approx(numpy.cost, rel=1e-6)
        assert np.all(np.abs(result.plan_controls) <= limits * (1 + 1e-12))
        assert np.isclose(np.abs(result.plan_controls), limits).any(axis=0).all()  # both limits bind
        return
    reason = backend_class(name).refusal(problem, limits)
    with pytest.raises(ValueError, match=f"ilqr.backend: '{name}' "):
        ilqr(problem, options=replace(options, backend=name))
    # not strict: the fallback is the auto rule's pick, and the result says why
    lenient = BackendChoice(name, strict=False)
    result = ilqr(problem, options=replace(options, backend=lenient))
    assert result.stats.ilqr.backend == lenient.auto_name(problem, limits) != name
    assert result.stats.ilqr.backend_fallback == f"{name!r} {reason}"
    assert result.status.converged


def _plain_loop(problem, x0, plan_states, plan_controls, gains):
    """The closed loop written out: u_k = plan_k + K_k (x_k - plan_x_k), x_{k+1} = f(x_k, u_k)."""
    X, U = [np.array(x0, dtype=float)], []
    for k in range(plan_controls.shape[0]):
        U.append(plan_controls[k] + gains[k] @ (X[-1] - plan_states[k]))
        X.append(problem.step(X[-1], U[-1]))
    return np.array(X), np.array(U)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("model", ["unicycle3", "diffdrive7"])
def test_a_backends_closed_loops_and_rollouts_are_the_plain_loop(name, model):
    problem = _small_problem(np.random.default_rng(3), model, 60)
    backend = backend_for(name, problem)
    rng = np.random.default_rng(4)
    lqr_like = tvlqr_gains(problem)  # a stabilizing law: the loops stay near the reference
    U = problem.ur + 0.05 * rng.normal(size=problem.ur.shape)
    X_open = _plain_loop(problem, problem.x0, problem.r, U, np.zeros_like(lqr_like))[0]
    np.testing.assert_allclose(rollout(problem, U, backend=backend), X_open, rtol=0, atol=1e-11)
    np.testing.assert_allclose(rollout(problem, U, backend=BackendChoice(name)), X_open, rtol=0, atol=1e-11)
    x0 = problem.x0 + 0.1
    X, Uc = backend.closed_loop(problem, x0, problem.r, problem.ur, lqr_like)
    X_ref, U_ref = _plain_loop(problem, x0, problem.r, problem.ur, lqr_like)
    assert np.abs(X_ref - problem.r).max() < 1.0  # a tracking loop, not a chaotic one
    np.testing.assert_allclose(X, X_ref, rtol=0, atol=1e-11)
    np.testing.assert_allclose(Uc, U_ref, rtol=0, atol=1e-11)


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("model", ["unicycle3", "diffdrive7"])
def test_a_backends_dare_solutions_are_scipys(name, model):
    import scipy.linalg

    problem = _small_problem(np.random.default_rng(5), model, 40)
    backend = backend_for(name, problem)
    A, B = linearize(problem, problem.r, problem.ur)
    Q, R = problem.Q, problem.R
    S, settled = backend.dare(A, B, Q, R)
    assert settled.sum() >= 35, settled.sum()  # the rest go to scipy in per_waypoint_gains
    for k in np.flatnonzero(settled):
        reference = scipy.linalg.solve_discrete_are(A[k], B[k], Q, R)
        np.testing.assert_allclose(S[k], reference, rtol=1e-9, atol=1e-9 * np.abs(reference).max())
    # an unstable mode no control reaches: no solution, not settled
    _, none = backend.dare(2.0 * np.eye(A.shape[1])[None], np.zeros_like(B[:1]), Q, R)
    assert not none[0]


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("model", ["unicycle3", "diffdrive7"])
def test_a_backends_gradient_is_the_finite_difference_gradient(name, model):
    problem = _small_problem(np.random.default_rng(5), model, 12)
    backend = backend_for(name, problem)
    U = problem.ur + 0.05 * np.random.default_rng(6).normal(size=problem.ur.shape)
    X = rollout(problem, U, backend=backend)
    expansion = Expansion.at(problem, X, U)
    gradient = backend.gradient(expansion)  # what the solve tests for convergence, before any pass
    bp = backend.backward(expansion, 0.0, False)
    assert bp is not None

    def J(V):
        return problem.cost(_plain_loop(problem, problem.x0, problem.r, V, np.zeros((*V.shape, problem.model.n)))[0], V)

    h = 1e-6
    numeric = np.empty_like(U)
    for index in np.ndindex(U.shape):
        step = np.zeros_like(U)
        step[index] = h
        numeric[index] = (J(U + step) - J(U - step)) / (2 * h)
    np.testing.assert_allclose(bp.gradient, numeric, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(gradient, bp.gradient, rtol=1e-12, atol=1e-14)  # the pass's, to round-off
    # the Gauss-Newton step descends: its predicted change is negative
    assert bp.dV[0] < 0.0


@pytest.mark.parametrize("name", BACKENDS)
def test_a_rejected_step_reuses_the_expansion(name):
    """A larger mu at the same iterate builds on the same LQ data (DDP's Hessians are not recomputed)."""
    problem = _small_problem(np.random.default_rng(8), "diffdrive7", 30)
    backend = backend_for(name, problem)
    U = problem.ur + 0.05 * np.random.default_rng(9).normal(size=problem.ur.shape)
    expansion = Expansion.at(problem, rollout(problem, U), U)
    first = backend.backward(expansion, 0.0, True)
    hessians = expansion.hessians
    second = backend.backward(expansion, 10.0, True)
    assert expansion.hessians is hessians  # computed once
    assert first is not None and second is not None
    np.testing.assert_allclose(second.gradient, first.gradient, rtol=1e-12, atol=1e-14)  # the same point
    assert np.abs(second.k).max() < np.abs(first.k).max()  # mu shortens the step


def test_auto_takes_the_first_threshold_the_horizon_reaches_and_that_serves():
    short, long = (load_reference(name)[0] for name in ("bell_unicycle3_N100", "bell_unicycle3_N500"))
    choice = BackendChoice(auto=(("parallel", 200),))
    assert choice.select(short).name == "numpy" and choice.select(long).name == "parallel"
    assert choice.select(long, limits_of(long)).name == "numpy"  # parallel refuses limits: the next one
    assert BackendChoice(auto=(("parallel", 0),)).select(short).name == "parallel"
    assert BackendChoice().without("numba").auto == (("parallel", 50),)


def test_a_choice_names_the_field_for_an_unknown_backend():
    with pytest.raises(ValueError, match="ilqr.backend: unknown backend 'jax'; allowed: auto, numpy"):
        ILQROptions(backend="jax")
    with pytest.raises(ValueError, match="ilqr.backend: the auto threshold of 'parallel' must be an integer >= 0"):
        BackendChoice(auto=(("parallel", -1),))


def test_the_callback_stops_only_with_the_signal():
    problem, _ = load_reference("bell_unicycle3_N100")
    with pytest.raises(TypeError, match="Signal.STOP"):
        ilqr(problem, options=OPTIONS, callback=lambda info: "stop")
    from solvers import Signal

    result = ilqr(problem, options=OPTIONS, callback=lambda info: Signal.STOP)
    assert result.status == Status.STOPPED and result.iterations == 1


def test_a_registered_backend_is_choosable_by_its_name():
    import solvers.backends as backends

    class Copy(backends.NumpyBackend):
        name = "numpy-copy"

    backends.register(Copy)
    try:
        problem, data = load_reference("bell_unicycle3_N100")
        assert "numpy-copy" in registered()
        result = ilqr(problem, options=replace(OPTIONS, backend="numpy-copy"))
        assert result.stats.ilqr.backend == "numpy-copy" and result.status.converged
        assert result.cost == pytest.approx(data["optimum"]["J"], rel=1e-6)
    finally:
        backends._REGISTRY.pop("numpy-copy")  # the suite's own backends only, for the other tests
    with pytest.raises(ValueError, match="a backend needs a name other than 'auto'"):
        backends.register(type("Auto", (backends.NumpyBackend,), {"name": "auto"}))
