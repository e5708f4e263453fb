"""The backward Riccati pass shared by TVLQR and iLQR/DDP.

Along a trajectory `(X, U)` with Jacobians `A: (N-1, n, n)`, `B: (N-1, n, m)` it builds the
quadratic model of the cost-to-go and returns the feedforward `k: (N-1, m)` and feedback
`K: (N-1, m, n)` of the step `du_k = alpha k_k + K_k dx_k`, the expected cost change
`alpha dV[0] + alpha^2 dV[1]`, and, in the same loop, the adjoint gradient `dJ/dU` (exact
when `X` is the rollout of `U`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .problem import TrackingProblem


@dataclass
class BackwardPass:
    k: np.ndarray  # (N-1, m) feedforward
    K: np.ndarray  # (N-1, m, n) feedback
    dV: tuple[float, float]  # expected change: alpha dV[0] + alpha^2 dV[1]
    gradient: np.ndarray  # (N-1, m) dJ/dU


def _inverse_if_positive_definite(M: np.ndarray) -> np.ndarray | None:
    """`M^{-1}` for a symmetric positive definite `M`, else None (closed form for 2x2)."""
    if M.shape == (2, 2):
        a, b, d = M[0, 0], M[0, 1], M[1, 1]
        det = a * d - b * b
        if a <= 0.0 or det <= 0.0:
            return None
        return np.array([[d, -b], [-b, a]]) / det
    try:
        L = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return None
    Linv = np.linalg.inv(L)
    return Linv.T @ Linv


def backward_pass(
    problem: TrackingProblem,
    X: np.ndarray,
    U: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    mu: float = 0.0,
    hessians: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> BackwardPass | None:
    """One backward pass at `X: (N, n)`, `U: (N-1, m)`; None where `Quu + mu I` is not
    positive definite.

    `mu` regularizes the control Hessian (Levenberg-Marquardt). `hessians = (fxx, fxu, fuu)`
    from `model.hessians` adds the second-order dynamics terms of DDP (`V_x . f_xx` etc.);
    without them this is the Gauss-Newton (iLQR) pass.
    """
    Q, R, Qf = problem.Q, problem.R, problem.Qf
    n, m = Q.shape[0], R.shape[0]
    dX, dU = X - problem.r, U - problem.ur
    lx_all = dX[:-1] @ Q  # Q symmetric
    lu_all = dU @ R
    Vx = Qf @ dX[-1]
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
        if hessians is not None:
            Qxx = Qxx + (Vx @ fxx[k]).reshape(n, n)
            Qux = Qux + (Vx @ fxu[k]).reshape(n, m).T
            Quu = Quu + (Vx @ fuu[k]).reshape(m, m)
        gradient[k] = lu + Bk.T @ lam
        lam = lx + Ak.T @ lam
        Quu_inv = _inverse_if_positive_definite(Quu + eye_m)
        if Quu_inv is None:
            return None
        kk = -Quu_inv @ Qu
        KK = -Quu_inv @ Qux
        k_ff[k], K_fb[k] = kk, KK
        QuuK = Quu @ KK
        Vx = Qx + KK.T @ (Quu @ kk) + KK.T @ Qu + Qux.T @ kk
        Vxx = Qxx + KK.T @ QuuK + KK.T @ Qux + Qux.T @ KK
        Vxx = 0.5 * (Vxx + Vxx.T)
        dV1 += kk @ Qu
        dV2 += 0.5 * kk @ (Quu @ kk)
    return BackwardPass(k=k_ff, K=K_fb, dV=(float(dV1), float(dV2)), gradient=gradient)
