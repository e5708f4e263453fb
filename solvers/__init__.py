"""Trajectory-tracking solvers for differential-drive robots: models, the tracking problem,
per-waypoint LQR, TVLQR and iLQR/DDP. Knows nothing of the GUI or of config files.

Layers (each imports only those before it): `models`, `problem` (data, cost, derivatives),
`policy` (the robot-side law), `results`; `riccati`, `scan`, `fast` (the recursions);
`backends` (one interface, a registry, `BackendChoice`); `sim` (rollouts and closed loops
through a backend); `lqr`, `ilqr`, `mpc`, `closedloops`, `montecarlo` (the controllers).
"""

from .backends import BackendChoice, forward_pass, registered
from .ilqr import ILQROptions, IterationInfo, ilqr, initial_guesses
from .lqr import LQRUndefinedError, dare_gain, per_waypoint_gains, per_waypoint_lqr, tvlqr
from .models import MODELS, POSE, DiffDrive7, Model, Unicycle3, get_model
from .policy import AffinePolicy, PolicyError, load_policy
from .problem import Plant, ProblemError, Status, TrackingProblem, linearize, tracking_metrics, wrap_angle
from .results import AffineLaw, ControllerResult, ILQRStats, LQRStats, MPCStats, Signal, SolverStats, StartOutcome
from .riccati import BackwardPass, backward_pass
from .sim import closed_loop, cost_gradient, rollout

__all__ = [
    "MODELS",
    "POSE",
    "AffineLaw",
    "AffinePolicy",
    "BackendChoice",
    "BackwardPass",
    "ControllerResult",
    "DiffDrive7",
    "ILQROptions",
    "ILQRStats",
    "IterationInfo",
    "LQRStats",
    "LQRUndefinedError",
    "MPCStats",
    "Model",
    "Plant",
    "PolicyError",
    "ProblemError",
    "Signal",
    "SolverStats",
    "StartOutcome",
    "Status",
    "TrackingProblem",
    "Unicycle3",
    "backward_pass",
    "closed_loop",
    "cost_gradient",
    "dare_gain",
    "forward_pass",
    "get_model",
    "ilqr",
    "initial_guesses",
    "linearize",
    "load_policy",
    "per_waypoint_gains",
    "per_waypoint_lqr",
    "registered",
    "rollout",
    "tracking_metrics",
    "tvlqr",
    "wrap_angle",
]
