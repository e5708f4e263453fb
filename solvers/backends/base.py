"""What every backend provides (`Backend`), and the pieces the backends share.

A backend runs iLQR's recursions and the model's closed loops: the backward pass on an
`Expansion` (the LQ data at an iterate, built once per iterate and kept while `mu` is raised),
the line search over the step sizes, `closed_loop` (rollouts are closed loops with zero
gains) and the per-waypoint LQR's DARE solutions (`dare`). `refusal` says why it cannot serve a
request (None when it can).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from ..dare import dare_reduced
from ..models import Model
from ..problem import CostTerms, TrackingProblem, linearize
from ..riccati import BackwardPass
from ..scan import affine_scan, costates

FIDELITY = 0.25  # a rollout may leave its linear prediction by at most this fraction of the predicted step


@dataclass(frozen=True)
class Expansion:
    """The LQ data of J at the rollout `X: (N, n)` of `U: (N-1, m)`: the Jacobians `A: (N-1, n, n)`,
    `B: (N-1, n, m)`, the cost terms, and (computed once, on first use) the model's second
    derivatives for DDP and the costates with the adjoint gradient. One per iterate: a retry
    with a larger `mu` reuses it."""

    problem: TrackingProblem
    X: np.ndarray
    U: np.ndarray
    A: np.ndarray
    B: np.ndarray

    @classmethod
    def at(cls, problem: TrackingProblem, X: np.ndarray, U: np.ndarray) -> Expansion:
        """The expansion at `(X, U)`, linearized here."""
        return cls(problem, X, U, *linearize(problem, X, U))

    @cached_property
    def terms(self) -> CostTerms:
        return self.problem.cost_terms(self.X, self.U)

    @cached_property
    def hessians(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`fxx: (N-1, n, n, n)`, `fxu: (N-1, n, n, m)`, `fuu: (N-1, n, m, m)` (`Model.hessians`)."""
        return self.problem.model.hessians(self.X[:-1], self.U, self.problem.dt)

    @cached_property
    def adjoint(self) -> tuple[np.ndarray, np.ndarray]:
        """The costates `lam: (N, n)` and `dJ/dU = R du_k + B_k' lam_{k+1}: (N-1, m)`."""
        lam = costates(self.A, self.terms.lx, self.terms.lf)
        return lam, self.control_gradient(lam)

    def control_gradient(self, lam: np.ndarray) -> np.ndarray:
        """`dJ/dU = R du_k + B_k' lam_{k+1}: (N-1, m)` from the costates `lam: (N, n)`."""
        return self.terms.lu + np.einsum("kji,kj->ki", self.B, lam[1:])


@dataclass(frozen=True)
class LineSearch:
    """The accepted step: `index` of its step size (None: none accepted, `X`, `U` unchanged),
    the new iterate and its cost reduction."""

    index: int | None
    X: np.ndarray
    U: np.ndarray
    reduction: float


class Backend(Protocol):
    """One way to run the recursions. A backend instance serves one solve (it may count things:
    `sequential_rollouts`); `limits: (m,)` or None bound the controls of its plans."""

    name: str
    limits: np.ndarray | None
    sequential_rollouts: int  # rollouts done by the plain loop where the backend's own way failed
    fallback: str | None  # set by `BackendChoice.select`: why this is not the backend named

    @classmethod
    def refusal(cls, problem: TrackingProblem, limits: np.ndarray | None) -> str | None:
        """Why this backend cannot solve `problem` with `limits` (not installed, no box-QP form...), or None."""
        ...

    def setup(self, model: Model) -> float:
        """Load what a solve of `model` needs (compiled kernels); the seconds it took (0 when none)."""
        ...

    def gradient(self, expansion: Expansion) -> np.ndarray:
        """`dJ/dU: (N-1, m)` at the expansion's iterate: the adjoint gradient, as `backward` gives it
        (asked first, so that a converged iterate costs no backward pass)."""
        ...

    def backward(self, expansion: Expansion, mu: float, ddp: bool) -> BackwardPass | None:
        """The backward pass at `expansion` with `mu` on `Quu` (DDP's terms with `ddp`), its
        `step` (the linear prediction of the full step) filled; None where `Quu` is not
        positive definite."""
        ...

    def line_search(
        self, problem: TrackingProblem, X: np.ndarray, U: np.ndarray, bp: BackwardPass, alphas: np.ndarray,
        armijo: float, best: bool,
    ) -> LineSearch:  # fmt: skip
        """Roll out `u = U + alpha k + K (x - X)` for the step sizes `alphas: (L,)` and accept by
        `acceptable` (the largest accepted size; with `best` the one reducing J most)."""
        ...

    def closed_loop(
        self, problem: TrackingProblem, x0: np.ndarray, plan_states: np.ndarray, plan_controls: np.ndarray,
        gains: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The model's closed loop of `u_k = plan_controls[k] + gains[k] (x_k - plan_states[k])` from
        `x0: (n,)`: states `(N, n)` and controls `(N-1, m)`."""
        ...

    def dare(self, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The DARE solutions `S: (N, n, n)` of every knot `(A: (N, n, n), B: (N, n, m), Q, R)` and the
        mask `(N,)` of the knots settled (`dare.dare_reduced`; the per-waypoint LQR's gains, which
        check the closed loop where Q is only semidefinite)."""
        ...


class BackendBase:
    """What the backends share: the control limits, the counters, no setup, no refusal."""

    name = ""

    def __init__(self, limits: np.ndarray | None = None):
        self.limits = limits
        self.sequential_rollouts = 0
        self.fallback: str | None = None

    @classmethod
    def refusal(cls, problem: TrackingProblem, limits: np.ndarray | None) -> str | None:
        return None

    def setup(self, model: Model) -> float:
        return 0.0

    def gradient(self, expansion: Expansion) -> np.ndarray:
        return expansion.adjoint[1]

    def dare(self, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return dare_reduced(A, B, Q, R)


def plain_loop(
    step: Callable[[np.ndarray, np.ndarray], np.ndarray],
    x0: np.ndarray,
    plan_states: np.ndarray,
    plan_controls: np.ndarray,
    gains: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The closed loop one step at a time through `step(x, u) -> x+`: states `(N, n)`, controls `(N-1, m)`."""
    N = plan_states.shape[0]
    X, U = np.empty((N, len(x0))), np.empty(plan_controls.shape)
    X[0] = x0
    for k in range(N - 1):
        U[k] = plan_controls[k] + gains[k] @ (X[k] - plan_states[k])
        X[k + 1] = step(X[k], U[k])
    return X, U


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


def linear_step(A: np.ndarray, B: np.ndarray, k: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The full step `(dX: (N, n), dU: (N-1, m))` of the linearized closed loop
    `dx_{j+1} = A_j dx_j + B_j du_j`, `du_j = k_j + K_j dx_j`, `dx_0 = 0` (a blocked scan)."""
    step_X = affine_scan(A + B @ K, np.einsum("kij,kj->ki", B, k), np.zeros(A.shape[1]))
    return step_X, k + np.einsum("kij,kj->ki", K, step_X[:-1])


def faithful(Xs: np.ndarray, X: np.ndarray, alphas: np.ndarray, step_X: np.ndarray) -> np.ndarray:
    """`(L,)`: whether each rollout `Xs: (L, N, n)` of step size `alphas: (L,)` stays within
    `FIDELITY` times its predicted step of the linear prediction `X + alpha dX` (plus the
    round-off of a rollout, `sqrt(eps)` of the states' scale).

    A trust region on the step: far from the optimum the closed loop of a large step can be
    chaotic (its states then depend on the round-off of the machine that rolled it out, and so
    would the iterate); such steps are rejected, whatever their cost, so that every backend
    takes the same steps."""
    with np.errstate(all="ignore"):
        deviation = np.abs(Xs - X - alphas[:, None, None] * step_X).max(axis=(1, 2))
        return deviation <= tolerated(X, alphas, step_X)


def tolerated(X: np.ndarray, alphas: np.ndarray, step_X: np.ndarray) -> np.ndarray:
    """`(L,)`: the largest deviation `faithful` lets a rollout of each step size have."""
    floor = np.sqrt(np.finfo(float).eps) * (1.0 + np.abs(X).max())  # round-off of a rollout: no test below it
    return FIDELITY * alphas * np.abs(step_X).max() + floor


def acceptable(reduction: np.ndarray, alphas: np.ndarray, dV: tuple[float, float], armijo: float) -> np.ndarray:
    """Armijo test of actual against expected reduction `-(alpha dV[0] + alpha^2 dV[1])`, per step size."""
    expected = -(alphas * dV[0] + alphas**2 * dV[1])
    return (reduction > 0.0) & (reduction >= armijo * np.maximum(expected, 0.0))


def one_at_a_time(
    X: np.ndarray,
    U: np.ndarray,
    bp: BackwardPass,
    alphas: np.ndarray,
    armijo: float,
    best: bool,
    roll: Callable[[float, np.ndarray, np.ndarray], bool],
    cost_change: Callable[[np.ndarray, np.ndarray], float],
) -> LineSearch:
    """A line search that rolls out one step size at a time, largest first: `roll(alpha, X_out,
    U_out)` writes the rollout `(N, n)`, `(N-1, m)` and says whether it has one; a rollout is
    judged by `faithful` and its reduction `-cost_change(X_new, U_new)`, and the search stops at
    the first `acceptable` step (with `best` it rolls out every size), then `choose`s."""
    Xs, Us = np.empty((len(alphas), *X.shape)), np.empty((len(alphas), *U.shape))
    reduction = np.full(len(alphas), -np.inf)
    for i, alpha in enumerate(alphas):
        if not roll(float(alpha), Xs[i], Us[i]) or not faithful(Xs[i : i + 1], X, alphas[i : i + 1], bp.step[0])[0]:
            continue
        with np.errstate(all="ignore"):
            change = cost_change(Xs[i], Us[i])
        if np.isfinite(change):
            reduction[i] = -change
        if not best and acceptable(reduction[i : i + 1], alphas[i : i + 1], bp.dV, armijo)[0]:
            break
    return choose(reduction, alphas, bp.dV, armijo, best, Xs, Us, X, U)


def choose(
    reduction: np.ndarray,
    alphas: np.ndarray,
    dV: tuple[float, float],
    armijo: float,
    best: bool,
    Xs: np.ndarray,
    Us: np.ndarray,
    X: np.ndarray,
    U: np.ndarray,
) -> LineSearch:
    """The accepted step among the rollouts `Xs: (L, N, n)`, `Us: (L, N-1, m)` with the cost
    reductions `reduction: (L,)` (-inf where rejected): the largest accepted step size, or with
    `best` the one that reduces J most."""
    accepted = acceptable(reduction, alphas, dV, armijo)
    if not accepted.any():
        return LineSearch(None, X, U, 0.0)
    i = int(np.argmax(np.where(accepted, reduction, -np.inf))) if best else int(np.argmax(accepted))
    return LineSearch(i, Xs[i], Us[i], float(reduction[i]))
