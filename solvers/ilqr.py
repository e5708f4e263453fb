"""iLQR and DDP for the tracking problem.

Each iteration: linearize along the current rollout (vectorized over the horizon), one
backward pass for `k, K` (with the adjoint gradient `dJ/dU` on the way), then a line search
over the step sizes that accepts a step whose actual cost reduction is at least `armijo`
times the expected one (the largest such step, or the best of all) and whose rollout stays
near its linear prediction (`FIDELITY`: a trust region that keeps chaotic closed loops out).
DDP's second-order terms are weighted by the costates (Pantoja's exact Newton step); where its
Hessian is indefinite the iteration takes the Gauss-Newton step. The Levenberg-Marquardt term
`mu` on `Quu` becomes bolder (smaller) after an accepted step and more careful (larger) after a
rejected one (Tassa, Erez & Todorov 2012); past `mu_max` the solve has failed.

The recursions run in numpy (`NumpyBackend`: all step sizes rolled out at once) or, with the
optional extra installed, as compiled loops (`NumbaBackend`, `solvers.fast`); both compute
the same iterates. Without numba, long horizons use `ParallelBackend`: every pass
vectorized over the horizon (`solvers.scan`), the same steps (to round-off) and the same answer.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import fast, scan
from .lqr import LQRUndefinedError, linearize, per_waypoint_lqr, tvlqr
from .problem import (
    GRADIENT_SLACK,
    PARALLEL_MIN_KNOTS,
    ControllerResult,
    Plant,
    Status,
    TrackingProblem,
    adjoint_gradient,
    evaluate_controller,
    rollout,
)
from .riccati import BackwardPass, backward_pass

LINE_SEARCHES = ("backtracking", "best")


@dataclass(frozen=True)
class ILQROptions:
    """Stopping rules, line search and regularization schedule.

    `tolerance`: stop when the relative cost change of an accepted step is below it and
    `max |dJ/dU|` is within `GRADIENT_SLACK` times `gradient_tolerance`.
    `gradient_tolerance`: stop when `max |dJ/dU|` is below it. `ddp`: add the second-order
    dynamics terms. `init`: `"best"` (solve from nominal and from LQR, keep the lower final
    cost), `"nominal"` (`U = ur`) or `"lqr"` (the LQR closed-loop controls); a given `U_init`
    overrides it. The line search
    accepts a step size whose actual reduction is at least `armijo` times the expected one:
    the largest such (`"backtracking"`), or the one that reduces the cost most (`"best"`).
    `backend`: where the recursions run (`get_backend`: `"auto"` picks numba when installed,
    else the parallel-in-time numpy passes on long horizons). `control_limits`
    plans within `|u_i| <= control_limits[i]` (control-limited DDP; numba or numpy backend); the
    gradient test then uses the projected gradient; the feedback gains of the result are the
    unclamped TVLQR gains. `gauss_newton_retry`: where no step size is accepted for DDP's step
    (its second-order model is poor there), the iteration first tries the Gauss-Newton step
    before raising `mu` (where DDP's Hessian is indefinite it takes that step anyway).
    """

    tolerance: float = 1e-6
    gradient_tolerance: float = 1e-6
    max_iterations: int = 200
    ddp: bool = False
    init: str = "best"
    step_sizes: tuple[float, ...] = tuple(0.5**i for i in range(10))
    armijo: float = 1e-4
    mu_init: float = 0.0
    mu_min: float = 1e-6
    mu_max: float = 1e10
    mu_factor: float = 2.0
    backend: str = "auto"  # "numpy", "numba" (optional compiled kernels), "parallel" or "auto" (get_backend)
    line_search: str = "backtracking"  # or "best": of all accepted step sizes, the lowest cost
    control_limits: tuple[float, ...] | None = None  # |u_i| <= limit_i in the plan (box-QP backward pass)
    gauss_newton_retry: bool = True  # with ddp: a step rejected at every size is retried as Gauss-Newton's

    def __post_init__(self):
        if self.line_search not in LINE_SEARCHES:
            raise ValueError(f"ilqr.line_search: unknown {self.line_search!r}; allowed: {', '.join(LINE_SEARCHES)}")


@dataclass(frozen=True)
class IterationInfo:
    """Passed to the callback after every iteration."""

    iteration: int
    cost: float
    gradient_norm: float
    step_size: float  # 0 when the step was rejected
    mu: float
    X: np.ndarray  # current states (N, n); do not modify
    U: np.ndarray  # current controls (N-1, m); do not modify


Callback = Callable[[IterationInfo], object]
"""Returning the string "stop" ends the solve with the best iterate so far."""

INITS = ("best", "nominal", "lqr")
ROUNDOFF = 10 * np.finfo(float).eps  # relative cost changes below this cannot be measured


def initial_guesses(
    problem: TrackingProblem, init: str, lqr: ControllerResult | None = None
) -> list[tuple[str, np.ndarray]]:
    """The starts `(name, controls (N-1, m))` for `init`: `"nominal"` (`U = ur`), `"lqr"` (the
    closed-loop controls of `lqr`, computed with the per-waypoint LQR, or TVLQR where that is
    undefined, when not given) or `"best"`: both (one where they coincide, or where the LQR
    closed loop diverged), lower cost first.
    """
    if init not in INITS:
        raise ValueError(f"ilqr.init: unknown initial guess {init!r}; allowed: {', '.join(INITS)}")
    nominal = np.array(problem.ur)
    if init == "nominal":
        return [("nominal", nominal)]
    if lqr is None:
        try:
            lqr = per_waypoint_lqr(problem)
        except LQRUndefinedError:
            lqr = tvlqr(problem)
    from_lqr = ("lqr", np.array(lqr.controls))
    if init == "lqr":
        return [from_lqr]
    if lqr.status == Status.DIVERGED or np.array_equal(from_lqr[1], nominal) or not np.all(np.isfinite(from_lqr[1])):
        return [("nominal", nominal)]  # a diverged closed loop is round-off: no start for one answer per config
    if lqr.cost <= problem.cost(rollout(problem, nominal), nominal):
        return [from_lqr, ("nominal", nominal)]
    return [("nominal", nominal), from_lqr]


def forward_pass(
    problem: TrackingProblem,
    X: np.ndarray,
    U: np.ndarray,
    k: np.ndarray,
    K: np.ndarray,
    alphas: np.ndarray,
    limits: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rollouts of `u = U + alpha k + K (x - X)` (clipped to `|u| <= limits`) for every step
    size at once.

    `alphas: (L,)` -> states `(L, N, n)`, controls `(L, N-1, m)` and costs `(L,)` (inf where
    the rollout is not finite).
    """
    L, N = alphas.shape[0], X.shape[0]
    Xs = np.empty((L, N, X.shape[1]))
    Us = np.empty((L, N - 1, U.shape[1]))
    x = np.broadcast_to(problem.x0, (L, X.shape[1])).copy()
    alpha_col = alphas[:, None]
    with np.errstate(all="ignore"):
        for i in range(N - 1):
            Xs[:, i] = x
            u = U[i] + alpha_col * k[i] + (x - X[i]) @ K[i].T
            if limits is not None:
                u = np.clip(u, -limits, limits)
            Us[:, i] = u
            x = problem.step(x, u)
        Xs[:, -1] = x
        costs = problem.cost(Xs, Us)
    costs = np.where(np.isfinite(costs), costs, np.inf)
    return Xs, Us, costs


class NumpyBackend:
    """The recursions in numpy: `riccati.backward_pass`, and all step sizes rolled out at once."""

    name = "numpy"

    def __init__(self, limits: np.ndarray | None = None):
        self.limits = limits

    def backward(self, problem, X, U, A, B, mu, ddp):
        hessians = problem.model.hessians(X[:-1], U, problem.dt) if ddp else None
        return backward_pass(problem, X, U, A, B, mu, hessians, self.limits)

    def line_search(self, problem, X, U, bp, alphas, armijo, best):
        """The accepted step (`best`: the one with the largest reduction; else the largest step
        size): `(alpha index or None, X, U, reduction)`."""
        Xs, Us, costs = forward_pass(problem, X, U, bp.k, bp.K, alphas, self.limits)
        with np.errstate(all="ignore"):
            reduction = np.where(np.isfinite(costs), -problem.cost_change(X, U, Xs, Us), -np.inf)
        reduction = np.where(_faithful(Xs, X, alphas, bp.step[0]), reduction, -np.inf)
        return _choose(reduction, alphas, bp.dV, armijo, best, Xs, Us, X, U)


class NumbaBackend:
    """The same recursions as compiled loops (`solvers.fast`), with control limits too (two controls)."""

    name = "numba"

    def __init__(self, limits: np.ndarray | None = None):
        self.limits = limits

    def _box(self, m: int) -> np.ndarray:
        """The kernels' control bounds `(m,)`: infinite without limits."""
        return np.full(m, np.inf) if self.limits is None else np.asarray(self.limits, dtype=float)

    def backward(self, problem, X, U, A, B, mu, ddp):
        T, m, n = U.shape[0], problem.model.m, problem.model.n
        none = np.zeros((1, 1, 1, 1))
        fxx, fxu, fuu = problem.model.hessians(X[:-1], U, problem.dt) if ddp else (none, none, none)
        k, K, gradient = np.empty((T, m)), np.empty((T, m, n)), np.empty((T, m))
        ok, dV1, dV2 = fast.kernels().backward(
            A,
            B,
            X - problem.r,
            U - problem.ur,
            problem.Q,
            problem.R,
            problem.Qf,
            float(mu),
            fxx,
            fxu,
            fuu,
            ddp,
            U,
            self._box(m),
            k,
            K,
            gradient,
        )
        if not ok:
            return None
        step_X, step_U = np.empty((T + 1, n)), np.empty((T, m))
        fast.kernels().linear_step(A, B, k, K, step_X, step_U)
        return BackwardPass(k, K, (dV1, dV2), gradient, step=(step_X, step_U))

    def line_search(self, problem, X, U, bp, alphas, armijo, best):
        """As `NumpyBackend.line_search`; backtracking stops at the first accepted step size."""
        rollout_kernel, kernels, box = fast.compiled_rollout(problem.model), fast.kernels(), self._box(U.shape[1])
        Xs, Us = np.empty((len(alphas), *X.shape)), np.empty((len(alphas), *U.shape))
        reduction = np.full(len(alphas), -np.inf)
        for i, alpha in enumerate(alphas):
            rolled = rollout_kernel(problem.x0, X, U, bp.k, bp.K, float(alpha), problem.dt, box, Xs[i], Us[i])
            if rolled and _faithful(Xs[i : i + 1], X, alphas[i : i + 1], bp.step[0])[0]:
                reduction[i] = -kernels.cost_change(
                    X, U, Xs[i], Us[i], problem.r, problem.ur, problem.Q, problem.R, problem.Qf
                )
                expected = -(alpha * bp.dV[0] + alpha * alpha * bp.dV[1])
                if not best and reduction[i] > 0.0 and reduction[i] >= armijo * max(expected, 0.0):
                    break  # the same test as `_acceptable`, on one step size
        return _choose(reduction, alphas, bp.dV, armijo, best, Xs, Us, X, U)


class ParallelBackend:
    """Every pass vectorized over the horizon (`solvers.scan`), for long horizons in plain numpy.

    The backward pass is the same Riccati recursion, by blocks (`scan.riccati_scan`), with the
    adjoint gradient from `scan.costates`. The forward pass is iLQR's closed loop
    `u = U + alpha k + K (x - X)`, rolled out by Newton's method on the whole trajectory
    (`scan.faithful_rollout`, started from the linearized prediction); where that does not
    converge (large steps, far from the optimum) by the plain loop (counted in
    `sequential_rollouts`): the same rollout either way. A rollout is given up as soon as a state
    of it leaves the trust region (`_faithful`), which rejects it whatever the rest. With `ddp`
    the second-order dynamics terms are weighted by the costates, as in the sequential passes
    (Pantoja's exact Newton step of `J(U)`). `mu` adds `mu |du|^2 / 2` to the subproblem (the same as theirs while
    `mu = 0`, which it is unless no step size was accepted).
    """

    name = "parallel"

    def __init__(self):
        self.sequential_rollouts = 0
        self._expansion: tuple = (None, None)  # ((X, U, A, ddp), LQ data): reused while mu is raised

    def _lq_data(self, problem, X, U, A, B, ddp):
        """The subproblem's data at `(X, U)`: costs `lx, lu`, Hessians `lxx, lux, luu`, the adjoint gradient."""
        key = (X, U, A, ddp)  # the arrays themselves (kept alive, so identity is a safe test)
        cached_key, cached = self._expansion
        if cached_key is not None and all(a is b for a, b in zip(cached_key, key, strict=True)):
            return cached
        T, n, m = B.shape
        dX, dU = X - problem.r, U - problem.ur
        lx, lu = dX[:-1] @ problem.Q, dU @ problem.R
        lam, gradient = adjoint_gradient(problem, X, U, A, B)
        lxx = np.broadcast_to(problem.Q, (T, n, n))
        lux = np.zeros((T, m, n))
        luu = np.broadcast_to(problem.R, (T, m, m))
        if ddp:  # second-order terms of the Lagrangian, lam_{k+1} . f_k''
            hxx, lux, huu = problem.model.hessian_terms(X[:-1], U, problem.dt, lam[1:])
            lxx, luu = lxx + hxx, luu + huu
        data = (lx, lu, lxx, lux, luu, gradient, problem.Qf @ dX[-1])
        self._expansion = (key, data)
        return data

    def backward(self, problem, X, U, A, B, mu, ddp):
        n, m = B.shape[1:]
        lx, lu, lxx, lux, luu, gradient, pf = self._lq_data(problem, X, U, A, B, ddp)
        lq = scan.riccati_scan(A, B, lxx, lux, luu + mu * np.eye(m), lx, lu, problem.Qf, pf)
        if lq is None:
            return None
        step_X, step_U = linear_step(A, B, lq.k, lq.K)
        curvature = (
            np.einsum("ki,kij,kj->", step_X[:-1], lxx, step_X[:-1])
            + 2.0 * np.einsum("ki,kij,kj->", step_U, lux, step_X[:-1])
            + np.einsum("ki,kij,kj->", step_U, luu, step_U)
            + step_X[-1] @ problem.Qf @ step_X[-1]
        )
        dV = (float(np.sum(gradient * step_U)), 0.5 * float(curvature))
        return BackwardPass(lq.k, lq.K, dV, gradient, step=(step_X, step_U))

    def line_search(self, problem, X, U, bp, alphas, armijo, best):
        """Closed-loop rollouts by Newton (the plain loop where that diverges), largest step size
        first (all of them with `best`)."""
        step_X = bp.step[0]
        Xs, Us = np.empty((len(alphas), *X.shape)), np.empty((len(alphas), *U.shape))
        reduction = np.full(len(alphas), -np.inf)
        for i, alpha in enumerate(alphas):
            guess = X + alpha * step_X  # the linearized prediction
            surely = 1.001 * _tolerated(X, alphas[i : i + 1], step_X)[0]  # beyond it surely not `_faithful`
            rolled, plain = scan.faithful_rollout(
                problem.model, problem.dt, problem.x0, X, U, bp.K, alpha * bp.k, guess, surely
            )
            self.sequential_rollouts += plain  # Newton did not converge (a large step far from the optimum)
            if rolled is None:
                continue
            Xs[i], Us[i] = rolled
            with np.errstate(all="ignore"):
                change = problem.cost_change(X, U, Xs[i], Us[i])
            if np.isfinite(change) and _faithful(Xs[i : i + 1], X, alphas[i : i + 1], step_X)[0]:
                reduction[i] = -change
            if not best and _acceptable(reduction[i : i + 1], alphas[i : i + 1], bp.dV, armijo)[0]:
                break
        return _choose(reduction, alphas, bp.dV, armijo, best, Xs, Us, X, U)


FIDELITY = 0.25  # a rollout may leave its linear prediction by at most this fraction of the predicted step


def linear_step(A: np.ndarray, B: np.ndarray, k: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The full step `(dX: (N, n), dU: (N-1, m))` of the linearized closed loop
    `dx_{j+1} = A_j dx_j + B_j du_j`, `du_j = k_j + K_j dx_j`, `dx_0 = 0` (a blocked scan)."""
    step_X = scan.affine_scan(A + B @ K, np.einsum("kij,kj->ki", B, k), np.zeros(A.shape[1]))
    return step_X, k + np.einsum("kij,kj->ki", K, step_X[:-1])


def _faithful(Xs: np.ndarray, X: np.ndarray, alphas: np.ndarray, step_X: np.ndarray) -> np.ndarray:
    """`(L,)`: whether each rollout `Xs: (L, N, n)` of step size `alphas: (L,)` stays within
    `FIDELITY` times its predicted step of the linear prediction `X + alpha dX` (plus the
    round-off of a rollout, `sqrt(eps)` of the states' scale).

    A trust region on the step: far from the optimum the closed loop of a large step can be
    chaotic (its states then depend on the round-off of the machine that rolled it out, and so
    would the iterate); such steps are rejected, whatever their cost, so that every backend
    takes the same steps."""
    with np.errstate(all="ignore"):
        deviation = np.abs(Xs - X - alphas[:, None, None] * step_X).max(axis=(1, 2))
        return deviation <= _tolerated(X, alphas, step_X)


def _tolerated(X: np.ndarray, alphas: np.ndarray, step_X: np.ndarray) -> np.ndarray:
    """`(L,)`: the largest deviation `_faithful` lets a rollout of each step size have."""
    floor = np.sqrt(np.finfo(float).eps) * (1.0 + np.abs(X).max())  # round-off of a rollout: no test below it
    return FIDELITY * alphas * np.abs(step_X).max() + floor


def _gradient_norm(gradient: np.ndarray, U: np.ndarray, limits: np.ndarray | None) -> float:
    """`max |dJ/dU|`, projected on the box where there are limits (zero at a KKT point)."""
    if limits is None:
        return float(np.abs(gradient).max())
    return float(np.abs(np.clip(U - gradient, -limits, limits) - U).max())


def _choose(reduction, alphas, dV, armijo, best, Xs, Us, X, U):
    accepted = _acceptable(reduction, alphas, dV, armijo)
    if not accepted.any():
        return None, X, U, 0.0
    i = int(np.argmax(np.where(accepted, reduction, -np.inf))) if best else int(np.argmax(accepted))
    return i, Xs[i], Us[i], float(reduction[i])


def _acceptable(reduction: np.ndarray, alphas: np.ndarray, dV: tuple[float, float], armijo: float) -> np.ndarray:
    """Armijo test of actual against expected reduction `-(alpha dV[0] + alpha^2 dV[1])`."""
    expected = -(alphas * dV[0] + alphas**2 * dV[1])
    return (reduction > 0.0) & (reduction >= armijo * np.maximum(expected, 0.0))


BACKENDS = ("auto", "numpy", "numba", "parallel")


def get_backend(
    name: str, knots: int, limits: np.ndarray | None = None
) -> NumpyBackend | NumbaBackend | ParallelBackend:
    """The backend called `name`. "auto": numba where `fast.wanted(knots)`, else the parallel
    passes from `PARALLEL_MIN_KNOTS` on, else numpy. Control limits: numba (two controls) or
    the sequential numpy; the parallel passes have no box-QP form."""
    if name not in BACKENDS:
        raise ValueError(f"ilqr.backend: unknown backend {name!r}; allowed: {', '.join(BACKENDS)}")
    if name == "numba" or (name == "auto" and fast.wanted(knots)):
        if not fast.AVAILABLE:
            raise ValueError("ilqr.backend: 'numba' needs the optional extra: pip install -e '.[fast]'")
        if limits is None or len(limits) == 2:
            return NumbaBackend(limits)
    if limits is not None:
        return NumpyBackend(limits)
    if name == "parallel" or (name == "auto" and knots >= PARALLEL_MIN_KNOTS):
        return ParallelBackend()
    return NumpyBackend()


def _predict(bp: BackwardPass, A: np.ndarray, B: np.ndarray) -> None:
    """Add the linear prediction of the full step to a backward pass that has none."""
    if bp.step is None:
        bp.step = linear_step(A, B, bp.k, bp.K)


@dataclass
class _Run:
    """One optimization from one start."""

    start: str
    X: np.ndarray
    U: np.ndarray
    cost: float
    status: Status
    reason: str
    iterations: int
    history: list[float]
    mu: float
    retries: int
    gauss_newton_steps: int


def _optimize(
    problem: TrackingProblem,
    start: str,
    U: np.ndarray,
    options: ILQROptions,
    backend,
    limits: np.ndarray | None,
    callback: Callback | None,
) -> _Run:
    """The iLQR/DDP iterations from `U: (N-1, m)` until a stopping test fires.

    Where DDP's Hessian is not positive definite at the current `mu`, the iteration takes the
    Gauss-Newton step (always defined) instead of raising `mu`: raising it only shortens DDP's
    steps there, and a `mu` that bounces up and down while every tiny step is accepted stalls
    the solve. `mu` rises only when no step size is accepted for either step.
    """
    X = rollout(problem, U)
    J = float(problem.cost(X, U))
    if not np.isfinite(J):
        raise ValueError("U_init: the initial rollout is not finite")
    alphas = np.array(options.step_sizes)
    mu, delta = options.mu_init, 1.0
    history = [J]
    status, reason = Status.MAX_ITERATIONS, f"reached max_iterations={options.max_iterations}"
    iterations = retries = gauss_newton_steps = 0
    best = options.line_search == "best"
    settled = None  # why the cost test last fired, while the gradient was still above GRADIENT_SLACK tolerances
    while True:
        A, B = linearize(problem, X, U)
        ddp_step = options.ddp
        bp = backend.backward(problem, X, U, A, B, mu, ddp_step)
        if bp is None and ddp_step:  # DDP's Hessian is indefinite here: a Gauss-Newton step is always defined
            ddp_step = False
            bp = backend.backward(problem, X, U, A, B, mu, False)
        if bp is None:
            status, reason = Status.FAILED, "the Gauss-Newton Quu is not positive definite (Q or R not definite)"
            break
        _predict(bp, A, B)
        gradient_norm = _gradient_norm(bp.gradient, U, limits)
        if gradient_norm < options.gradient_tolerance:
            status, reason = Status.CONVERGED_GRADIENT, f"gradient {gradient_norm:.2e} < {options.gradient_tolerance:g}"
            break
        if settled is not None and gradient_norm <= GRADIENT_SLACK * options.gradient_tolerance:
            status, reason = Status.CONVERGED_COST_CHANGE, f"{settled}, gradient {gradient_norm:.2e}"
            break
        if iterations >= options.max_iterations:
            break
        iterations += 1
        index, X_new, U_new, reduction = backend.line_search(problem, X, U, bp, alphas, options.armijo, best)
        if index is None and ddp_step and options.gauss_newton_retry:
            # no step size works for DDP's step (its model is off here): try Gauss-Newton's before raising mu
            bp_gn = backend.backward(problem, X, U, A, B, mu, False)
            retries += 1
            if bp_gn is not None:
                _predict(bp_gn, A, B)
                index, X_new, U_new, reduction = backend.line_search(problem, X, U, bp_gn, alphas, options.armijo, best)
                bp = bp_gn if index is not None else bp
                ddp_step = index is None
        step_size = 0.0
        expected_full = -(bp.dV[0] + bp.dV[1])
        if index is not None:
            gauss_newton_steps += options.ddp and not ddp_step
            step_size = float(alphas[index])
            J_old, J = J, J - reduction
            X, U = X_new, U_new
            history.append(J)
            delta = min(1.0 / options.mu_factor, delta / options.mu_factor)
            mu = mu * delta if mu * delta >= options.mu_min else 0.0
            relative_change = (J_old - J) / max(abs(J_old), 1e-300)
        elif expected_full <= ROUNDOFF * abs(J):  # no step can measure a change: done, to the precision of J
            close = gradient_norm <= GRADIENT_SLACK * options.gradient_tolerance
            status = Status.CONVERGED_COST_CHANGE if close else Status.STALLED
            reason = f"expected cost change {expected_full:.1e} below round-off, gradient {gradient_norm:.2e}"
            break
        else:
            delta = max(options.mu_factor, delta * options.mu_factor)
            mu = max(options.mu_min, mu * delta)
            relative_change = np.inf
        if callback is not None:
            info = IterationInfo(iterations, J, gradient_norm, step_size, mu, X, U)
            if callback(info) == "stop":
                status, reason = Status.STOPPED, "stopped by callback"
                break
        # the cost test stops the solve only once the gradient is within GRADIENT_SLACK tolerances (checked above)
        if relative_change < options.tolerance:
            settled = f"relative cost change {relative_change:.2e} < {options.tolerance:g}"
        if mu > options.mu_max:
            status, reason = Status.FAILED, f"no descent step found up to mu_max={options.mu_max:g}"
            break
    return _Run(start, X, U, J, status, reason, iterations, history, mu, retries, gauss_newton_steps)


def ilqr(
    problem: TrackingProblem,
    U_init: np.ndarray | None = None,
    options: ILQROptions = ILQROptions(),
    callback: Callback | None = None,
    lqr: ControllerResult | None = None,
    plant: Plant | None = None,
) -> ControllerResult:
    """Optimize the controls from `U_init: (N-1, m)` (or `options.init`; `"best"` runs from both
    starts and keeps the lower final cost), then close the loop of the optimal plan with the
    TVLQR gains along it on the plant.

    The gains are those of the Gauss-Newton (TVLQR) recursion without the control limits,
    also on controls the plan holds at a bound: the plant saturates what is applied, and a
    perturbation that asks for less than the bound gets the feedback it needs (the box-QP
    pass would give such rows no feedback at all).

    `status` says which test stopped it (`Status`): the relative cost change below `tolerance`
    ends the solve only once the gradient is within `GRADIENT_SLACK` times `gradient_tolerance`
    (else the iterations go on); a solve that cannot decrease J any more with a larger gradient
    is `stalled`.
    `info` holds `init` (the start kept), `starts` (each start's final cost, status and
    iterations), `gradient_norm` (`max |dJ/dU|` at the plan), `mu`, `reason` (why it stopped)
    and, with DDP, `gauss_newton_steps` (accepted steps that were Gauss-Newton's).
    """
    begin = time.perf_counter()
    if U_init is None:
        starts = initial_guesses(problem, options.init, lqr)
    else:
        U = np.array(U_init, dtype=float)
        if U.shape != problem.ur.shape or not np.all(np.isfinite(U)):
            raise ValueError(f"U_init: expected finite values of shape {problem.ur.shape}, got {U.shape}")
        starts = [("given", U)]
    limits = None if options.control_limits is None else np.asarray(options.control_limits, dtype=float)
    backend = get_backend(options.backend, problem.N, limits)
    runs: list[_Run] = []
    for name, U in starts:
        if limits is not None:
            U = np.clip(U, -limits, limits)  # start feasible
        runs.append(_optimize(problem, name, U, options, backend, limits, callback))
        if runs[-1].status == Status.STOPPED:
            break
    run = min(runs, key=lambda r: r.cost)
    status, reason = run.status, run.reason
    if runs[-1].status == Status.STOPPED:
        status, reason = Status.STOPPED, runs[-1].reason
    X, U = run.X, run.U
    # Feedback for the final plan: the Gauss-Newton (TVLQR) gains along it, unclamped (see above).
    feedback = backend if limits is None else get_backend(options.backend, problem.N)
    A, B = linearize(problem, X, U)
    final = feedback.backward(problem, X, U, A, B, 0.0, False)
    gradient_norm = np.inf
    if final is not None:
        gradient_norm = _gradient_norm(final.gradient, U, limits)
    gains = final.K if final is not None else np.zeros((U.shape[0], U.shape[1], X.shape[1]))
    elapsed = time.perf_counter() - begin
    return evaluate_controller(
        problem,
        "ilqr",
        X,
        U,
        gains,
        plant,
        status=status,
        iterations=run.iterations,
        cost_history=run.history,
        solve_time_s=elapsed,
        info={
            "init": run.start,
            "starts": {r.start: {"cost": r.cost, "status": r.status, "iterations": r.iterations} for r in runs},
            "gradient_norm": gradient_norm,
            "mu": run.mu,
            "reason": reason,
            "ddp": options.ddp,
            "backend": backend.name,
            "gauss_newton_retries": run.retries,
            "gauss_newton_steps": run.gauss_newton_steps,
            **({"sequential_rollouts": backend.sequential_rollouts} if isinstance(backend, ParallelBackend) else {}),
        },
    )
