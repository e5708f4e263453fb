"""Every pass vectorized over the horizon (`solvers.scan`), for long horizons in plain numpy."""

from __future__ import annotations

import numpy as np

from .. import scan
from ..problem import TrackingProblem
from ..riccati import BackwardPass
from .base import (
    BackendBase,
    Expansion,
    LineSearch,
    linear_step,
    one_at_a_time,
    plain_loop,
    tolerated,
)

CLOSED_LOOP_TOLERANCE = 1e-15  # of the state scale: a few round-offs (the line search's rollouts stop at 1e-13)
# Closed loops of fewer steps are rolled out by the scalar loop (`scan.closed_loop_steps`, about 2-3 us a
# step) rather than by Newton (2-3 Newton iterations of a few blocked scans each): measured faster below
# about 110 steps with `unicycle3` and 70 with `diffdrive7`.
PLAIN_LOOP_STEPS = 80


class ParallelBackend(BackendBase):
    """The backward pass is the same Riccati recursion, by blocks (`scan.riccati_scan`), with the
    adjoint gradient from `scan.costates`. The forward pass is iLQR's closed loop
    `u = U + alpha k + K (x - X)`, rolled out by Newton's method on the whole trajectory
    (`scan.faithful_rollout`, started from the linearized prediction); where that does not
    converge (large steps, far from the optimum) by the plain loop (counted in
    `sequential_rollouts`): the same rollout either way. Below `PLAIN_LOOP_STEPS` steps every closed
    loop is the plain loop in scalar arithmetic (`scan.closed_loop_steps`), the faster way there.
    A rollout is given up as soon as a state of it leaves the trust region (`faithful`), which
    rejects it whatever the rest. With `ddp` the second-order dynamics terms are weighted by the
    costates, as in the sequential passes (Pantoja's exact Newton step of `J(U)`). `mu` adds
    `mu |du|^2 / 2` to the subproblem, as theirs do. No box-QP form: refuses limits.
    """

    name = "parallel"

    def __init__(self, limits: np.ndarray | None = None):
        if limits is not None:
            raise ValueError(f"ilqr.backend: 'parallel' {self.refusal(None, limits)}")
        super().__init__()
        self._expansion: tuple = (None, None)  # ((expansion, ddp), LQ data): reused while mu is raised

    @classmethod
    def refusal(cls, problem: TrackingProblem | None, limits: np.ndarray | None) -> str | None:
        return None if limits is None else "has no control-limited (box-QP) form: use 'numpy' or 'numba'"

    def _lq_data(self, expansion: Expansion, ddp: bool):
        """The subproblem's data at the expansion: costs `lx, lu`, Hessians `lxx, lux, luu`, the adjoint gradient."""
        cached_key, cached = self._expansion
        if cached_key is not None and cached_key[0] is expansion and cached_key[1] == ddp:
            return cached
        problem, B, terms = expansion.problem, expansion.B, expansion.terms
        T, n, m = B.shape
        lam, gradient = expansion.adjoint
        lxx = np.broadcast_to(problem.Q, (T, n, n))
        lux = np.zeros((T, m, n))
        luu = np.broadcast_to(problem.R, (T, m, m))
        if ddp:  # second-order terms of the Lagrangian, lam_{k+1} . f_k''
            hxx, lux, huu = problem.model.hessian_terms(expansion.X[:-1], expansion.U, problem.dt, lam[1:])
            lxx, luu = lxx + hxx, luu + huu
        data = (terms.lx, terms.lu, lxx, lux, luu, gradient, terms.lf)
        self._expansion = ((expansion, ddp), data)
        return data

    def backward(self, expansion: Expansion, mu: float, ddp: bool) -> BackwardPass | None:
        problem, A, B = expansion.problem, expansion.A, expansion.B
        n, m = B.shape[1:]
        lx, lu, lxx, lux, luu, gradient, pf = self._lq_data(expansion, ddp)
        luu = luu + mu * np.eye(m)  # the subproblem's mu |du|^2 / 2, as in the sequential passes
        lq = scan.riccati_scan(A, B, lxx, lux, luu, lx, lu, problem.Qf, pf)
        if lq is None:
            return None
        step_X, step_U = linear_step(A, B, lq.k, lq.K)
        curvature = (
            np.sum((step_X[:-1, None, :] @ lxx)[:, 0] * step_X[:-1])  # a matmul: half the einsum's time
            + 2.0 * np.einsum("ki,kij,kj->", step_U, lux, step_X[:-1])
            + np.einsum("ki,kij,kj->", step_U, luu, step_U)
            + step_X[-1] @ problem.Qf @ step_X[-1]
        )
        dV = (float(np.sum(gradient * step_U)), 0.5 * float(curvature))
        return BackwardPass(lq.k, lq.K, dV, gradient, step=(step_X, step_U))

    def line_search(
        self, problem: TrackingProblem, X: np.ndarray, U: np.ndarray, bp: BackwardPass, alphas: np.ndarray,
        armijo: float, best: bool,
    ) -> LineSearch:  # fmt: skip
        """Closed-loop rollouts by Newton (the plain loop where that diverges, and below
        `PLAIN_LOOP_STEPS` steps), largest step size first (all of them with `best`)."""
        step_X = bp.step[0]

        def roll(alpha: float, X_out: np.ndarray, U_out: np.ndarray) -> bool:
            guess = X + alpha * step_X  # the linearized prediction
            surely = 1.001 * tolerated(X, np.array([alpha]), step_X)[0]  # beyond it surely not `faithful`
            args = (problem.model, problem.dt, problem.x0, X, U, bp.K, alpha * bp.k, guess, surely)
            if len(U) < PLAIN_LOOP_STEPS:
                rolled = scan.closed_loop_steps(*args)
            else:
                rolled, plain = scan.faithful_rollout(*args)
                self.sequential_rollouts += plain  # Newton did not converge (a large step far from the optimum)
            if rolled is not None:
                X_out[:], U_out[:] = rolled
            return rolled is not None

        def cost_change(X_new: np.ndarray, U_new: np.ndarray) -> float:
            return problem.cost_change(X, U, X_new, U_new)

        return one_at_a_time(X, U, bp, alphas, armijo, best, roll, cost_change)

    def closed_loop(
        self, problem: TrackingProblem, x0: np.ndarray, plan_states: np.ndarray, plan_controls: np.ndarray,
        gains: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Newton on the trajectory (`scan.closed_loop_scan`, started from `plan_states`) until every
        step's defect is within `CLOSED_LOOP_TOLERANCE` of the state scale (the states then follow
        the model to round-off, as the plain loop's do), or where it does not get there (and below
        `PLAIN_LOOP_STEPS` steps) the plain loop."""
        if len(plan_controls) < PLAIN_LOOP_STEPS:
            zeros = np.zeros(plan_controls.shape)
            rolled = scan.closed_loop_steps(problem.model, problem.dt, x0, plan_states, plan_controls, gains, zeros,
                                            plan_states, np.inf)  # fmt: skip
            return rolled if rolled is not None else plain_loop(problem.step, x0, plan_states, plan_controls, gains)
        rolled = scan.closed_loop_scan(
            problem.model, problem.dt, x0, plan_states, plan_controls, gains, tolerance=CLOSED_LOOP_TOLERANCE
        )
        if rolled is not None:
            return rolled
        return plain_loop(problem.step, x0, plan_states, plan_controls, gains)
