"""Reference paths: shapes, arc-length resampling, waypoint files and path kinematics.
Pure geometry and timing; knows nothing of models or controllers."""

from .files import load_waypoints, parse_waypoints
from .shapes import (
    SHAPES,
    SPACINGS,
    PathError,
    PathKinematics,
    Shape,
    ShapeParameter,
    check_waypoints,
    kinematics,
    resample,
    waypoints,
)

__all__ = [
    "SHAPES",
    "SPACINGS",
    "PathError",
    "PathKinematics",
    "Shape",
    "ShapeParameter",
    "check_waypoints",
    "kinematics",
    "load_waypoints",
    "parse_waypoints",
    "resample",
    "waypoints",
]
