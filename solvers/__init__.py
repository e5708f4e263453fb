"""Trajectory-tracking solvers for differential-drive robots: models, the tracking problem,
per-waypoint LQR, TVLQR and iLQR/DDP. Knows nothing of the GUI or of config files.

Layers, each module importing only modules listed before it (tests/test_layers.py checks it):
`models`, `policy` (the robot-side law), `boxqp`, `dare` (leaves); `problem` (data, cost,
derivatives, the `Plant` type), `plants` (the plant a closed loop runs on), `results`; `scan`,
`fast`, `riccati` (the recursions); `backends` (one interface, a registry, `BackendChoice`);
`sim` (rollouts and closed loops through a backend); `lqr`, `starts`, `ilqr`, `mpc`,
`closedloops_kernel`, `closedloops`, `montecarlo` (the controllers and their closed loops).

A closed loop on a plant: `plant=plants.Plant(model, dt, PlantSpec(...))`, of type `Plant`.
"""

from .backends import BackendChoice, forward_pass, registered
from .ilqr import ILQROptions, IterationInfo, ilqr, initial_guesses
from .lqr import LQRUndefinedError, dare_gain, per_waypoint_gains, per_waypoint_lqr, tvlqr
from .models import MODELS, POSE, DiffDrive7, Model, Unicycle3, get_model
from .plants import PlantSpec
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
    "PlantSpec",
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
