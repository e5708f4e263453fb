"""Reference paths: shapes, arc-length resampling, waypoint files, and path kinematics."""
