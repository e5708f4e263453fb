"""The stabilizing solutions of the discrete algebraic Riccati equation for many knots at once
(the per-waypoint LQR's gains, `solvers.lqr`): numpy only, below the backends, which may bring a
compiled batch (`dare_reduced(..., batch=)`)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Batch = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""`batch(A: (N, n, n), B: (N, n, m), Q, R) -> (S: (N, n, n), converged: (N,))`, as `dare_batch`."""

DARE_RESIDUAL = 1e-12  # relative DARE residual below which a doubling solution is taken (else scipy's)


def lqr_gains(A: np.ndarray, B: np.ndarray, R: np.ndarray, S: np.ndarray) -> np.ndarray:
    """The LQR gains `K = (R + B'SB)^-1 B'SA: (N, m, n)` of the cost-to-go `S: (N, n, n)` at every knot
    (`A: (N, n, n)`, `B: (N, n, m)`); not finite where `R + B'SB` is singular."""
    with np.errstate(all="ignore"):
        BtS = B.transpose(0, 2, 1) @ S
        return np.linalg.solve(R + BtS @ B, BtS @ A)


def dare_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray) -> np.ndarray:
    """`(N,)`: the DARE residual `A'SA - S - A'SB (R + B'SB)^-1 B'SA + Q` of each knot, max-norm,
    relative to `max|S|`. `A: (N, n, n)`, `B: (N, n, m)`, `S: (N, n, n)`."""
    gain = lqr_gains(A, B, R, S)
    with np.errstate(all="ignore"):  # S may be inf or NaN where the doubling diverged: then no knot is settled
        At = A.transpose(0, 2, 1)
        residual = At @ S @ A - S - At @ S @ B @ gain + Q
        return np.abs(residual).max(axis=(1, 2)) / np.abs(S).max(axis=(1, 2))


DOUBLING_STEPS = 40  # the structured doubling's steps at most
DOUBLING_TOLERANCE = 1e-8  # its relative step below which a knot has stopped


def settled(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray, stopped: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The doubling's solutions `S: (N, n, n)` symmetrized, and the mask `(N,)` of the knots taken:
    those whose doubling `stopped` and whose DARE residual is below `DARE_RESIDUAL` (False where not
    finite). One acceptance rule for every doubling (numpy's here, numba's in `solvers.fast`)."""
    S = 0.5 * (S + S.transpose(0, 2, 1))
    return S, stopped & (dare_residual(A, B, Q, R, S) <= DARE_RESIDUAL)


def dare_batch(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    max_iterations: int = DOUBLING_STEPS,
    tolerance: float = DOUBLING_TOLERANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Stabilizing DARE solutions `S: (N, n, n)` of `(A[k], B[k], Q, R)` for all k at once, by
    the structured doubling algorithm vectorized over k, and the mask `(N,)` of knots where it
    converged.

    SDA converges quadratically to the stabilizing solution when one exists, once the powers of
    the closed loop's slowest mode have become small: a mode near the unit circle (a barely
    weighted state, Q.y = 1e-8) takes ~20 steps to get there, and a small relative step is no
    proof before it. So a knot counts as converged when its step is below `tolerance` and its
    DARE residual below `DARE_RESIDUAL` (`dare_residual`); the others (within `max_iterations`
    steps, or a mode on the unit circle) are left to `dare_gain`.
    """
    N, n, _ = A.shape
    G = B @ np.linalg.solve(R, B.transpose(0, 2, 1))  # B R^-1 B'
    H = np.broadcast_to(Q, (N, n, n)).copy()
    Ak = A.copy()
    S = np.zeros((N, n, n))
    active = np.arange(N)  # knots still iterating; compacted once half of them are done
    pending = np.ones(N, dtype=bool)  # not yet converged, indexed like `active`
    eye = np.eye(n)
    with np.errstate(all="ignore"):
        for _ in range(max_iterations):
            W_inv = np.linalg.inv(eye + G @ H)
            AkT = Ak.transpose(0, 2, 1)
            W_inv_A = W_inv @ Ak
            H_next = H + AkT @ H @ W_inv_A
            G = G + Ak @ W_inv @ G @ AkT
            Ak = Ak @ W_inv_A
            done = pending & (np.abs(H_next - H).max(axis=(1, 2)) <= tolerance * np.abs(H_next).max(axis=(1, 2)))
            S[active[done]] = H_next[done]
            pending &= ~done
            H = H_next
            if not pending.any():
                break
            if pending.sum() < len(active) // 2:
                active, G, H, Ak, pending = active[pending], G[pending], H[pending], Ak[pending], pending[pending]
    stopped = np.ones(N, dtype=bool)
    stopped[active[pending]] = False
    return settled(A, B, Q, R, S, stopped)


def dare_reduced(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, batch: Batch | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """`dare_batch`, with states that feed no other state (zero columns of every `A[k]`, and
    not coupled to the rest by Q) taken out first: their cost-to-go is their Q block.

    For the remaining states `r` and the output-only ones `o` (next `x_o = A_or x_r + B_o u`)
    the DARE on `r` has the extra stage cost `|A_or x_r + B_o u|^2_{Q_oo}`, a cross weight,
    which the substitution `u = v - R'^-1 N' x_r` removes. diffdrive7's `dv, domega` are such
    states: 7 -> 5, and the batched 5x5 inverses cost a third of the 7x7 ones. `batch` solves the
    batch (default `dare_batch`; the numba backend's is compiled).
    """
    batch = dare_batch if batch is None else batch
    N, n, m = B.shape
    out = np.all(A == 0.0, axis=(0, 1))  # states no next state depends on
    rest = ~out
    if not out.any() or np.any(Q[np.ix_(rest, out)] != 0.0):
        return batch(A, B, Q, R)
    Arr, Aor = A[:, rest][:, :, rest], A[:, out][:, :, rest]
    Br, Bo = B[:, rest], B[:, out]
    Qoo = Q[np.ix_(out, out)]
    AorT, BoT = Aor.transpose(0, 2, 1), Bo.transpose(0, 2, 1)
    Q1 = Q[np.ix_(rest, rest)] + AorT @ Qoo @ Aor
    R1 = R + BoT @ Qoo @ Bo
    if not np.allclose(R1, R1[:1]):
        return batch(A, B, Q, R)  # the batched SDA takes one R
    N1 = AorT @ Qoo @ Bo  # cross weight x_r' N1 u
    R1_inv_N1T = np.linalg.solve(R1, N1.transpose(0, 2, 1))
    S_rest, converged = batch(Arr - Br @ R1_inv_N1T, Br, Q1 - N1 @ R1_inv_N1T, R1[0])
    S = np.zeros((N, n, n))
    S[:, rest[:, None] & rest[None, :]] = S_rest.reshape(N, -1)
    S[:, out[:, None] & out[None, :]] = Qoo.ravel()
    return S, converged
