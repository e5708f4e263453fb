"""`tracktune solve` / `config` through the installed entry point, and the JSON contract."""

import json
import subprocess

import numpy as np
import pytest
import yaml

from app.config import Config
from solvers import get_model

from conftest import failing_after, reap, tracktune_command


def run(*args, **kwargs):
    return subprocess.run(tracktune_command(*args), capture_output=True, text=True, timeout=120, **kwargs)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def test_solve_json_satisfies_its_contract(tmp_path):
    out = tmp_path / "out.json"
    proc = run("solve", "--set", "cost.Q.theta=2", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "RMS position error" in proc.stdout and "iLQR" in proc.stdout
    doc = json.loads(out.read_text())
    assert doc["schema"] == "tracktune.solve/1"
    assert doc["config"]["cost"]["Q"]["theta"] == 2
    # kernel loading is reported apart from the solve (100 knots: no numba in a one-shot process)
    assert doc["setup_time_s"] == 0.0 and doc["solve_time_s"] >= doc["controllers"]["ilqr"]["solve_time_s"] > 0
    assert doc["model"] == {
        "name": "diffdrive7",
        "state": list(get_model("diffdrive7").state_names),
        "control": ["v", "omega"],
    }
    assert doc["plant"] == {"kind": "model", "noise": False}
    model, dt = get_model(doc["model"]["name"]), doc["dt"]
    r, ur = np.array(doc["reference"]["states"]), np.array(doc["reference"]["controls"])
    Q, R, Qf = (np.array(doc["cost"][k]) for k in ("Q", "R", "Qf"))
    N, n = r.shape
    assert Q[2, 2] == 2 and np.array(doc["x0"]).shape == (n,)
    for name in ("lqr", "ilqr"):
        c = doc["controllers"][name]
        X, U = np.array(c["states"]), np.array(c["controls"])
        PX, PU, G = np.array(c["plan_states"]), np.array(c["plan_controls"]), np.array(c["gains"])
        assert X.shape == (N, n) and U.shape == (N - 1, 2) and G.shape == (N - 1, 2, n)
        np.testing.assert_allclose(X[0], doc["x0"], atol=0)
        np.testing.assert_allclose(U, PU + np.einsum("kij,kj->ki", G, X[:-1] - PX[:-1]), atol=1e-12)
        np.testing.assert_allclose(X[1:], model.step(X[:-1], U, dt), atol=1e-12)
        dX, dU = X - r, U - ur
        J = 0.5 * (np.einsum("ki,ij,kj", dX[:-1], Q, dX[:-1]) + np.einsum("ki,ij,kj", dU, R, dU) + dX[-1] @ Qf @ dX[-1])
        assert c["cost"] == pytest.approx(J, rel=1e-12)
        e = np.hypot(X[:, 0] - r[:, 0], X[:, 1] - r[:, 1])
        m = c["metrics"]
        assert m["rms_position_error"] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
        assert m["max_position_error"] == pytest.approx(e.max(), rel=1e-12)
        assert m["final_position_error"] == pytest.approx(e[-1], rel=1e-12, abs=1e-15)
        assert m["rms_heading_error"] == pytest.approx(np.sqrt(np.mean(wrap(X[:, 2] - r[:, 2]) ** 2)), rel=1e-12)
        assert m["control_effort"] == pytest.approx(dt * np.sum(U**2), rel=1e-12)
    lqr, il = doc["controllers"]["lqr"], doc["controllers"]["ilqr"]
    np.testing.assert_array_equal(lqr["plan_states"], r)
    assert il["status"].startswith("converged_") and il["iterations"] == len(il["cost_history"]) - 1
    assert il["starts"][-1]["knots"] == len(il["plan_states"]) and il["starts"][-1]["status"] == il["status"]
    assert il["cost"] <= lqr["cost"] and np.all(np.diff(il["cost_history"]) <= 0)
    assert il["solve_time_s"] > 0


def test_bad_input_exits_2_naming_the_field(tmp_path):
    proc = run("solve", "--set", "cost.R.omega=0", "--set", "ilqr.tolernce=1")
    assert proc.returncode == 2 and proc.stdout == ""
    assert "cost.R.omega: 0 is out of range; allowed: [0.0001, 1000]" in proc.stderr
    assert "did you mean 'ilqr.tolerance'" in proc.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"\x00\xff")
    proc = run("solve", str(bad))
    assert proc.returncode == 2 and "not UTF-8" in proc.stderr and "Traceback" not in proc.stderr
    proc = run("solve", str(tmp_path / "missing.yaml"))
    assert proc.returncode == 2 and "cannot read" in proc.stderr


def test_undefined_per_waypoint_lqr_exits_2_naming_Q():
    proc = run("solve", "--set", "cost.Q.x=0", "--set", "cost.Q.y=0")
    assert proc.returncode == 2
    assert "cost.Q: " in proc.stderr and "undefined at every knot" in proc.stderr
    assert "converged" in proc.stdout, "iLQR still solves and is shown"


def test_config_prints_the_defaults_which_load_back():
    proc = run("config")
    assert proc.returncode == 0
    assert Config.from_nested(yaml.safe_load(proc.stdout)) == Config()
    listing = run("config", "--list").stdout
    assert "cost.Q.x" in listing and "[0, 10000]" in listing


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2"])  # all of 127.0.0.0/8 is this machine only
def test_serve_prints_its_url_serves_the_page_and_stops_on_sigterm(host):
    import re
    import signal
    import time
    import urllib.request

    proc = subprocess.Popen(
        tracktune_command("serve", "--host", host, "--port", "0"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "tracktune dashboard:" in line:
                break
        match = re.search(r"http://([\d.]+):(\d+)", "".join(lines))
        assert match and match.group(1) == host, lines
        page = urllib.request.urlopen(f"http://{host}:{match.group(2)}/", timeout=30).read().decode()
        assert "<html" in page.lower()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        rest = proc.stdout.read()
        assert "shutting down" in rest and "no authentication" not in rest
    finally:
        reap(proc)


def test_compare_runs_monte_carlo_with_a_summary(tmp_path):
    out = tmp_path / "mc.json"
    proc = run(
        "compare",
        "--runs",
        "8",
        "--jobs",
        "2",
        "--set",
        "plant.process_noise.x=0.01",
        "--set",
        "plant.kind=continuous",
        "--json",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert "8 runs on the continuous plant (noise: yes" in proc.stdout and "RMS position error [m]" in proc.stdout
    table = [line.split() for line in proc.stdout.splitlines()]
    assert sum(row[:1] == ["p95"] for row in table) >= 5, "a row per metric and statistic"
    assert "8/8" in proc.stderr, "a progress bar"
    doc = json.loads(out.read_text())
    assert doc["schema"] == "tracktune.compare/1" and len(doc["values"]["ilqr"]["cost"]) == 8
    worst = max(doc["values"]["lqr"]["max_position_error"])
    assert doc["summary"]["lqr"]["max_position_error"]["worst"] == pytest.approx(worst)
    assert run("compare", "--runs", "0").returncode == 2
    refused = run("compare", "--runs", "4")  # the default plant is noise-free: every run would be the same
    assert refused.returncode == 2 and "tracktune: plant: the plant is noise-free" in refused.stderr
    assert "plant.sensor_noise" in refused.stderr and "Traceback" not in refused.stderr


def test_solve_with_mpc_adds_a_controller(tmp_path):
    out = tmp_path / "out.json"
    proc = run(
        "solve",
        "--set",
        "mpc.enabled=true",
        "--set",
        "mpc.horizon=15",
        "--set",
        "path.waypoints=40",
        "--json",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert "MPC" in proc.stdout.splitlines()[1]
    mpc = json.loads(out.read_text())["controllers"]["mpc"]
    assert mpc["horizon"] == 15 and len(mpc["states"]) == 40
    np.testing.assert_array_equal(mpc["states"], mpc["plan_states"])


def test_a_failed_ilqr_solve_exits_1(monkeypatch, capsys):
    """`solve` in-process, the failure injected after the real solve (`conftest.failing_after`)."""
    import app.session
    from app.cli import main

    monkeypatch.setattr(app.session, "solve", failing_after(app.session.solve))
    assert main(["solve", "--quiet"]) == 1
    assert "tracktune: iLQR failed: injected failure" in capsys.readouterr().err


def test_solve_into_a_closed_pipe_ends_quietly():
    """`tracktune ... | head`: no BrokenPipeError traceback when the reader leaves early."""
    proc = subprocess.Popen(tracktune_command("config", "--list"), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before anything is written (the process is still starting)
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert proc.wait(timeout=120) == 0 and "Traceback" not in err, err


def test_a_reference_beyond_the_limits_and_a_noise_draw_are_said(tmp_path, capsys):
    """The reference asks for 1.23 m/s (the bell's default speed profile) but the plant allows 0.8: the table and
    the JSON say so, with the field, the value and on how many knots; on a noisy plant they say the closed loop is
    one draw of the noise (seed named). The default config has neither."""
    from app.cli import main

    out = tmp_path / "s.json"
    settings = ["--set", "plant.limits.enabled=true", "--set", "plant.limits.v_max=0.8",
                "--set", "plant.process_noise.x=0.01", "--set", "plant.seed=7"]  # fmt: skip
    assert main(["solve", *settings, "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    doc = json.loads(out.read_text())
    v_ref = np.array(doc["reference"]["controls"])[:, 0]
    over = int((np.abs(v_ref) > 0.8).sum())
    assert over > 0
    beyond = [c for c in doc["cautions"] if "plant.limits.v_max = 0.8" in c]
    assert len(beyond) == 1 and f"on {over} of {len(v_ref)} knots" in beyond[0]
    assert f"up to {np.abs(v_ref).max():.4g} m/s" in beyond[0]
    assert not any("omega" in c for c in doc["cautions"])  # omega_max (default) is not exceeded
    assert any("(seed 7): one draw of the noise" in c for c in doc["cautions"])
    for caution in doc["cautions"]:
        assert caution in printed
    assert main(["solve", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["cautions"] == []


def test_the_limits_caution_counts_what_the_robot_runs_with_the_mismatch():
    """Audit: with v_max 1.2 and a wheel 10% large (v_scale 1.1) the robot runs up to 1.32 m/s and follows the
    bell's 1.23, yet the caution said no controller could follow it on 99 of 99 knots; with v_max 1.3 and
    v_scale 0.9 (1.17 m/s at most) it said nothing. The caution compares the reference with the limit times
    the scale, and names both."""
    from app.config import Config
    from app.session import build_scenario

    def cautions(v_max, v_scale):
        settings = {"plant.limits.enabled": True, "plant.limits.v_max": v_max, "plant.mismatch.v_scale": v_scale}
        return [c for c in build_scenario(Config(settings)).cautions() if "|v|" in c]

    v_ref = np.abs(build_scenario(Config()).problem.ur[:, 0])
    assert 1.2 < v_ref.max() < 1.2 * 1.1 and v_ref.max() > 1.3 * 0.9
    assert cautions(1.2, 1.1) == []
    (caution,) = cautions(1.3, 0.9)
    over = int((v_ref > 1.3 * 0.9).sum())
    assert "plant.limits.v_max = 1.3 × plant.mismatch.v_scale = 0.9: 1.17 m/s" in caution
    assert f"on {over} of {len(v_ref)} knots" in caution


def test_a_path_file_another_shape_leaves_unused_is_said(tmp_path):
    from app.cli import main

    track, out = tmp_path / "track.csv", tmp_path / "s.json"
    track.write_text("x,y\n0,0\n0.1,0\n0.2,0.1\n0.3,0.1\n")  # about 1 m/s, one point per dt
    assert main(["solve", "--quiet", "--set", f"path.file={track}", "--json", str(out)]) == 0
    (caution,) = json.loads(out.read_text())["cautions"]
    assert caution == f"path.file ({track}) is not used: path.shape is 'bell' (set path.shape=file to track the file)"
    as_file = ["--set", "path.shape=file", "--set", f"path.file={track}"]
    assert main(["solve", "--quiet", *as_file, "--json", str(out)]) == 0
    assert json.loads(out.read_text())["cautions"] == []


def test_a_file_driven_as_given_at_a_race_cars_speed_is_said(tmp_path):
    """Trial: the full-scale TUM tracks, one point per dt, ran at about 50 m/s with no word on it."""
    from app.cli import main

    track, out = tmp_path / "big.csv", tmp_path / "s.json"
    s = np.linspace(0.0, 400.0, 81)  # 5 m between points, one per 0.1 s: 50 m/s
    track.write_text("x,y\n" + "".join(f"{x},{0.01 * x * x}\n" for x in s))
    as_file = ["--set", "path.shape=file", "--set", f"path.file={track}"]
    assert main(["solve", "--quiet", *as_file, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    (caution,) = doc["cautions"]
    assert caution.startswith("the file's points are driven one per dt (0.1 s): a nominal speed of ")
    assert "set path.speed (m/s) for your robot, or path.scale" in caution
    assert main(["solve", "--quiet", *as_file, "--set", "path.speed=1.0", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["cautions"] == []


def test_a_track_in_utm_coordinates_solves_as_it_does_at_the_origin(tmp_path):
    """A track given in UTM coordinates (easting 691 km, northing 5334 km) is accepted and solved as the same
    track at the origin: every state of the closed loops is the origin's plus the offset (to 1e-6 m), the
    controls and J are the same (to the solve's tolerance)."""
    from app.cli import main

    offset = np.array([691000.0, 5334000.0])
    bell = np.column_stack([np.linspace(0.0, 6.0, 60), 1.5 * np.exp(-((np.linspace(0.0, 6.0, 60) - 3.0) ** 2))])
    docs = []
    for name, points in (("origin", bell), ("utm", bell + offset)):
        track = tmp_path / f"{name}.csv"
        track.write_text("x,y\n" + "\n".join(f"{x:.6f},{y:.6f}" for x, y in points))
        out = tmp_path / f"{name}.json"
        assert main(["solve", "--set", "path.shape=file", "--set", f"path.file={track}", "--json", str(out)]) == 0
        docs.append(json.loads(out.read_text()))
    near, far = docs
    for key in ("lqr", "ilqr"):
        X0, X1 = (np.array(d["controllers"][key]["states"]) for d in docs)
        np.testing.assert_allclose(X1[:, :2], X0[:, :2] + offset, rtol=0, atol=1e-6)
        np.testing.assert_allclose(X1[:, 2:], X0[:, 2:], rtol=0, atol=1e-6)
        U0, U1 = (np.array(d["controllers"][key]["controls"]) for d in docs)
        np.testing.assert_allclose(U1, U0, rtol=0, atol=1e-6)
        there, here = far["controllers"][key], near["controllers"][key]
        assert there["cost"] == pytest.approx(here["cost"], rel=1e-7)
        assert there["metrics"] == pytest.approx(here["metrics"], rel=1e-6, abs=1e-8)


@pytest.mark.parametrize(
    "command, option",
    [("solve", "--json"), ("compare", "--json"), ("export", "--out"), ("tune", "--out"), ("tune", "--json")],
)
def test_an_output_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys, command, option):
    """Trial: `tune --out FOLDER` ran every trial, then crashed (IsADirectoryError, exit 1, the tuning lost);
    `compare --json FOLDER` and a 300-character or /proc file name crashed too."""
    from pathlib import Path

    from app.cli import main

    noisy = ["--set", "plant.process_noise.x=0.01"]
    base = {
        "solve": ["solve", "--quiet"],
        "compare": ["compare", *noisy, "--runs", "2", "--jobs", "1"],
        "export": ["export", "--controller", "ilqr", "--format", "json"],
        "tune": ["tune", *noisy, "--trials", "2", "--runs", "2", "--jobs", "1", "--quiet"],
    }[command]
    if command == "tune" and option == "--json":
        base = [*base, "--out", str(tmp_path / "tuned.yaml")]
    targets = [
        (tmp_path, "is a folder"),
        (tmp_path / ("a" * 300 + ".json"), "the file name has 305 bytes; at most 241 fit here"),
        (tmp_path / ("a" * 245 + ".json"), "has 250 bytes; at most 241 fit here (the file is written through a"),
        (tmp_path / "no_such_folder" / ".." / "x.json", "does not exist"),  # review: the write takes the path as given
    ]
    if Path("/proc/version").exists():  # a folder that takes no new file, even from root
        targets.append((Path("/proc/version"), "cannot write /proc/version: no file can be created in /proc"))
    for target, says in targets:
        assert main([*base, option, str(target)]) == 2
        captured = capsys.readouterr()
        assert f"tracktune: {option}: " in captured.err and says in captured.err, captured.err
        assert "Traceback" not in captured.err and "trial" not in captured.out + captured.err  # before any trial
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary file left
