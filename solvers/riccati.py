"""The backward Riccati pass shared by TVLQR and iLQR/DDP.

Along a trajectory `(X, U)` with Jacobians `A: (N-1, n, n)`, `B: (N-1, n, m)` it builds the
quadratic model of the cost-to-go and returns the feedforward `k: (N-1, m)` and feedback
`K: (N-1, m, n)` of the step `du_k = alpha k_k + K_k dx_k`, the expected cost change
`alpha dV[0] + alpha^2 dV[1]`, and, in the same loop, the adjoint gradient `dJ/dU` (exact
when `X` is the rollout of `U`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .boxqp import box_corner
from .problem import CostTerms, TrackingProblem
from .scan import _inverse_spd


@dataclass
class BackwardPass:
    k: np.ndarray  # (N-1, m) feedforward
    K: np.ndarray  # (N-1, m, n) feedback
    dV: tuple[float, float]  # expected change: alpha dV[0] + alpha^2 dV[1]
    gradient: np.ndarray  # (N-1, m) dJ/dU
    step: tuple[np.ndarray, np.ndarray] | None = None  # (dX (N, n), dU (N-1, m)) of an open-loop step


def _inverse_if_positive_definite(M: np.ndarray) -> np.ndarray | None:
    """`M^{-1}` for a symmetric positive definite `M: (m, m)`, else None (`scan._inverse_spd`: closed form for 2x2)."""
    with np.errstate(all="ignore"):
        inverse, ok = _inverse_spd(M)
    return inverse if ok else None


_ASSIGNMENTS: dict[int, np.ndarray] = {}


def box_qp(H: np.ndarray, g: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`argmin 1/2 x'Hx + g'x` subject to `lower <= x <= upper` for a positive definite `H: (m, m)`,
    and the mask of components not at a bound.

    Exact: the minimizer is the best feasible one among the 3^m active-set candidates (each
    component free, at its lower or at its upper bound) — 9 for two controls.
    """
    m = g.shape[0]
    if m == 2:
        return _box_qp_2(H, g, lower, upper)
    if m not in _ASSIGNMENTS:
        _ASSIGNMENTS[m] = np.array(list(itertools.product((0, 1, 2), repeat=m)))
    best, best_value, best_free = None, np.inf, None
    for assignment in _ASSIGNMENTS[m]:
        x = np.where(assignment == 1, lower, np.where(assignment == 2, upper, 0.0))
        if not np.all(np.isfinite(x)):
            continue
        free = assignment == 0
        if free.any():
            fixed = ~free
            rhs = -(g[free] + H[np.ix_(free, fixed)] @ x[fixed])
            x[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
            if np.any(x[free] < lower[free] - 1e-12) or np.any(x[free] > upper[free] + 1e-12):
                continue
        value = 0.5 * x @ H @ x + g @ x
        if value < best_value:
            best, best_value, best_free = x, value, free
    return best, best_free


def _box_qp_2(H, g, lower, upper):
    """`box_qp` for two variables: the unconstrained minimizer if feasible, else `box_corner`."""
    a, b, d = H[0, 0], H[0, 1], H[1, 1]
    det = a * d - b * b
    x0, x1 = (b * g[1] - d * g[0]) / det, (b * g[0] - a * g[1]) / det
    if lower[0] <= x0 <= upper[0] and lower[1] <= x1 <= upper[1]:
        return np.array([x0, x1]), np.array([True, True])
    i, bound, xj = box_corner(H, g, lower, upper)
    j = 1 - i
    x, free = np.empty(2), np.array([False, False])
    x[i], x[j] = bound, xj
    free[j] = lower[j] < xj < upper[j]
    return x, free


def backward_pass(
    problem: TrackingProblem,
    X: np.ndarray,
    U: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    mu: float = 0.0,
    hessians: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    limits: np.ndarray | None = None,
    terms: CostTerms | None = None,
) -> BackwardPass | None:
    """One backward pass at `X: (N, n)`, `U: (N-1, m)`; None where `Quu + mu I` is not
    positive definite.

    `mu` regularizes the control Hessian (Levenberg-Marquardt). `hessians = (fxx, fxu, fuu)`
    from `model.hessians` adds the second-order dynamics terms of DDP weighted by the costates
    (`lam_{k+1} . f_xx` etc.: the exact Newton step of `J(U)`, Pantoja 1988, as `scan`'s pass);
    without them this is the Gauss-Newton (iLQR) pass. `limits: (m,)` bounds the controls,
    `|u_k| <= limits`: each step's `k` solves the box QP (control-limited DDP, Tassa, Mansard &
    Todorov 2014) and the clamped controls get no feedback. `terms`: `problem.cost_terms(X, U)`
    where the caller has them.
    """
    Q, R, Qf = problem.Q, problem.R, problem.Qf
    n, m = Q.shape[0], R.shape[0]
    terms = problem.cost_terms(X, U) if terms is None else terms
    lx_all, lu_all = terms.lx, terms.lu
    Vx = terms.lf.copy()
    Vxx = Qf.copy()
    lam = Vx.copy()
    eye_m = mu * np.eye(m)
    k_ff = np.empty((U.shape[0], m))
    K_fb = np.empty((U.shape[0], m, n))
    gradient = np.empty((U.shape[0], m))
    dV1 = dV2 = 0.0
    if hessians is not None:
        fxx, fxu, fuu = (h.reshape(h.shape[0], h.shape[1], -1) for h in hessians)
    for k in range(U.shape[0] - 1, -1, -1):
        Ak, Bk, lx, lu = A[k], B[k], lx_all[k], lu_all[k]
        AtVxx = Ak.T @ Vxx
        BtVxx = Bk.T @ Vxx
        Qx = lx + Ak.T @ Vx
        Qu = lu + Bk.T @ Vx
        Qxx = Q + AtVxx @ Ak
        Quu = R + BtVxx @ Bk
        Qux = BtVxx @ Ak
        if hessians is not None:  # weighted by the costate: the exact Newton step of J(U) (Pantoja 1988)
            Qxx = Qxx + (lam @ fxx[k]).reshape(n, n)
            Qux = Qux + (lam @ fxu[k]).reshape(n, m).T
            Quu = Quu + (lam @ fuu[k]).reshape(m, m)
        gradient[k] = lu + Bk.T @ lam
        lam = lx + Ak.T @ lam
        Quu = Quu + eye_m  # the subproblem's mu |du|^2 / 2: in the gains and in the value update alike
        Quu_inv = _inverse_if_positive_definite(Quu)
        if Quu_inv is None:
            return None
        if limits is None:
            kk = -Quu_inv @ Qu
            KK = -Quu_inv @ Qux
        else:
            kk, free = box_qp(Quu, Qu, -limits - U[k], limits - U[k])
            KK = np.zeros((m, n))
            if free.any():
                KK[free] = -np.linalg.solve(Quu[np.ix_(free, free)], Qux[free])
        k_ff[k], K_fb[k] = kk, KK
        QuuK = Quu @ KK
        Vx = Qx + KK.T @ (Quu @ kk) + KK.T @ Qu + Qux.T @ kk
        Vxx = Qxx + KK.T @ QuuK + KK.T @ Qux + Qux.T @ KK
        Vxx = 0.5 * (Vxx + Vxx.T)
        dV1 += kk @ Qu
        dV2 += 0.5 * kk @ (Quu @ kk)
    return BackwardPass(k=k_ff, K=K_fb, dV=(float(dV1), float(dV2)), gradient=gradient)
