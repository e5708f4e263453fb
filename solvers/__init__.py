"""Trajectory-tracking solvers for differential-drive robots: models, the tracking problem,
per-waypoint LQR, TVLQR and iLQR/DDP. Knows nothing of the GUI or of config files."""

from .ilqr import ILQROptions, IterationInfo, forward_pass, ilqr, initial_guesses
from .lqr import LQRUndefinedError, dare_gain, linearize, per_waypoint_gains, per_waypoint_lqr, tvlqr
from .models import MODELS, POSE, DiffDrive7, Model, Unicycle3, get_model
from .policy import AffinePolicy, PolicyError, load_policy
from .problem import (
    ControllerResult,
    Plant,
    ProblemError,
    Status,
    TrackingProblem,
    closed_loop,
    cost_gradient,
    rollout,
    tracking_metrics,
    wrap_angle,
)
from .riccati import BackwardPass, backward_pass

__all__ = [
    "MODELS",
    "POSE",
    "AffinePolicy",
    "BackwardPass",
    "ControllerResult",
    "DiffDrive7",
    "ILQROptions",
    "IterationInfo",
    "LQRUndefinedError",
    "Model",
    "Plant",
    "PolicyError",
    "ProblemError",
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
    "rollout",
    "tracking_metrics",
    "tvlqr",
    "wrap_angle",
]
