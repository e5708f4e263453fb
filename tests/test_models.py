"""Model derivatives against central finite differences, and batching."""

import numpy as np
import pytest

from solvers import MODELS, get_model

DT = 0.1


def random_points(model, rng, N=5):
    X = rng.normal(size=(N, model.n)) * 2.0
    U = rng.normal(size=(N, model.m))
    return X, U


def central_difference(f, z, h=1e-6):
    """d f / d z by central differences; f: (d,) -> (p,), returns (p, d)."""
    columns = []
    for i in range(z.size):
        e = np.zeros_like(z)
        e[i] = h
        columns.append((f(z + e) - f(z - e)) / (2 * h))
    return np.stack(columns, axis=-1)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_jacobians_match_finite_differences(name):
    model = get_model(name)
    X, U = random_points(model, np.random.default_rng(0))
    A, B = model.jacobians(X, U, DT)
    assert A.shape == (len(X), model.n, model.n) and B.shape == (len(X), model.n, model.m)
    for k in range(len(X)):
        A_fd = central_difference(lambda x: model.step(x, U[k], DT), X[k])
        B_fd = central_difference(lambda u: model.step(X[k], u, DT), U[k])
        np.testing.assert_allclose(A[k], A_fd, atol=1e-8)
        np.testing.assert_allclose(B[k], B_fd, atol=1e-8)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_second_derivatives_match_finite_differences_of_jacobians(name):
    model = get_model(name)
    X, U = random_points(model, np.random.default_rng(1))
    fxx, fxu, fuu = model.hessians(X, U, DT)
    n, m = model.n, model.m
    for k in range(len(X)):
        # d A / d x and d B / d x, d B / d u by central differences of the analytic Jacobians
        dA_dx = central_difference(lambda x: model.jacobians(x[None], U[k][None], DT)[0][0].ravel(), X[k])
        dB_dx = central_difference(lambda x: model.jacobians(x[None], U[k][None], DT)[1][0].ravel(), X[k])
        dB_du = central_difference(lambda u: model.jacobians(X[k][None], u[None], DT)[1][0].ravel(), U[k])
        np.testing.assert_allclose(fxx[k], dA_dx.reshape(n, n, n), atol=1e-8)
        np.testing.assert_allclose(fxu[k], dB_dx.reshape(n, m, n).transpose(0, 2, 1), atol=1e-8)
        np.testing.assert_allclose(fuu[k], dB_du.reshape(n, m, m), atol=1e-8)
        # symmetric in the two differentiated variables
        np.testing.assert_allclose(fxx[k], fxx[k].transpose(0, 2, 1), atol=0)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_step_is_batched_over_leading_axes(name):
    model = get_model(name)
    rng = np.random.default_rng(2)
    X = rng.normal(size=(3, 4, model.n))
    U = rng.normal(size=(3, 4, model.m))
    batched = model.step(X, U, DT)
    one_by_one = np.array([[model.step(X[i, j], U[i, j], DT) for j in range(4)] for i in range(3)])
    np.testing.assert_array_equal(batched, one_by_one)


def test_diffdrive7_equations_as_written():
    """x+ = x + v cos(theta) dt with the *state* v; v+ = u0; dv+ = u0 - v; domega+ = u1 - omega."""
    model = get_model("diffdrive7")
    x = np.array([1.0, 2.0, 0.3, 0.7, -0.2, 5.0, 6.0])
    u = np.array([1.5, 0.4])
    nxt = model.step(x, u, DT)
    expected = [
        1.0 + 0.7 * np.cos(0.3) * DT,
        2.0 + 0.7 * np.sin(0.3) * DT,
        0.3 - 0.2 * DT,
        1.5,
        0.4,
        1.5 - 0.7,
        0.4 + 0.2,
    ]
    np.testing.assert_allclose(nxt, expected, rtol=0, atol=1e-15)


def test_unknown_model_is_named():
    with pytest.raises(ValueError, match="model: unknown model 'bicycle'.*unicycle3"):
        get_model("bicycle")
