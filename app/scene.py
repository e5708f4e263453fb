"""The 3D scene: reference path, closed-loop rollouts, iLQR iterates and the robots.

All nodes are created once; a new solution only reassigns their `.points` / `.position` /
`.wxyz` inside `server.atomic()`. z is up; the path lies in the ground plane.
"""

from __future__ import annotations

import numpy as np
import viser

from solvers import ControllerResult

from .controllers import CONTROLLERS, REFERENCE_COLOR

COLORS = {"reference": REFERENCE_COLOR, **{c.key: c.color for c in CONTROLLERS}}
HEIGHTS = {"lqr": 0.02, "ilqr": 0.03, "mpc": 0.04}  # m above the ground, so coinciding lines stay visible
ITERATE_COLOR = (240, 180, 120)
LINE_PX = 3.0
MAX_ITERATES = 12


def hex_color(rgb: tuple[int, int, int]) -> str:
    """`(31, 119, 180)` -> `"#1f77b4"`."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def polyline_segments(xy: np.ndarray, z: float) -> np.ndarray:
    """Line segments `(N-1, 2, 3)` joining the points `xy: (N, 2)` at height `z` (m)."""
    p = np.column_stack([xy, np.full(len(xy), z)]).astype(np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def yaw_quaternion(theta: float) -> np.ndarray:
    """wxyz of a rotation by `theta` (rad) about z."""
    return np.array([np.cos(theta / 2), 0.0, 0.0, np.sin(theta / 2)])


def _add_robot(scene: viser.SceneApi, name: str, color: tuple[int, int, int], opacity: float | None):
    """A differential-drive robot (body, two wheels, caster, heading marker) under `name`."""
    root = scene.add_frame(name, show_axes=False)
    dark = tuple(int(c * 0.45) for c in color)
    scene.add_box(f"{name}/body", color, (0.32, 0.24, 0.10), position=(0.0, 0.0, 0.09), opacity=opacity)
    wheel_axis = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)  # cylinder axis z -> robot y
    for side, y in (("left", 0.15), ("right", -0.15)):
        scene.add_cylinder(
            f"{name}/wheel_{side}", 0.065, 0.04, dark, position=(0.04, y, 0.065), wxyz=wheel_axis, opacity=opacity
        )
    scene.add_icosphere(f"{name}/caster", 0.03, dark, position=(-0.12, 0.0, 0.03), opacity=opacity)
    scene.add_box(f"{name}/heading", (250, 250, 250), (0.14, 0.035, 0.02), position=(0.12, 0.0, 0.15), opacity=opacity)
    return root


class TrackScene:
    """Scene nodes of the dashboard; `show(solution)` and `set_time(t)` update them in place."""

    def __init__(self, server: viser.ViserServer):
        self.server = server
        scene = server.scene
        scene.set_up_direction("+z")
        scene.configure_environment_map(None)  # the default HDRI stalls software WebGL
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        empty = np.zeros((1, 2, 3), np.float32)
        self.grid = scene.add_grid("/grid", 20.0, 20.0, cell_size=0.5, section_size=1.0, shadow_opacity=0.0)
        self.reference = scene.add_line_segments(
            "/reference/path", empty, COLORS["reference"], thickness=2.0, thickness_units="screen"
        )
        self.waypoints = scene.add_point_cloud(
            "/reference/waypoints",
            np.zeros((1, 3), np.float32),
            COLORS["reference"],
            point_size=0.05,
            point_shape="circle",
            precision="float32",
        )
        self.rollouts = {
            name: scene.add_line_segments(
                f"/{name}/rollout", empty, COLORS[name], thickness=LINE_PX, thickness_units="screen", visible=False
            )
            for name in HEIGHTS
        }
        self.bundles = {  # Monte Carlo closed loops, pale
            name: scene.add_line_segments(
                f"/{name}/bundle",
                empty,
                tuple(int(c + (255 - c) * 0.6) for c in COLORS[name]),
                thickness=1.0,
                thickness_units="screen",
                visible=False,
            )
            for name in ("lqr", "ilqr")
        }
        self.iterates = scene.add_line_segments(
            "/ilqr/iterates", empty, ITERATE_COLOR, thickness=1.0, thickness_units="screen", visible=False
        )
        self.robots = {
            "lqr": _add_robot(scene, "/robots/lqr", COLORS["lqr"], None),
            "ilqr": _add_robot(scene, "/robots/ilqr", COLORS["ilqr"], 0.45),
        }
        self.reference_pose = scene.add_frame("/robots/reference", axes_length=0.3, axes_radius=0.012)
        self._states: dict[str, np.ndarray] = {}
        self._reference: np.ndarray | None = None
        self.dt = 0.1

    def show(
        self, reference: np.ndarray, results: dict[str, ControllerResult | None], iterates: list[np.ndarray], dt: float
    ) -> None:
        """Draw a solution: `reference: (N, n)` states, each controller's closed loop, and the
        iLQR iterates (a list of `(N, n)` state arrays)."""
        self._reference, self.dt = reference, dt
        xy = reference[:, :2]
        with self.server.atomic():
            self.reference.points = polyline_segments(xy, 0.005)
            self.waypoints.points = np.column_stack([xy, np.full(len(xy), 0.01)]).astype(np.float32)
            for name, handle in self.rollouts.items():
                result = results.get(name)
                handle.visible = result is not None
                if result is not None:
                    self._states[name] = result.states
                    handle.points = polyline_segments(result.states[:, :2], HEIGHTS[name])
                else:
                    self._states.pop(name, None)
                if name in self.robots:
                    self.robots[name].visible = result is not None
            if iterates:
                chosen = iterates[:: max(1, len(iterates) // MAX_ITERATES)][:MAX_ITERATES]
                self.iterates.points = np.concatenate([polyline_segments(X[:, :2], 0.015) for X in chosen])
            lo, hi = xy.min(axis=0), xy.max(axis=0)
            size = float(np.ceil(max(hi - lo) + 4.0))
            self.grid.position = (float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2), 0.0)
            self.grid.width = self.grid.height = size

    def show_bundles(self, paths: dict[str, np.ndarray] | None) -> None:
        """Draw each controller's Monte Carlo paths `(K, N, 2)`; None hides them."""
        with self.server.atomic():
            for name, handle in self.bundles.items():
                xy = None if paths is None else paths.get(name)
                handle.visible = xy is not None and len(xy) > 0
                if handle.visible:
                    handle.points = np.concatenate([polyline_segments(p, 0.01) for p in xy])

    def set_time(self, t: float) -> int:
        """Move the robots and the reference marker to time `t` (s); returns the knot index."""
        if self._reference is None:
            return 0
        k = int(np.clip(round(t / self.dt), 0, len(self._reference) - 1))
        with self.server.atomic():
            for name, states in self._states.items():
                if name in self.robots and k < len(states):
                    self.robots[name].position = (float(states[k, 0]), float(states[k, 1]), 0.0)
                    self.robots[name].wxyz = yaw_quaternion(float(states[k, 2]))
            self.reference_pose.position = (float(self._reference[k, 0]), float(self._reference[k, 1]), 0.0)
            self.reference_pose.wxyz = yaw_quaternion(float(self._reference[k, 2]))
        return k

    def frame_camera(self, client: viser.ClientHandle) -> None:
        """Point a client's camera at the path from above and behind."""
        if self._reference is None:
            return
        xy = self._reference[:, :2]
        center = (xy.min(axis=0) + xy.max(axis=0)) / 2
        extent = float(max(xy.max(axis=0) - xy.min(axis=0)) + 1.0)
        aim_x = float(center[0] + 0.25 * extent)  # the control panel covers the right of the view
        client.camera.position = (aim_x, float(center[1] - 0.9 * extent), 0.9 * extent)
        client.camera.look_at = (aim_x, float(center[1]), 0.0)
        client.camera.up_direction = (0.0, 0.0, 1.0)
