"""The recursions in plain numpy, one knot at a time (`riccati.backward_pass`), all step sizes
rolled out at once, and the closed loop as a plain loop. Serves every request."""

from __future__ import annotations

import numpy as np

from ..problem import TrackingProblem
from ..riccati import BackwardPass, backward_pass
from .base import BackendBase, Expansion, LineSearch, choose, faithful, forward_pass, linear_step, plain_loop


class NumpyBackend(BackendBase):
    """`riccati.backward_pass` (box-QP with limits, any number of controls) and the batched
    `forward_pass`."""

    name = "numpy"

    def backward(self, expansion: Expansion, mu: float, ddp: bool) -> BackwardPass | None:
        e = expansion
        bp = backward_pass(e.problem, e.X, e.U, e.A, e.B, mu, e.hessians if ddp else None, self.limits, e.terms)
        if bp is not None:
            bp.step = linear_step(e.A, e.B, bp.k, bp.K)
        return bp

    def line_search(
        self, problem: TrackingProblem, X: np.ndarray, U: np.ndarray, bp: BackwardPass, alphas: np.ndarray,
        armijo: float, best: bool,
    ) -> LineSearch:  # fmt: skip
        Xs, Us, costs = forward_pass(problem, X, U, bp.k, bp.K, alphas, self.limits)
        with np.errstate(all="ignore"):
            reduction = np.where(np.isfinite(costs), -problem.cost_change(X, U, Xs, Us), -np.inf)
        reduction = np.where(faithful(Xs, X, alphas, bp.step[0]), reduction, -np.inf)
        return choose(reduction, alphas, bp.dV, armijo, best, Xs, Us, X, U)

    def closed_loop(
        self, problem: TrackingProblem, x0: np.ndarray, plan_states: np.ndarray, plan_controls: np.ndarray,
        gains: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        return plain_loop(problem.step, x0, plan_states, plan_controls, gains)
