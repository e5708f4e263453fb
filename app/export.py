"""`tracktune export`: one solved controller as a gain schedule for the robot (`tracktune.policy/1`).

The formats (JSON, CSV, NumPy `.npz`, a C99 header) hold the same plan, gains, limits and heading
rule; `solvers.policy` reads them all back and runs the law (`solvers.policy.LAW`). The CLI and
the dashboard call `render_policy`.
"""

from __future__ import annotations

import io
import json

import numpy as np

from solvers.policy import C_PREFIX, HEADING_NOTE, LAW, LIMIT_NAMES, SCHEMA, AffinePolicy, csv_columns

from .config import ConfigError
from .controllers import CONTROLLERS as ALL_CONTROLLERS
from .session import Solution, plant_spec

FORMATS = {"json": ".json", "csv": ".csv", "npz": ".npz", "c": ".h"}
CONTROLLERS = tuple(c.key for c in ALL_CONTROLLERS)
LOOKUP_NOTE = (
    "by time: knot k = floor(t / dt) serves t in [k dt, (k+1) dt); or by path (solvers.policy."
    "AffinePolicy.control_on_path): the nearest plan point ahead of the robot"
)
MPC_DISABLED = "mpc.enabled is false (set it, e.g. --set mpc.enabled=true)"
"""Why there is no MPC to export or tune: it runs only with `mpc.enabled`."""
MPC_NOTE = (
    "MPC's feedback is its re-solve every period, which no gain schedule holds: this is the MPC closed "
    "loop as an open-loop schedule (zero gains); it reproduces the MPC run only from the same x0"
)


def controller_policy(solution: Solution, controller: str) -> AffinePolicy:
    """The law the closed loop of `controller` ("ilqr", "lqr" or "mpc") ran: its plan and gains,
    the plant's limits (None when `plant.limits.enabled` is false) and the heading wrap.
    `ConfigError` (key "controller") when that controller was not run or has no valid plan."""
    if controller not in CONTROLLERS:
        raise ConfigError([("controller", f"{controller!r} is not one of {', '.join(CONTROLLERS)}")])
    result = solution.controllers().get(controller)
    if result is None:
        reason = (
            f"mpc was not run: {MPC_DISABLED}"
            if controller == "mpc"
            else f"lqr is undefined ({solution.lqr_error})"
        )
        raise ConfigError([("controller", reason)])
    if result.status == "failed":
        raise ConfigError([("controller", f"{controller} failed ({result.reason or 'no plan'}): no plan")])
    problem = solution.scenario.problem
    model = problem.model
    limits = plant_spec(solution.scenario.config).limits
    return result.law.policy(
        dt=problem.dt,
        state_names=model.state_names,
        control_names=model.control_names,
        limits=None if np.all(np.isinf(limits)) else limits,
        heading_index=model.state_names.index("theta"),
        model=model.name,
        controller=controller,
    )


def _limits_dict(policy: AffinePolicy) -> dict[str, float] | None:
    return None if policy.limits is None else dict(zip(LIMIT_NAMES, map(float, policy.limits), strict=True))


def policy_json(policy: AffinePolicy, config: dict, status: str = "") -> dict:
    """The `tracktune.policy/1` document; `config` is the resolved config it came from."""
    doc = {
        "schema": SCHEMA,
        "controller": policy.controller,
        "status": status,
        "model": {"name": policy.model, "state": list(policy.state_names), "control": list(policy.control_names)},
        "dt": policy.dt,
        "knots": policy.N,
        "law": LAW,
        "heading": {"index": policy.heading_index, "wrap": policy.heading_index is not None, "note": HEADING_NOTE},
        "limits": _limits_dict(policy),
        "lookup": LOOKUP_NOTE,
        "plan_states": policy.plan_states.tolist(),
        "plan_controls": policy.plan_controls.tolist(),
        "gains": policy.gains.tolist(),
        "config": config,
    }
    if policy.controller == "mpc":
        doc["note"] = MPC_NOTE
    return doc


def _num(value: float) -> str:
    """The shortest text that reads back as the same double (valid in CSV and C)."""
    return repr(float(value))


def policy_csv(policy: AffinePolicy) -> str:
    """`# key: value` lines, the header row (`solvers.policy.csv_columns`), one row per knot 0..N-2."""
    limits = _limits_dict(policy)
    meta = {
        "schema": SCHEMA,
        "controller": policy.controller,
        "model": policy.model,
        "states": " ".join(policy.state_names),
        "controls": " ".join(policy.control_names),
        "dt": _num(policy.dt),
        "law": LAW,
        "limits": "null" if limits is None else " ".join(f"{k}={_num(v)}" for k, v in limits.items()),
        "heading_index": "none" if policy.heading_index is None else str(policy.heading_index),
        "final_plan_state": " ".join(map(_num, policy.plan_states[-1])),
    }
    if policy.controller == "mpc":
        meta["note"] = MPC_NOTE
    lines = [f"# {key}: {value}" for key, value in meta.items()]
    lines.append(",".join(csv_columns(policy.state_names, policy.control_names)))
    for k in range(policy.N - 1):
        values = [k * policy.dt, *policy.plan_states[k], *policy.plan_controls[k], *policy.gains[k].ravel()]
        lines.append(",".join([str(k), *map(_num, values)]))
    return "\n".join(lines) + "\n"


def policy_npz(policy: AffinePolicy, config: dict) -> bytes:
    """The JSON's arrays in a NumPy archive (`limits`: (2,) or (0,) for none; `heading_index`
    -1 for no wrap; `config`: the config as JSON text). Loads with `allow_pickle=False`."""
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        schema=np.array(SCHEMA),
        controller=np.array(policy.controller),
        model=np.array(policy.model),
        state_names=np.array(policy.state_names),
        control_names=np.array(policy.control_names),
        dt=np.array(policy.dt),
        plan_states=policy.plan_states,
        plan_controls=policy.plan_controls,
        gains=policy.gains,
        limits=np.empty(0) if policy.limits is None else policy.limits,
        heading_index=np.array(-1 if policy.heading_index is None else policy.heading_index),
        law=np.array(LAW),
        config=np.array(json.dumps(config)),
    )
    return buffer.getvalue()


def _c_array(values: np.ndarray, indent: str = "    ") -> str:
    """A nested C initializer of `values`, one innermost row per line."""
    if values.ndim == 1:
        return "{" + ", ".join(map(_num, values)) + "}"
    inner = [_c_array(row, indent + "    ") for row in values]
    return "{\n" + indent + (",\n" + indent).join(inner) + "}"


def policy_c_header(policy: AffinePolicy) -> str:
    """A self-contained C99 header: the arrays and `tracktune_control(k, x, u)` (no libm needed)."""
    p = C_PREFIX
    N, n, m = policy.N, len(policy.state_names), len(policy.control_names)
    heading = -1 if policy.heading_index is None else policy.heading_index
    limits = _limits_dict(policy)
    guard = f"TRACKTUNE_{policy.controller.upper()}_{policy.model.upper()}_H"
    note = f" *\n * {MPC_NOTE}.\n" if policy.controller == "mpc" else ""
    limit_lines = (
        ["#define TRACKTUNE_HAS_LIMITS 1 /* the drive's: it saturates there; the law does not clamp */"]
        + [f"#define TRACKTUNE_{k.upper()} {_num(v)}" for k, v in limits.items()]
        if limits
        else ["#define TRACKTUNE_HAS_LIMITS 0"]
    )
    return f"""/* {SCHEMA}: the {policy.controller} controller of tracktune on {policy.model}, by `tracktune export`.
 *
 * {LAW}.
 * State x: {", ".join(policy.state_names)} (m, rad, m/s, rad/s); control u: {", ".join(policy.control_names)}.
 * Knot k serves t in [k dt, (k+1) dt).
{note} *
 *     double u[TRACKTUNE_NU];
 *     tracktune_control(k, x, u);   (x: TRACKTUNE_NX doubles, the measured state at step k)
 */
#ifndef {guard}
#define {guard}

#define TRACKTUNE_SCHEMA "{SCHEMA}"
#define TRACKTUNE_MODEL "{policy.model}"
#define TRACKTUNE_CONTROLLER "{policy.controller}"
#define TRACKTUNE_STATE_NAMES "{",".join(policy.state_names)}"
#define TRACKTUNE_CONTROL_NAMES "{",".join(policy.control_names)}"
#define TRACKTUNE_N_KNOTS {N} /* plan states; the controls and gains have N_KNOTS - 1 knots */
#define TRACKTUNE_NX {n}
#define TRACKTUNE_NU {m}
#define TRACKTUNE_DT {_num(policy.dt)} /* s */
#define TRACKTUNE_HEADING_INDEX {heading} /* the wrapped entry of x - plan_states[k]; -1: none */
{chr(10).join(limit_lines)}

static const double {p}plan_states[TRACKTUNE_N_KNOTS][TRACKTUNE_NX] = {_c_array(policy.plan_states)};

static const double {p}plan_controls[TRACKTUNE_N_KNOTS - 1][TRACKTUNE_NU] = {_c_array(policy.plan_controls)};

static const double {p}gains[TRACKTUNE_N_KNOTS - 1][TRACKTUNE_NU][TRACKTUNE_NX] = {_c_array(policy.gains)};

/* d wrapped to [-pi, pi) as d - 2 pi floor((d + pi) / (2 pi)); exactly d inside the range. */
static inline double {p}wrap(double d)
{{
    const double two_pi = 6.283185307179586;
    double w = (d + 3.141592653589793) / two_pi;
    double f = (double)(long long)w;
    if (f > w) f -= 1.0;
    return d - two_pi * f;
}}

static inline void {p}control(int k, const double *x, double *u)
{{
    double dx[TRACKTUNE_NX];
    int i, j;
    if (k < 0) k = 0;
    if (k > TRACKTUNE_N_KNOTS - 2) k = TRACKTUNE_N_KNOTS - 2;
    for (j = 0; j < TRACKTUNE_NX; ++j) dx[j] = x[j] - {p}plan_states[k][j];
#if TRACKTUNE_HEADING_INDEX >= 0
    dx[TRACKTUNE_HEADING_INDEX] = {p}wrap(dx[TRACKTUNE_HEADING_INDEX]);
#endif
    for (i = 0; i < TRACKTUNE_NU; ++i) {{
        double s = 0.0;
        for (j = 0; j < TRACKTUNE_NX; ++j) s += {p}gains[k][i][j] * dx[j];
        u[i] = {p}plan_controls[k][i] + s; /* not clamped: the drive saturates (TRACKTUNE_V_MAX, ...) */
    }}
}}

#endif /* {guard} */
"""


def render_policy(solution: Solution, controller: str, fmt: str) -> tuple[str, bytes]:
    """`(filename, content)` of `controller`'s gain schedule in `fmt` (json, csv, npz or c), e.g.
    `("tracktune_ilqr_diffdrive7.h", b"...")`. `ConfigError` naming "controller" or "format"."""
    if fmt not in FORMATS:
        raise ConfigError([("format", f"{fmt!r} is not one of {', '.join(FORMATS)}")])
    policy = controller_policy(solution, controller)
    config = solution.scenario.config.nested()
    status = getattr(solution, controller).status
    status = str(getattr(status, "value", status))  # a str Enum or a plain str
    if fmt == "json":
        content = json.dumps(policy_json(policy, config, status)).encode()
    elif fmt == "csv":
        content = policy_csv(policy).encode()
    elif fmt == "npz":
        content = policy_npz(policy, config)
    else:
        content = policy_c_header(policy).encode()
    return f"tracktune_{controller}_{policy.model}{FORMATS[fmt]}", content
