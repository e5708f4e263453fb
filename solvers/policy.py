"""The exported controller on the robot: an affine gain schedule and its loaders.

A tuned controller is the plan and its time-varying gains (`tracktune export` writes them as
JSON, CSV, NumPy `.npz` or a C header, schema `tracktune.policy/1`). The law at knot k is

    u_k = plan_controls[k] + gains[k] @ (x_k - plan_states[k])

not clamped (the `limits` are the drive's: it saturates what it is sent, after its delay, lag and
noise, as the simulated plant does; a clamp here would change the loop wherever lag or noise acts
on a command beyond them), with the heading entry of `x_k - plan_states[k]` wrapped to [-pi, pi) (`wrap_heading_error`:
the robot may report its heading wrapped while the plan's is unwrapped), and `k` past the end
holding the last knot (k = N-2). Inside [-pi, pi) the wrap is the identity to the last bit, so
the law equals the solvers' closed loop (`solvers.sim.closed_loop`, plain differences)
whenever the robot stays within pi of the plan's heading.

The knot is picked by time (`control_at_time`: knot k holds for t in [k dt, (k+1) dt)) or by
the path (`control_on_path`: the nearest plan point ahead of the robot, for a robot running late
or early). This module is what a robot's Python node needs: numpy only.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA = "tracktune.policy/1"
LAW = (
    "u_k = plan_controls[k] + gains[k] @ (x_k - plan_states[k]), sent as it is (limits, when not null, are "
    "the drive's: it saturates there, as the simulated plant does after its delay, lag and noise); the heading "
    "entry of x_k - plan_states[k] is wrapped to [-pi, pi); k past the end (k > N-2) holds the last knot N-2, "
    "k < 0 the first"
)
HEADING_NOTE = (
    "the heading entry (state index heading.index) of x_k - plan_states[k] is wrapped to [-pi, pi) as "
    "d - 2 pi floor((d + pi) / (2 pi)): the identity inside that range, so a robot may report its heading "
    "wrapped or unwrapped"
)
LIMIT_NAMES = ("v_max", "omega_max")  # |u[0]| <= v_max m/s, |u[1]| <= omega_max rad/s
TWO_PI = 2.0 * math.pi
TIME_TOLERANCE = 1e-9  # of a period: t = k dt computed in floating point still selects knot k
PATH_WINDOW = 20  # knots searched ahead of the last one by the path-indexed lookup


class PolicyError(ValueError):
    """A policy file or array that does not hold a valid gain schedule; names the field."""


def wrap_heading_error(d: np.ndarray | float) -> np.ndarray | float:
    """`d` wrapped to [-pi, pi) as `d - 2 pi floor((d + pi) / (2 pi))`: exactly `d` inside the
    range (unlike `solvers.wrap_angle`'s modulo, which rounds), and the same operations as the C
    header's, so every format computes the same control to the last bit."""
    return d - TWO_PI * np.floor((d + math.pi) / TWO_PI)


def csv_columns(state_names: tuple[str, ...], control_names: tuple[str, ...]) -> list[str]:
    """The CSV header: `k`, `t`, the plan state by state name, the plan control as `u_<name>`
    (diffdrive7 has states called v and omega too), the gains row-major as `K_<control>_<state>`."""
    gains = [f"K_{c}_{s}" for c in control_names for s in state_names]
    return ["k", "t", *state_names, *(f"u_{c}" for c in control_names), *gains]


@dataclass(frozen=True)
class AffinePolicy:
    """A time-varying affine state feedback along a plan.

    `plan_states: (N, n)`, `plan_controls: (N-1, m)`, `gains: (N-1, m, n)`, `dt`: s per knot;
    `limits: (m,)` the drive's symmetric bounds |u_i| <= limits[i] (m/s, rad/s) or None (the law
    does not clamp: the drive saturates); `heading_index`: the state entry whose difference is
    wrapped (None: no wrap). Arrays are copied read-only. The state `x` given to `control` is the
    model's: for diffdrive7, after the pose, the speeds run in the last period (v m/s, omega rad/s:
    the robot's measured ones) and their change from the period before.
    """

    plan_states: np.ndarray
    plan_controls: np.ndarray
    gains: np.ndarray
    dt: float
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    limits: np.ndarray | None = None
    heading_index: int | None = 2
    model: str = ""
    controller: str = ""

    def __post_init__(self):
        X, U, K = (np.array(a, dtype=float) for a in (self.plan_states, self.plan_controls, self.gains))
        if X.ndim != 2 or X.shape[0] < 2:
            raise PolicyError(f"plan_states: expected shape (N, n) with N >= 2, got {X.shape}")
        N, n = X.shape
        m = len(self.control_names)
        checks = (
            ("plan_controls", U, (N - 1, m)),
            ("gains", K, (N - 1, m, n)),
        )
        for name, arr, shape in checks:
            if arr.shape != shape:
                raise PolicyError(f"{name}: expected shape {shape}, got {arr.shape}")
        if len(self.state_names) != n:
            raise PolicyError(f"state_names: expected {n} names, got {len(self.state_names)}")
        for name, arr in (("plan_states", X), ("plan_controls", U), ("gains", K)):
            if not np.all(np.isfinite(arr)):
                raise PolicyError(f"{name}: contains NaN or infinite values")
        if not (math.isfinite(self.dt) and self.dt > 0.0):
            raise PolicyError(f"dt: must be a positive time step in s, got {self.dt!r}")
        if self.heading_index is not None and not 0 <= self.heading_index < n:
            raise PolicyError(f"heading_index: {self.heading_index} is not a state index 0..{n - 1}")
        limits = None
        if self.limits is not None:
            limits = np.array(self.limits, dtype=float)
            if limits.shape != (m,) or not np.all(limits > 0.0):
                raise PolicyError(f"limits: expected {m} positive bounds, got {self.limits!r}")
            limits.flags.writeable = False
        for arr in (X, U, K):
            arr.flags.writeable = False
        object.__setattr__(self, "plan_states", X)
        object.__setattr__(self, "plan_controls", U)
        object.__setattr__(self, "gains", K)
        object.__setattr__(self, "limits", limits)
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "control_names", tuple(self.control_names))

    @property
    def N(self) -> int:
        """Number of knots (plan states); the schedule has N-1 control knots 0..N-2."""
        return self.plan_states.shape[0]

    @property
    def duration(self) -> float:
        """The plan's length in s: (N-1) dt."""
        return (self.N - 1) * self.dt

    def knot(self, k: int) -> int:
        """The control knot that serves step `k`: k clamped to 0..N-2 (past the end holds the last)."""
        return min(max(int(k), 0), self.N - 2)

    def control(self, k: int, x: np.ndarray) -> np.ndarray:
        """The control `(m,)` at step `k` for the measured state `x: (n,)`."""
        k = self.knot(k)
        dx = np.asarray(x, dtype=float) - self.plan_states[k]
        if self.heading_index is not None:
            dx[self.heading_index] = wrap_heading_error(dx[self.heading_index])
        u = self.plan_controls[k] + self.gains[k] @ dx
        return u  # not clamped: the drive saturates at `limits` (module docstring)

    def knot_at_time(self, t: float) -> int:
        """The knot of time `t` (s since the start): k = floor(t / dt) (zero-order hold), clamped."""
        return self.knot(math.floor(t / self.dt + TIME_TOLERANCE))

    def control_at_time(self, t: float, x: np.ndarray) -> np.ndarray:
        """The control `(m,)` at time `t` (s) for the state `x: (n,)`."""
        return self.control(self.knot_at_time(t), x)

    def knot_ahead(self, x: np.ndarray, start: int = 0, window: int = PATH_WINDOW) -> int:
        """The path-indexed knot: among the control knots `start .. start + window`, the nearest
        plan position (states x, y) that is not behind the robot, i.e. `(p_k - p) . (p_{k+1} - p_k) >= 0`
        for the robot's position `p`; the window's last knot if the robot is past them all.

        Pass the knot returned last time as `start`, so the lookup only moves forward and a path
        that crosses itself is not short-cut.
        """
        start = self.knot(start)
        stop = min(start + max(int(window), 0), self.N - 2) + 1
        ix, iy = self.state_names.index("x"), self.state_names.index("y")
        points = self.plan_states[start : stop + 1][:, [ix, iy]]
        position = np.array([x[ix], x[iy]], dtype=float)
        offsets = points[: stop - start] - position
        tangents = np.diff(points, axis=0)
        ahead = np.einsum("ki,ki->k", offsets, tangents) >= 0.0
        if not ahead.any():
            return stop - 1
        distances = np.where(ahead, np.hypot(offsets[:, 0], offsets[:, 1]), np.inf)
        return start + int(np.argmin(distances))

    def control_on_path(self, x: np.ndarray, start: int = 0, window: int = PATH_WINDOW) -> tuple[int, np.ndarray]:
        """The path-indexed control: `(k, u)` with `k = knot_ahead(x, start, window)` (keep it as
        the next call's `start`) and `u = control(k, x)`."""
        k = self.knot_ahead(x, start, window)
        return k, self.control(k, x)


# ---------------------------------------------------------------- loaders (one per format)


def _from_fields(fields: dict, source: str) -> AffinePolicy:
    """A policy from the fields every loader gathers; errors name the file and the field."""
    try:
        limits = fields.get("limits")
        policy = AffinePolicy(
            plan_states=fields["plan_states"],
            plan_controls=fields["plan_controls"],
            gains=fields["gains"],
            dt=float(fields["dt"]),
            state_names=tuple(fields["state_names"]),
            control_names=tuple(fields["control_names"]),
            limits=None if limits is None else [float(limits[name]) for name in LIMIT_NAMES],
            heading_index=fields.get("heading_index"),
            model=str(fields.get("model", "")),
            controller=str(fields.get("controller", "")),
        )
    except KeyError as exc:
        raise PolicyError(f"{source}: missing field {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise PolicyError(f"{source}: {exc}") from None
    return policy


def _check_schema(schema: object, source: str) -> None:
    if schema != SCHEMA:
        raise PolicyError(f"{source}: schema is {schema!r}, expected {SCHEMA!r}")


def policy_from_json(text: str, source: str = "json") -> AffinePolicy:
    """A policy from a `tracktune.policy/1` JSON document."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PolicyError(f"{source}: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise PolicyError(f"{source}: expected a JSON object")
    _check_schema(doc.get("schema"), source)
    model, heading = doc.get("model") or {}, doc.get("heading") or {}
    fields = {key: doc[key] for key in ("plan_states", "plan_controls", "gains", "dt", "limits") if key in doc}
    fields |= {
        "state_names": model.get("state", ()),
        "control_names": model.get("control", ()),
        "model": model.get("name", ""),
        "controller": doc.get("controller", ""),
        "heading_index": heading.get("index") if heading.get("wrap") else None,
    }
    return _from_fields(fields, source)


def policy_from_npz(data: bytes, source: str = "npz") -> AffinePolicy:
    """A policy from the `.npz` archive (the JSON's arrays; `limits` shape (2,) or (0,) for none,
    `heading_index` -1 for no wrap)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (OSError, ValueError) as exc:
        raise PolicyError(f"{source}: not a NumPy .npz archive ({exc})") from None
    _check_schema(str(arrays.get("schema", "")), source)
    fields = dict(arrays)
    limits = arrays.get("limits", np.empty(0))
    fields["limits"] = dict(zip(LIMIT_NAMES, limits.tolist(), strict=True)) if limits.size else None
    fields["state_names"] = [str(s) for s in arrays.get("state_names", [])]
    fields["control_names"] = [str(s) for s in arrays.get("control_names", [])]
    index = int(arrays.get("heading_index", -1))
    fields["heading_index"] = None if index < 0 else index
    return _from_fields(fields, source)


def policy_from_csv(text: str, source: str = "csv") -> AffinePolicy:
    """A policy from the CSV: `# key: value` lines (schema, model, controller, dt, limits,
    heading_index, final_plan_state) above the header row, then one row per knot 0..N-2."""
    lines = text.splitlines()
    meta: dict[str, str] = {}
    body = []
    for line in lines:
        if line.startswith("#"):
            key, _, value = line[1:].partition(":")
            meta[key.strip()] = value.strip()
        elif line.strip():
            body.append(line)
    _check_schema(meta.get("schema"), source)
    if len(body) < 2:
        raise PolicyError(f"{source}: expected a header row and at least one knot row")
    header = next(csv.reader([body[0]]))
    try:
        state_names = tuple(meta["states"].split())
        control_names = tuple(meta["controls"].split())
        expected = csv_columns(state_names, control_names)
        if header != expected:
            raise PolicyError(f"{source}: header is {header[:6]}..., expected {expected[:6]}...")
        table = np.array([[float(v) for v in row] for row in csv.reader(body[1:])])
        n, m = len(state_names), len(control_names)
        if table.shape[1] != len(expected):
            raise PolicyError(f"{source}: rows have {table.shape[1]} columns, expected {len(expected)}")
        final = np.array([float(v) for v in meta["final_plan_state"].split()])
        limits = meta.get("limits", "null")  # "v_max=2.0 omega_max=1.5" or "null"
        fields = {
            "plan_states": np.vstack([table[:, 2 : 2 + n], final[None, :]]),
            "plan_controls": table[:, 2 + n : 2 + n + m],
            "gains": table[:, 2 + n + m :].reshape(-1, m, n),
            "dt": float(meta["dt"]),
            "state_names": state_names,
            "control_names": control_names,
            "limits": None if limits == "null" else dict(item.split("=") for item in limits.split()),
            "heading_index": None if meta.get("heading_index", "none") == "none" else int(meta["heading_index"]),
            "model": meta.get("model", ""),
            "controller": meta.get("controller", ""),
        }
    except KeyError as exc:
        raise PolicyError(f"{source}: missing '# {exc.args[0]}:' line") from None
    except ValueError as exc:
        raise PolicyError(f"{source}: {exc}") from None
    return _from_fields(fields, source)


C_PREFIX = "tracktune_"  # the C header's names: tracktune_plan_states, TRACKTUNE_DT, ...
_C_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def policy_from_c_header(text: str, source: str = "c") -> AffinePolicy:
    """A policy from the generated C header (its `#define`s and `static const double` arrays)."""
    lines = re.findall(r"^#define[ \t]+TRACKTUNE_(\w+)[ \t]+([^\n]*)$", text, flags=re.MULTILINE)
    defines = {key: re.sub(r"/\*.*?\*/", "", value).strip() for key, value in lines}
    _check_schema(defines.get("SCHEMA", "").strip('"'), source)

    def array(name: str) -> np.ndarray:
        match = re.search(rf"static const double {C_PREFIX}{name}\b[^=]*=\s*\{{(.*?)\}};", text, flags=re.DOTALL)
        if match is None:
            raise PolicyError(f"{source}: missing array {C_PREFIX}{name}")
        return np.array([float(v) for v in _C_NUMBER.findall(match.group(1))])

    try:
        N, n, m = (int(defines[key]) for key in ("N_KNOTS", "NX", "NU"))
        has_limits = int(defines["HAS_LIMITS"]) == 1
        fields = {
            "plan_states": array("plan_states").reshape(N, n),
            "plan_controls": array("plan_controls").reshape(N - 1, m),
            "gains": array("gains").reshape(N - 1, m, n),
            "dt": float(defines["DT"]),
            "state_names": tuple(defines["STATE_NAMES"].strip('"').split(",")),
            "control_names": tuple(defines["CONTROL_NAMES"].strip('"').split(",")),
            "limits": {name: float(defines[name.upper()]) for name in LIMIT_NAMES} if has_limits else None,
            "heading_index": int(defines["HEADING_INDEX"]) if int(defines["HEADING_INDEX"]) >= 0 else None,
            "model": defines.get("MODEL", "").strip('"'),
            "controller": defines.get("CONTROLLER", "").strip('"'),
        }
    except KeyError as exc:
        raise PolicyError(f"{source}: missing #define TRACKTUNE_{exc.args[0]}") from None
    except ValueError as exc:
        raise PolicyError(f"{source}: {exc}") from None
    return _from_fields(fields, source)


LOADERS = {".json": policy_from_json, ".csv": policy_from_csv, ".npz": policy_from_npz, ".h": policy_from_c_header}


def load_policy(path: str | Path) -> AffinePolicy:
    """The policy in a file written by `tracktune export`, by its suffix (.json, .csv, .npz, .h)."""
    path = Path(path)
    loader = LOADERS.get(path.suffix.lower())
    if loader is None:
        raise PolicyError(f"{path}: unknown policy format {path.suffix!r}; allowed: {', '.join(LOADERS)}")
    data = path.read_bytes()
    return loader(data if loader is policy_from_npz else data.decode("utf-8"), str(path))
