"""`tracktune export`: every format replayed by code of its own (a model loop written here, a C
program compiled by gcc) against `tracktune solve --json`'s closed loop, to 1e-9."""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from app.cli import main as cli_main
from solvers import TrackingProblem, closed_loop, get_model
from solvers.plants import Plant, PlantSpec
from solvers.policy import AffinePolicy, PolicyError, load_policy

from test_cli import run

FORMATS = {"json": "json", "csv": "csv", "npz": "npz", "c": "h"}
LIMITS = (1.3, 0.8)  # v_max m/s, omega_max rad/s: both bind on the default bell (checked below)
LIMIT_SETTINGS = ["plant.limits.enabled=true", f"plant.limits.v_max={LIMITS[0]}", f"plant.limits.omega_max={LIMITS[1]}"]
PERTURBATION = np.array([0.12, -0.07, 0.2])  # added to initial_offset (dx m, dy m, dtheta rad)
TOL = 1e-9
CC = shutil.which("gcc") or shutil.which("cc")
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]


# ------------------------------------------------------------ the models, written from the README


def unicycle3_step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """x+ = x + v cos(theta) dt, y+ = y + v sin(theta) dt, theta+ = theta + omega dt."""
    return np.array([x[0] + u[0] * np.cos(x[2]) * dt, x[1] + u[0] * np.sin(x[2]) * dt, x[2] + u[1] * dt])


def diffdrive7_step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """The pose moves with the state's v, omega; the control becomes the next v, omega; dv, domega
    are the changes it makes."""
    v, w = x[3], x[4]
    return np.array(
        [x[0] + v * np.cos(x[2]) * dt, x[1] + v * np.sin(x[2]) * dt, x[2] + w * dt, u[0], u[1], u[0] - v, u[1] - w]
    )


STEPS = {"unicycle3": unicycle3_step, "diffdrive7": diffdrive7_step}

C_DRIVER = r"""
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "policy.h"

static void step(const double *x, const double *u, double *out)
{
    const double dt = TRACKTUNE_DT;
#if TRACKTUNE_NX == 3
    out[0] = x[0] + u[0] * cos(x[2]) * dt;
    out[1] = x[1] + u[0] * sin(x[2]) * dt;
    out[2] = x[2] + u[1] * dt;
#else
    out[0] = x[0] + x[3] * cos(x[2]) * dt;
    out[1] = x[1] + x[3] * sin(x[2]) * dt;
    out[2] = x[2] + x[4] * dt;
    out[3] = u[0];
    out[4] = u[1];
    out[5] = u[0] - x[3];
    out[6] = u[1] - x[4];
#endif
}

/* the robot's drive: it saturates what it is sent (the law does not clamp) */
static void drive(double *u)
{
#if TRACKTUNE_HAS_LIMITS
    const double limits[TRACKTUNE_NU] = {TRACKTUNE_V_MAX, TRACKTUNE_OMEGA_MAX};
    int i;
    for (i = 0; i < TRACKTUNE_NU; ++i) u[i] = u[i] > limits[i] ? limits[i] : u[i] < -limits[i] ? -limits[i] : u[i];
#else
    (void)u;
#endif
}

static void print(const char *tag, const double *v, int count)
{
    int i;
    printf("%s", tag);
    for (i = 0; i < count; ++i) printf(" %.17g", v[i]);
    printf("\n");
}

int main(int argc, char **argv)
{
    double x[TRACKTUNE_NX], u[TRACKTUNE_NU], next[TRACKTUNE_NX];
    int i, k;
    if (argc == 2 && strcmp(argv[1], "probe") == 0) { /* lines "k x...": print u */
        while (scanf("%d", &k) == 1) {
            for (i = 0; i < TRACKTUNE_NX; ++i) if (scanf("%lf", &x[i]) != 1) return 3;
            tracktune_control(k, x, u);
            print("U", u, TRACKTUNE_NU);
        }
        return 0;
    }
    if (argc != 1 + TRACKTUNE_NX) return 2;
    for (i = 0; i < TRACKTUNE_NX; ++i) x[i] = strtod(argv[1 + i], NULL);
    for (k = 0; k < TRACKTUNE_N_KNOTS - 1; ++k) {
        tracktune_control(k, x, u);
        drive(u);
        print("X", x, TRACKTUNE_NX);
        print("U", u, TRACKTUNE_NU);
        step(x, u, next);
        memcpy(x, next, sizeof x);
    }
    print("X", x, TRACKTUNE_NX);
    return 0;
}
"""


def compile_driver(header: Path, folder: Path) -> Path:
    """The C driver above built against `header` with warnings as errors."""
    shutil.copy(header, folder / "policy.h")
    (folder / "driver.c").write_text(C_DRIVER)
    exe = folder / "driver"
    proc = subprocess.run(
        [CC, *CFLAGS, "-O2", "driver.c", "-o", str(exe), "-lm"], cwd=folder, capture_output=True, text=True
    )
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    return exe


def parse_tagged(stdout: str) -> dict[str, np.ndarray]:
    rows: dict[str, list] = {"X": [], "U": []}
    for line in stdout.splitlines():
        tag, *values = line.split()
        rows[tag].append([float(v) for v in values])
    return {tag: np.array(values) for tag, values in rows.items()}


def replay_c(header: Path, folder: Path, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    exe = compile_driver(header, folder)
    proc = subprocess.run([str(exe), *map(repr, map(float, x0))], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    out = parse_tagged(proc.stdout)
    return out["X"], out["U"]


def replay_python(policy: AffinePolicy, model: str, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The exported law on our own model loop, knots by time, through a drive that saturates at the
    policy's limits (the law does not clamp): the states and the applied controls."""
    step = STEPS[model]
    limits = np.inf if policy.limits is None else policy.limits
    X, U = [np.array(x0, dtype=float)], []
    for k in range(policy.N - 1):
        U.append(np.clip(policy.control_at_time(k * policy.dt, X[-1]), -limits, limits))
        X.append(step(X[-1], U[-1], policy.dt))
    return np.array(X), np.array(U)


# ------------------------------------------------------------ one solved and exported case per (model, limits)


@dataclass
class Case:
    model: str
    limited: bool
    settings: list[str]
    doc: dict  # tracktune.solve/1
    files: dict[tuple[str, str], Path]  # (controller, format) -> exported file
    folder: Path

    def set_args(self, extra: tuple[str, ...] = ()) -> list[str]:
        return [arg for s in (*self.settings, *extra) for arg in ("--set", s)]

    def applied(self, controls: np.ndarray) -> np.ndarray:
        """What the plant applied: the reported controls saturated (as reported either way)."""
        return np.clip(controls, -np.array(LIMITS), np.array(LIMITS)) if self.limited else controls


def solve_json(folder: Path, args: list[str]) -> dict:
    out = folder / f"solve{len(list(folder.glob('solve*.json')))}.json"
    proc = run("solve", "--quiet", "--json", str(out), *args)
    assert proc.returncode == 0, proc.stderr
    return json.loads(out.read_text())


@pytest.fixture(
    scope="module",
    params=[(m, lim) for m in STEPS for lim in (False, True)],
    ids=lambda p: f"{p[0]}-{'limits' if p[1] else 'free'}",
)
def case(request, tmp_path_factory) -> Case:
    model, limited = request.param
    folder = tmp_path_factory.mktemp(f"export-{model}-{limited}")
    settings = [f"model={model}", *(LIMIT_SETTINGS if limited else [])]
    c = Case(model, limited, settings, {}, {}, folder)
    c.doc = solve_json(folder, c.set_args())
    for controller in ("lqr", "ilqr"):
        for fmt, ext in FORMATS.items():
            path = folder / f"{controller}.{ext}"
            proc = run("export", *c.set_args(), "--controller", controller, "--format", fmt, "--out", str(path))
            assert proc.returncode == 0, proc.stderr
            c.files[controller, fmt] = path
    return c


def test_every_file_holds_the_law_the_closed_loop_ran(case):
    for (controller, fmt), path in case.files.items():
        ran = case.doc["controllers"][controller]
        policy = load_policy(path)
        assert np.array_equal(policy.plan_states, ran["plan_states"]), (controller, fmt)
        assert np.array_equal(policy.plan_controls, ran["plan_controls"]), (controller, fmt)
        assert np.array_equal(policy.gains, ran["gains"]), (controller, fmt)
        assert policy.dt == case.doc["dt"] and policy.model == case.model and policy.controller == controller
        assert policy.state_names == tuple(case.doc["model"]["state"])
        assert policy.control_names == ("v", "omega")
        assert policy.heading_index == 2, "every format wraps the heading difference"
        if case.limited:
            assert policy.limits is not None and tuple(policy.limits) == LIMITS
        else:
            assert policy.limits is None


def test_json_document(case):
    doc = json.loads(case.files["ilqr", "json"].read_text())
    assert doc["schema"] == "tracktune.policy/1" and doc["controller"] == "ilqr"
    assert doc["model"] == case.doc["model"] and doc["dt"] == case.doc["dt"]
    assert doc["config"] == case.doc["config"]
    assert "u_k = plan_controls[k] + gains[k] @ (x_k - plan_states[k])" in doc["law"]
    assert doc["heading"]["index"] == 2 and doc["heading"]["wrap"] is True
    assert doc["limits"] == ({"v_max": LIMITS[0], "omega_max": LIMITS[1]} if case.limited else None)
    assert doc["status"] == case.doc["controllers"]["ilqr"]["status"]
    N, n = np.shape(case.doc["reference"]["states"])
    assert np.shape(doc["plan_states"]) == (N, n) and np.shape(doc["gains"]) == (N - 1, 2, n)
    assert np.shape(doc["plan_controls"]) == (N - 1, 2)


def test_csv_rows_and_header(case):
    lines = [line for line in case.files["lqr", "csv"].read_text().splitlines() if not line.startswith("#")]
    states = case.doc["model"]["state"]
    header = ["k", "t", *states, "u_v", "u_omega"]
    header += [f"K_{c}_{s}" for c in ("v", "omega") for s in states]
    assert lines[0].split(",") == header
    table = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    ran = case.doc["controllers"]["lqr"]
    N, n = np.shape(ran["plan_states"])
    assert table.shape == (N - 1, len(header))
    assert np.array_equal(table[:, 0], np.arange(N - 1))
    np.testing.assert_allclose(table[:, 1], np.arange(N - 1) * case.doc["dt"], rtol=0, atol=1e-12)
    assert np.array_equal(table[:, 2 : 2 + n], np.array(ran["plan_states"])[:-1])
    assert np.array_equal(table[:, 2 + n : 4 + n], ran["plan_controls"])
    assert np.array_equal(table[:, 4 + n :], np.array(ran["gains"]).reshape(N - 1, 2 * n))


def test_npz_arrays(case):
    with np.load(case.files["ilqr", "npz"], allow_pickle=False) as z:
        ran = case.doc["controllers"]["ilqr"]
        assert str(z["schema"]) == "tracktune.policy/1"
        assert np.array_equal(z["gains"], ran["gains"]) and np.array_equal(z["plan_states"], ran["plan_states"])
        assert list(z["state_names"]) == case.doc["model"]["state"]
        assert z["limits"].tolist() == (list(LIMITS) if case.limited else [])
        assert json.loads(str(z["config"])) == case.doc["config"]


def assert_every_format_replays(case, controller, x0, X_ref, U_ref, folder: Path) -> None:
    """json/csv/npz through the runtime on our model loop, the header in the C driver: all
    within TOL of the closed loop `X_ref: (N, n)`, `U_ref: (N-1, m)` (the applied controls)."""
    for fmt in ("json", "csv", "npz"):
        X, U = replay_python(load_policy(case.files[controller, fmt]), case.model, x0)
        np.testing.assert_allclose(X, X_ref, rtol=0, atol=TOL, err_msg=fmt)
        np.testing.assert_allclose(U, U_ref, rtol=0, atol=TOL, err_msg=fmt)
    if CC is None:
        pytest.skip("no C compiler")
    X, U = replay_c(case.files[controller, "c"], folder, x0)
    np.testing.assert_allclose(X, X_ref, rtol=0, atol=TOL, err_msg="C")
    np.testing.assert_allclose(U, U_ref, rtol=0, atol=TOL, err_msg="C")


@pytest.mark.parametrize("controller", ["lqr", "ilqr"])
def test_replay_from_x0_matches_solve_json(case, controller, tmp_path):
    ran = case.doc["controllers"][controller]
    X_ref, U_ref = np.array(ran["states"]), case.applied(np.array(ran["controls"]))
    x0 = np.array(case.doc["x0"])
    assert_every_format_replays(case, controller, x0, X_ref, U_ref, tmp_path)


@pytest.fixture
def c_folder(tmp_path):
    if CC is None:
        pytest.skip("no C compiler")
    return tmp_path


def test_limits_bind_in_the_limited_cases(case):
    """The saturation is part of what the replays check."""
    if not case.limited:
        return
    lqr = case.doc["controllers"]["lqr"]
    commanded = np.abs(np.array(lqr["commands"]))  # on a limited plant: the commands before saturation
    assert commanded[:, 0].max() > LIMITS[0] and commanded[:, 1].max() > LIMITS[1], "LQR saturates both"
    applied = np.abs(np.array(lqr["controls"]))  # ... and what the robot ran
    assert applied[:, 0].max() == pytest.approx(LIMITS[0]) and applied[:, 1].max() == pytest.approx(LIMITS[1])
    ilqr = np.abs(np.array(case.doc["controllers"]["ilqr"]["controls"]))
    assert ilqr[:, 1].max() == pytest.approx(LIMITS[1], abs=1e-9), "iLQR plans on the omega limit"


@pytest.mark.parametrize("controller", ["lqr", "ilqr"])
def test_replay_from_a_perturbed_x0_matches_the_closed_loop(case, controller, tmp_path):
    """The same plan and gains from another start: the solvers' closed loop on the plant; for LQR
    (whose plan is the reference whatever x0) also `tracktune solve --json` from that start."""
    doc, ran = case.doc, case.doc["controllers"][controller]
    model = get_model(case.model)
    offset = np.array([doc["config"]["initial_offset"][k] for k in ("dx", "dy", "dtheta")]) + PERTURBATION
    x0 = np.array(doc["x0"])
    x0[:3] += PERTURBATION
    problem = TrackingProblem(
        model,
        doc["dt"],
        doc["reference"]["states"],
        doc["reference"]["controls"],
        doc["cost"]["Q"],
        doc["cost"]["R"],
        doc["cost"]["Qf"],
        x0,
    )
    plant = Plant(model, doc["dt"], PlantSpec(limits=LIMITS)) if case.limited else None
    X_ref, U_ref = closed_loop(problem, *(np.array(ran[k]) for k in ("plan_states", "plan_controls", "gains")), plant)
    U_ref = case.applied(U_ref)
    assert np.abs(X_ref - np.array(ran["states"])).max() > 0.05, "the perturbation changes the closed loop"
    if controller == "lqr":
        moved = [f"initial_offset.{k}={v!r}" for k, v in zip(("dx", "dy", "dtheta"), offset.tolist(), strict=True)]
        other_doc = solve_json(tmp_path, case.set_args(tuple(moved)))
        other = other_doc["controllers"]["lqr"]
        assert np.array_equal(other["gains"], ran["gains"]) and np.array_equal(other["plan_states"], ran["plan_states"])
        np.testing.assert_allclose(other_doc["x0"], x0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(other["states"], X_ref, rtol=0, atol=TOL)
    assert_every_format_replays(case, controller, x0, X_ref, U_ref, tmp_path)


ROBOT_PLANT = {  # everything a real robot adds at once, the limits binding
    "plant.limits.enabled": True, "plant.limits.v_max": LIMITS[0], "plant.limits.omega_max": LIMITS[1],
    "plant.actuator_lag": 0.1, "plant.delay_steps": 1,
    "plant.actuator_noise.v": 0.05, "plant.actuator_noise.omega": 0.05,
    "plant.sensor_noise.x": 0.02, "plant.sensor_noise.y": 0.02, "plant.sensor_noise.theta": 0.01,
    "plant.mismatch.v_scale": 1.05, "plant.mismatch.omega_scale": 0.95, "plant.seed": 3,
}  # fmt: skip


@pytest.mark.parametrize("model", ["unicycle3", "diffdrive7"])
@pytest.mark.parametrize("controller", ["lqr", "ilqr"])
def test_the_exported_law_on_the_plant_is_the_closed_loop_the_solve_reports(model, controller, tmp_path):
    """Audit: with limits and actuator lag (or noise) the exported law, which clamped its command, gave
    J 4.8158 where the solve reported 4.7912 (the simulated drive saturates after the lag). The law no
    longer clamps: the exported JSON run through the same plant (its own seed: the same noise), fed what
    the plant lets the robot see, is the solve's closed loop: states, applied controls and commands."""
    from app.config import Config
    from app.session import plant_spec

    settings = [f"{k}={v}" for k, v in {"model": model, **ROBOT_PLANT}.items()]
    args = [a for s in settings for a in ("--set", s)]
    ran = solve_json(tmp_path, args)["controllers"][controller]
    out = tmp_path / "law.json"
    assert run("export", *args, "--controller", controller, "--format", "json", "--out", str(out)).returncode == 0
    policy = load_policy(out)
    config = Config({"model": model, **ROBOT_PLANT})
    plant = Plant(get_model(model), policy.dt, plant_spec(config))
    X, commands = [np.array(ran["states"][0])], []
    for k in range(policy.N - 1):
        commands.append(policy.control_at_time(k * policy.dt, plant.observe(X[-1])))
        X.append(plant(X[-1], commands[-1]))
    np.testing.assert_allclose(commands, ran["commands"], rtol=0, atol=TOL)
    np.testing.assert_allclose(plant.history, ran["controls"], rtol=0, atol=TOL)
    np.testing.assert_allclose(X, ran["states"], rtol=0, atol=TOL)
    commanded = np.abs(np.array(ran["commands"])).max(axis=0)
    assert controller == "ilqr" or np.all(commanded > LIMITS), "LQR's commands go past the limits: the drive saturates"


def test_header_compiles_alone_and_included_without_warnings(case, c_folder):
    for controller in ("lqr", "ilqr"):
        header = case.files[controller, "c"]
        shutil.copy(header, c_folder / "policy.h")
        (c_folder / "only.c").write_text('#include "policy.h"\nint main(void) { return 0; }\n')
        for args in (["only.c", "-o", "only"], ["-x", "c", "-fsyntax-only", "policy.h"]):
            proc = subprocess.run([CC, *CFLAGS, *args], cwd=c_folder, capture_output=True, text=True)
            assert proc.returncode == 0 and proc.stderr == "", proc.stderr


def test_c_and_python_agree_off_the_plan_and_past_the_end(case, c_folder):
    """Far from the plan (heading differences beyond pi, headings reported wrapped), k < 0 and
    k past the end: the C function and the Python runtime give the same u."""
    policy = load_policy(case.files["ilqr", "json"])
    rng = np.random.default_rng(7)
    N, n = policy.plan_states.shape
    ks = [-4, 0, 1, N // 2, N - 2, N - 1, N + 30] + rng.integers(0, N - 1, 12).tolist()
    probes = []
    for k in ks:
        x = policy.plan_states[policy.knot(k)] + rng.normal(0.0, 0.3, n)
        x[2] += rng.choice([-7.0, -3.5, 0.0, 3.5, 7.0])
        probes.append((k, x))
    exe = compile_driver(case.files["ilqr", "c"], c_folder)
    stdin = "".join(f"{k} {' '.join(map(repr, x.tolist()))}\n" for k, x in probes)
    proc = subprocess.run([str(exe), "probe"], input=stdin, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    U_c = parse_tagged(proc.stdout)["U"]
    U_py = np.array([policy.control(k, x) for k, x in probes])
    np.testing.assert_allclose(U_c, U_py, rtol=0, atol=1e-12)
    for k, x in probes:
        assert np.array_equal(policy.control(k, x), policy.control(min(max(k, 0), N - 2), x))
        turned = x.copy()
        turned[2] += 2 * np.pi  # the same heading, reported another way
        np.testing.assert_allclose(policy.control(k, turned), policy.control(k, x), rtol=0, atol=1e-9)
    unwrapped = AffinePolicy(**{**_fields(policy), "heading_index": None})
    x = policy.plan_states[3] + np.array([0, 0, 2 * np.pi, *np.zeros(n - 3)])
    assert not np.allclose(unwrapped.control(3, x), policy.control(3, policy.plan_states[3]))
    np.testing.assert_allclose(policy.control(3, x), policy.control(3, policy.plan_states[3]), rtol=0, atol=1e-12)


def _fields(policy: AffinePolicy) -> dict:
    return {f: getattr(policy, f) for f in AffinePolicy.__dataclass_fields__}


# ------------------------------------------------------------ lookups


@pytest.fixture(scope="module")
def lqr_policy(tmp_path_factory) -> AffinePolicy:
    out = tmp_path_factory.mktemp("lqr") / "p.json"
    assert (
        cli_main(["export", "--set", "model=unicycle3", "--controller", "lqr", "--format", "json", "--out", str(out)])
        == 0
    )
    return load_policy(out)


def test_time_lookup_holds_each_knot_for_one_period(lqr_policy):
    p, x = lqr_policy, lqr_policy.plan_states[0] + 0.1
    for k in range(p.N - 1):
        assert p.knot_at_time(k * p.dt) == k
        assert p.knot_at_time((k + 0.999) * p.dt) == k
        assert np.array_equal(p.control_at_time(k * p.dt, x), p.control(k, x))
    assert p.knot_at_time(-1.0) == 0 and p.knot_at_time(10 * p.duration) == p.N - 2


def test_path_lookup_picks_the_nearest_plan_point_ahead(lqr_policy):
    p = lqr_policy
    P = p.plan_states[:, :2]
    for k in (0, 5, p.N // 2, p.N - 3):
        on = p.plan_states[k].copy()
        assert p.knot_ahead(on, start=max(k - 3, 0)) == k, "on a plan point: that knot"
        between = on.copy()
        between[:2] = 0.5 * (P[k] + P[k + 1])
        assert p.knot_ahead(between, start=max(k - 3, 0)) == k + 1, "past knot k: the next one"
        tangent = (P[k + 1] - P[k]) / np.linalg.norm(P[k + 1] - P[k])
        beside = on.copy()
        beside[:2] = P[k] + 0.05 * np.array([-tangent[1], tangent[0]]) - 0.01 * tangent
        assert p.knot_ahead(beside, start=0, window=p.N) == k, "beside knot k, just before it: k"
    assert p.knot_ahead(p.plan_states[-1] + 5.0, start=p.N - 5) == p.N - 2, "past the end: the last knot"
    assert p.knot_ahead(p.plan_states[2], start=10) >= 10, "never backwards"
    assert p.knot_ahead(p.plan_states[40], start=0, window=10) <= 10, "within the window"
    k, u = p.control_on_path(p.plan_states[7], start=4)
    assert k == 7 and np.array_equal(u, p.control(7, p.plan_states[7]))


def test_path_lookup_keeps_a_late_robot_on_the_path(lqr_policy):
    """The robot starts 2 s late: by time the law chases a reference 2 s ahead, by path it
    follows the plan from where the robot is."""
    p, delay = lqr_policy, 20
    P = p.plan_states[:, :2]

    def distance_to_path(xy):
        return np.min(np.hypot(*(P - xy).T))

    errors = {}
    for lookup in ("time", "path"):
        x, k = p.plan_states[0].copy(), 0
        worst = 0.0
        for step in range(p.N - 1 - delay):
            if lookup == "time":
                u = p.control(step + delay, x)
            else:
                k, u = p.control_on_path(x, start=k)
            x = unicycle3_step(x, u, p.dt)
            worst = max(worst, distance_to_path(x[:2]))
        errors[lookup] = worst
    assert errors["path"] < 0.05 < errors["time"], errors


# ------------------------------------------------------------ MPC, the dashboard's entry point, bad input


def test_mpc_exports_its_closed_loop_as_an_open_loop_schedule(tmp_path):
    settings = ["model=unicycle3", "mpc.enabled=true", "mpc.horizon=8", "path.waypoints=30"]
    args = [a for s in settings for a in ("--set", s)]
    doc = solve_json(tmp_path, args)["controllers"]["mpc"]
    for fmt, ext in (("json", "json"), ("c", "h")):
        proc = run("export", *args, "--controller", "mpc", "--format", fmt, "--out", str(tmp_path / f"mpc.{ext}"))
        assert proc.returncode == 0, proc.stderr
        assert "zero gains" in proc.stderr, "the CLI says MPC is exported open loop"
    policy = load_policy(tmp_path / "mpc.json")
    assert not policy.gains.any() and "re-solve" in json.loads((tmp_path / "mpc.json").read_text())["note"]
    X, U = replay_python(policy, "unicycle3", np.array(doc["states"][0]))
    np.testing.assert_allclose(X, doc["states"], rtol=0, atol=TOL)
    np.testing.assert_allclose(U, doc["controls"], rtol=0, atol=TOL)
    if CC is not None:
        X, U = replay_c(tmp_path / "mpc.h", tmp_path, np.array(doc["states"][0]))
        np.testing.assert_allclose(X, doc["states"], rtol=0, atol=TOL)


def test_render_policy_is_what_the_cli_writes(tmp_path):
    from app.config import Config
    from app.export import render_policy
    from app.session import build_scenario, solve

    solution = solve(build_scenario(Config().replace({"model": "unicycle3"})))
    for fmt, ext in FORMATS.items():
        name, content = render_policy(solution, "ilqr", fmt)
        assert name == f"tracktune_ilqr_unicycle3.{ext}"
        (tmp_path / name).write_bytes(content)
        out = tmp_path / f"cli.{ext}"
        assert (
            cli_main(["export", "--set", "model=unicycle3", "--controller", "ilqr", "--format", fmt, "--out", str(out)])
            == 0
        )
        mine, cli = load_policy(tmp_path / name), load_policy(out)
        np.testing.assert_allclose(mine.gains, cli.gains, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mine.plan_states, cli.plan_states, rtol=0, atol=1e-12)


UNDEFINED_LQR = ["--set", "cost.Q.x=0", "--set", "cost.Q.y=0"]  # per-waypoint DARE undefined at every knot


@pytest.mark.parametrize(
    ("args", "named", "says"),
    [
        (["--controller", "ilqr", "--format", "xml"], "--format", "json, csv, npz, c"),
        (["--controller", "pid", "--format", "json"], "--controller", "lqr, ilqr, mpc"),
        (["--controller", "mpc", "--format", "json"], "--controller", "mpc.enabled"),
        (
            ["--controller", "lqr", "--format", "c", "--set", "cost.Q.x=0", "--set", "cost.Q.y=0"],
            "--controller",
            "undefined",
        ),
    ],
)
def test_bad_input_exits_2_naming_the_argument(tmp_path, args, named, says):
    out = tmp_path / "p.out"
    proc = run("export", *args, "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert f"tracktune: {named}: " in proc.stderr and says in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()


def test_missing_output_folder_or_a_folder_exits_2(tmp_path):
    for out, says in ((tmp_path / "nowhere" / "p.json", "does not exist"), (tmp_path, "is a folder")):
        proc = run("export", "--controller", "ilqr", "--format", "json", "--out", str(out))
        assert proc.returncode == 2 and "tracktune: --out: " in proc.stderr and says in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
    assert not (tmp_path / "nowhere").exists()
    if Path("/proc/self").is_dir():  # a folder where no file can be created, even by root
        proc = run("export", "--controller", "ilqr", "--format", "json", "--out", "/proc/tracktune.json")
        assert proc.returncode == 2 and "tracktune: --out: cannot write" in proc.stderr, proc.stderr


def test_a_broken_policy_file_is_refused_naming_it(tmp_path):
    for name, text in (("a.json", '{"schema": "other"}'), ("b.csv", "k,t\n"), ("c.h", "int x;"), ("d.txt", "")):
        (tmp_path / name).write_text(text)
        with pytest.raises(PolicyError, match=name):
            load_policy(tmp_path / name)


def _readme_block(language: str) -> str:
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    section = readme.split("## Taking it to the robot", 1)[1].split("\n## ", 1)[0]
    return section.split(f"```{language}\n", 1)[1].split("```", 1)[0]


def test_the_readme_examples_run(tmp_path, monkeypatch):
    """The README's Python loop on a simulated robot, and its C function built with stub I/O."""
    monkeypatch.chdir(tmp_path)
    for fmt in ("npz", "c"):
        assert (
            cli_main(["export", "--controller", "ilqr", "--format", fmt, "--out", f"tracktune_ilqr_diffdrive7.{fmt}"])
            == 0
        )
    Path("tracktune_ilqr_diffdrive7.c").rename("tracktune_ilqr_diffdrive7.h")
    policy = load_policy("tracktune_ilqr_diffdrive7.npz")

    class Robot:
        def __init__(self):
            self.x, self.visited = policy.plan_states[0].copy(), []

        def read_state(self):
            return self.x.copy()

        def send(self, v, omega):
            self.x = diffdrive7_step(self.x, np.array([v, omega]), policy.dt)
            self.visited.append(self.x)

    robot = Robot()
    exec(_readme_block("python"), {"robot": robot})
    np.testing.assert_allclose(robot.visited, policy.plan_states[1:], rtol=0, atol=1e-9)
    if CC is None:
        pytest.skip("no C compiler")
    Path("control.c").write_text(_readme_block("c"))
    Path("io.c").write_text(
        "#include <stdio.h>\n"
        "void read_state(double *x) { int i; for (i = 0; i < 7; ++i) x[i] = 0.0; }\n"
        'void send_command(double v, double omega) { printf("%.17g %.17g\\n", v, omega); }\n'
        "void control_tick(void);\n"
        "int main(void) { control_tick(); control_tick(); return 0; }\n"
    )
    build = subprocess.run([CC, *CFLAGS, "control.c", "io.c", "-o", "robot"], capture_output=True, text=True)
    assert build.returncode == 0 and build.stderr == "", build.stderr
    out = subprocess.run(["./robot"], capture_output=True, text=True, timeout=30).stdout.split()
    zero = np.zeros(7)
    expected = [policy.control(0, zero), policy.control(1, zero)]
    np.testing.assert_allclose(np.array(out, dtype=float).reshape(2, 2), expected, rtol=0, atol=1e-12)
