"""The optional numba backend computes what the numpy backend computes (to 1e-10).

In CI (CI=true) a missing numba fails these tests instead of skipping them."""

import os
from dataclasses import replace

import numpy as np
import pytest

from solvers import MODELS, ILQROptions, backward_pass, fast, get_model, ilqr, linearize, rollout
from solvers.backends import BackendChoice, Expansion, NumbaBackend, NumpyBackend, linear_step

from conftest import REFERENCE_NAMES, load_reference

if not fast.AVAILABLE:
    if os.environ.get("CI"):
        pytest.fail("numba is not installed: pip install -e '.[fast]'", pytrace=False)
    pytest.skip("numba is not installed", allow_module_level=True)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_scalar_step_is_the_vectorized_step(name):
    model = get_model(name)
    rng = np.random.default_rng(7)
    for _ in range(20):
        x, u = rng.normal(size=model.n) * 3, rng.normal(size=model.m)
        out = np.empty(model.n)
        fast.compiled_step(model)(x, u, 0.1, out)
        np.testing.assert_allclose(out, model.step(x, u, 0.1), rtol=0, atol=1e-15)


@pytest.mark.parametrize("ddp", [False, True])
@pytest.mark.parametrize("mu", [0.0, 0.3])
def test_backward_kernel_matches_numpy(ddp, mu):
    problem, data = load_reference("bell_diffdrive7_N100")
    U = np.array(data["optimum"]["controls"]) + 0.01 * np.random.default_rng(1).normal(size=problem.ur.shape)
    X = rollout(problem, U)
    A, B = linearize(problem, X, U)
    expected = NumpyBackend().backward(Expansion(problem, X, U, A, B), mu, ddp)
    got = NumbaBackend().backward(Expansion(problem, X, U, A, B), mu, ddp)
    assert expected is not None and got is not None
    for field in ("k", "K", "gradient"):
        np.testing.assert_allclose(getattr(got, field), getattr(expected, field), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.dV, expected.dV, rtol=1e-10)
    for got_step, expected_step in zip(got.step, linear_step(A, B, expected.k, expected.K), strict=True):
        np.testing.assert_allclose(got_step, expected_step, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.gradient, backward_pass(problem, X, U, A, B).gradient, rtol=1e-10, atol=1e-12)


def solve_on_both_backends(problem, options):
    """Solve with the numpy and the numba backend; assert the same iterates (to 1e-10)."""
    a = ilqr(problem, options=replace(options, backend="numpy"))
    b = ilqr(problem, options=replace(options, backend="numba"))
    assert (a.stats.ilqr.backend, b.stats.ilqr.backend) == ("numpy", "numba")
    assert a.iterations == b.iterations and a.status == b.status and a.status.converged
    np.testing.assert_allclose(b.cost_history, a.cost_history, rtol=1e-10)
    np.testing.assert_allclose(b.plan_controls, a.plan_controls, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.gains, a.gains, rtol=1e-8, atol=1e-10)
    return a, b


@pytest.mark.parametrize("name", REFERENCE_NAMES)
@pytest.mark.parametrize("ddp", [False, True])
def test_both_backends_give_the_same_solve(name, ddp):
    problem, _ = load_reference(name)
    options = ILQROptions(tolerance=0.0, gradient_tolerance=1e-6, max_iterations=500, init="nominal", ddp=ddp)
    a, b = solve_on_both_backends(problem, options)
    np.testing.assert_allclose(b.states, a.states, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["bell_unicycle3_N100", "bell_diffdrive7_N300"])
@pytest.mark.parametrize("ddp", [False, True])
def test_both_backends_give_the_same_control_limited_solve(name, ddp):
    problem, _ = load_reference(name)
    limits = (0.9 * problem.ur[:, 0].max(), 0.6 * np.abs(problem.ur[:, 1]).max())  # both limits active
    options = ILQROptions(
        tolerance=0.0, gradient_tolerance=1e-7, max_iterations=500, init="nominal", ddp=ddp, control_limits=limits
    )
    iterates, results = {}, {}
    for backend in ("numpy", "numba"):
        iterates[backend] = []
        record = lambda info, out=iterates[backend]: out.append((info.cost, info.step_size, info.U.copy()))  # noqa: E731
        results[backend] = ilqr(problem, options=replace(options, backend=backend), callback=record)
        assert results[backend].stats.ilqr.backend == backend and results[backend].status.converged
    # the same iterates while the cost can tell steps apart; Gauss-Newton's last steps on the box change J by
    # 1e-14 (1e-15 of it), which the line search accepts or not by the round-off of the cost (the machine's):
    # there the plans agree to the solve's tolerance (the gradient's 1e-7 over R's 0.1)
    a, b = iterates["numpy"], iterates["numba"]
    J_before, measurable, compared = results["numpy"].cost_history[0], 1e3 * np.finfo(float).eps * a[-1][0], 0
    for (J, step_size, U_a), (_, _, U_b) in zip(a, b, strict=False):  # the counts may differ at round-off
        if step_size > 0.0 and J_before - J <= measurable:
            break
        np.testing.assert_allclose(U_b, U_a, rtol=0, atol=1e-10)
        J_before, compared = J, compared + 1
    print(f"iterates compared to 1e-10: {compared} of {len(a)}")
    assert compared >= len(a) // 2
    result = results["numba"]
    np.testing.assert_allclose(result.plan_controls, results["numpy"].plan_controls, rtol=0, atol=1e-6)
    for i in range(2):  # on the box, and at its edges somewhere
        assert np.abs(result.plan_controls[:, i]).max() == pytest.approx(limits[i], rel=1e-12)


def test_auto_uses_numba_for_control_limits_on_long_horizons():
    long, short = (load_reference(name)[0] for name in ("bell_diffdrive7_N300", "bell_diffdrive7_N100"))
    limits = np.array([1.0, 1.0])
    assert BackendChoice().select(long, limits).name == "numba"
    assert BackendChoice("numba").select(short, limits).name == "numba"
    assert BackendChoice().select(short).name == "parallel"  # below numba's threshold
    assert BackendChoice.preloaded().select(short).name == "numba"  # the dashboard's: kernels loaded


def test_loading_the_kernels_is_timed_once():
    model = get_model("unicycle3")
    fast.load(model)
    before = fast.setup_time_s()
    assert before > 0.0  # this process loaded (or compiled) them
    assert fast.load(model) == 0.0 and fast.setup_time_s() == before  # loaded once per process


def test_a_preloaded_process_solves_every_horizon_on_the_kernels():
    """The dashboard's choice (`BackendChoice.preloaded()`, after `fast.preload`): a 100-waypoint
    config, below numba's threshold for "auto", solves and closes its loops on numba, with the
    same answer as "auto" (the parallel passes there)."""
    from app.config import Config
    from app.session import build_scenario, solve

    fast.preload()
    scenario = build_scenario(Config())
    preloaded = solve(scenario, backends=BackendChoice.preloaded())
    default = solve(scenario)
    assert preloaded.ilqr.stats.ilqr.backend == "numba" and default.ilqr.stats.ilqr.backend == "parallel"
    assert preloaded.setup_time_s == 0.0  # loaded by preload, before the solve
    assert preloaded.ilqr.status == default.ilqr.status and preloaded.ilqr.status.converged
    assert preloaded.ilqr.cost == pytest.approx(default.ilqr.cost, rel=1e-9)
    np.testing.assert_allclose(preloaded.ilqr.states, default.ilqr.states, rtol=0, atol=1e-9)
