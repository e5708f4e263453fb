"""Track files as published, speed profiles, closed tracks, bounds, degenerate paths and the
waypoint cap; solutions on real tracks pass the reference problems' checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

import paths
from app.config import Config, ConfigError, dump_yaml, parse_yaml
from app.session import build_scenario, config_path, solve, with_uploaded_path
from solvers import cost_gradient, rollout

from test_solvers import assert_closed_loop_consistent, assert_gains_match_scipy_dare

# CI runs in a fresh clone with a copy of shared/ beside it; locally the worktree sits beside it too
SHARED_TRACKS = Path(__file__).resolve().parents[1].parent / "shared" / "tracks"
needs_tracks = pytest.mark.skipif(not SHARED_TRACKS.is_dir(), reason="shared/tracks is not beside the clone")

# a small closed track: an oval about 8.6 x 4 m, 120 points ~0.16 m apart, the last one a spacing short of the first
_u = np.linspace(0.0, 2 * np.pi, 121)[:-1]
RING = np.column_stack([4.0 * np.cos(_u) + 0.3 * np.cos(3 * _u), 2.0 * np.sin(_u)])
RIGHT, LEFT = 0.5 + 0.1 * np.sin(_u), 0.7 + 0.0 * _u
SPEED = 1.0 + 0.5 * np.cos(_u)


def _rows(*cols, fmt="{:.9g}", sep=","):
    return "\n".join(sep.join(fmt.format(v) for v in row) for row in np.column_stack(cols)) + "\n"


FORMATS = {
    # F1TENTH centerline: '# x_m, y_m, w_tr_right_m, w_tr_left_m', comma + space
    "centerline.csv": "# x_m, y_m, w_tr_right_m, w_tr_left_m\n" + _rows(RING[:, 0], RING[:, 1], RIGHT, LEFT, sep=", "),
    # F1TENTH raceline: '#' id lines, then a header, semicolons, speed in vx_mps
    "raceline.csv": "# 0a052374\n# 603fd39\n# s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2\n"
    + _rows(_u, RING[:, 0], RING[:, 1], _u, _u, SPEED, 0 * _u, sep=";"),
    # TUM racetrack database: '# x_m,y_m'
    "tum.csv": "# x_m,y_m\n" + _rows(RING[:, 0], RING[:, 1]),
    "plain_header.csv": "x,y\n" + _rows(RING[:, 0], RING[:, 1]),
    "whitespace.txt": "# recorded path\n" + _rows(RING[:, 0], RING[:, 1], fmt="{:>14.9g}", sep="   "),
    "tabs.tsv": "X\tY\tSpeed\n" + _rows(RING[:, 0], RING[:, 1], SPEED, sep="\t"),
    "named_out_of_order.csv": "t,Y,X,v\n" + _rows(_u, RING[:, 1], RING[:, 0], SPEED),
    "unnamed_columns.csv": _rows(RING[:, 0], RING[:, 1], _u),
    "list.yaml": yaml.safe_dump([[float(x), float(y)] for x, y in RING]),
    "ros_path.yaml": yaml.safe_dump(
        {
            "header": {"frame_id": "map", "stamp": {"secs": 0, "nsecs": 0}},
            "poses": [
                {
                    "header": {"frame_id": "map"},
                    "pose": {
                        "position": {"x": float(x), "y": float(y), "z": 0.0},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    },
                }
                for x, y in RING
            ],
        }
    )
    + "---\n",  # rostopic echo ends each message with ---
}
HAS_SPEED = {"raceline.csv", "tabs.tsv", "named_out_of_order.csv"}


@pytest.mark.parametrize("name", sorted(FORMATS))
def test_every_format_reads_the_files_x_y_and_columns(tmp_path, name):
    file = tmp_path / name
    file.write_text(FORMATS[name])
    track = paths.load_track(file)
    np.testing.assert_allclose(track.points, RING, rtol=1e-8, atol=1e-8)
    assert (track.speeds is not None) == (name in HAS_SPEED)
    if track.speeds is not None:
        np.testing.assert_allclose(track.speeds, SPEED, rtol=1e-8)
    if name == "centerline.csv":
        np.testing.assert_allclose(track.half_widths, np.column_stack([RIGHT, LEFT]), rtol=1e-8)
        assert set(track.columns) == {"w_tr_right_m", "w_tr_left_m"}
    if name == "raceline.csv":
        assert set(track.columns) == {"s_m", "psi_rad", "kappa_radpm", "vx_mps", "ax_mps2"}
    assert not track.points.flags.writeable, "a Track is immutable"
    # the CLI's route: path.shape=file --set path.file=..., scaled by path.scale
    config = Config({"path.shape": "file", "path.file": str(file), "path.scale": 0.5, "path.waypoints": None})
    scenario = build_scenario(config)
    np.testing.assert_allclose(scenario.waypoints[: len(RING)], 0.5 * RING, rtol=1e-8, atol=1e-8)
    assert scenario.closed, "the ends are one spacing apart: a closed track"
    np.testing.assert_allclose(scenario.waypoints[-1], scenario.waypoints[0], atol=1e-12)
    assert "closed" in scenario.describe()


@pytest.mark.parametrize("name", sorted(FORMATS))
def test_every_format_uploads_and_its_export_loads_back(name):
    config = with_uploaded_path(Config(), f"folder/{name}", FORMATS[name].encode())
    assert config["path.file"] == name
    again = parse_yaml(dump_yaml(config.replace({"path.speed": 0.8})))
    assert again == config.replace({"path.speed": 0.8}), "Export YAML is self-contained and loads back"
    track = paths.Track.from_rows(again["path.points"])
    np.testing.assert_allclose(track.points, RING, rtol=1e-8, atol=1e-8)
    assert (track.speeds is not None) == (name in HAS_SPEED)
    assert (track.half_widths is not None) == (name == "centerline.csv")
    if name in HAS_SPEED:
        scenario = build_scenario(again.replace({"path.speed_profile": "file", "path.speed_scale": 0.5}))
        k = scenario.kinematics
        # the planned speed follows the column, scaled (interpolated along the arc; chords are shorter)
        assert 0.5 * SPEED.min() * 0.95 < k.speeds.min() and k.speeds.max() < 0.5 * SPEED.max() * 1.01


def test_errors_name_file_and_line_and_never_echo_content(tmp_path):
    secret = "root:x:0:0"
    cases = {
        "a.csv": f"x,y\n0,0\n1,{secret}\n2,2\n",
        "b.csv": f"x,y\n0,0\n{secret},1\n",
        "c.yaml": f"- [0, 0]\n- [1, {secret}\n",
        "d.yaml": f"poses:\n- pose: {{position: {{x: 0, y: {secret}}}}}\n",
        "e.csv": f"{secret}\n{secret}\n",
    }
    expected = {
        "a.csv": "line 3: expected a number in column 2",
        "b.csv": "line 3: expected a number in column 1",
        "c.yaml": "line 3: not valid YAML",  # where the parser noticed: the end of the unclosed list
        "d.yaml": "poses[0].pose.position: x and y must be numbers",
        "e.csv": "line 2: expected numbers",
    }
    for name, text in cases.items():
        file = tmp_path / name
        file.write_text(text)
        with pytest.raises(paths.PathError) as info:
            paths.load_track(file)
        message = str(info.value)
        assert str(file) in message and expected[name] in message, message
        assert secret not in message and "0:0" not in message, message
        with pytest.raises(ConfigError) as upload:
            with_uploaded_path(Config(), name, text.encode())
        assert secret not in str(upload.value) and upload.value.errors[0][0] == "path.points"


def test_yaml_aliases_are_refused():
    bomb = "a: &a [1, 1]\nposes: [*a, *a]\n"
    with pytest.raises(paths.PathError, match="line 2: YAML aliases .\\*name. are refused"):
        paths.parse_track(bomb, "yaml", "bomb.yaml")


def _ring_config(**updates):
    rows = [[float(x), float(y), float(r), float(w)] for x, y, r, w in np.column_stack([RING, RIGHT, LEFT])]
    return Config({"path.shape": "file", "path.points": rows, "path.waypoints": None, **updates})


@pytest.mark.parametrize("dt, speed", [(0.1, 0.5), (0.05, 2.0), (0.2, 1.3)])
def test_constant_speed_sets_the_waypoint_count_and_speed(dt, speed):
    scenario = build_scenario(_ring_config(**{"path.speed": speed, "dt": dt}))
    closed_ring = np.vstack([RING, RING[:1]])
    length = float(np.hypot(*np.diff(closed_ring, axis=0).T).sum())
    N = len(scenario.waypoints)
    assert N == round(length / (speed * dt)) + 1
    # one waypoint per dt along the polyline: chord speeds are the speed, stretched by at most half a step
    # over the lap, and shortened where a chord cuts a polyline vertex (at most 1.5% on this ring's ends)
    np.testing.assert_allclose(scenario.kinematics.speeds, speed, rtol=0.5 / (N - 1) + 1.5e-2)
    np.testing.assert_allclose(scenario.waypoints[-1], scenario.waypoints[0], atol=1e-12)
    assert scenario.kinematics.duration == pytest.approx((N - 1) * dt)


def test_laps_repeat_a_closed_track_and_refuse_an_open_one():
    one = build_scenario(_ring_config(**{"path.speed": 1.0}))
    three = build_scenario(_ring_config(**{"path.speed": 1.0, "path.laps": 3}))
    assert three.kinematics.length == pytest.approx(3 * one.kinematics.length, rel=1e-3)
    assert "closed (3 laps)" in three.describe()
    with pytest.raises(ConfigError, match="path.laps: more than one lap needs a closed path"):
        build_scenario(Config({"path.shape": "bell", "path.laps": 2, "path.speed": 1.0}))
    opened = build_scenario(_ring_config(**{"path.closed": "open"}))
    assert not opened.closed and len(opened.waypoints) == len(RING)


def test_curvature_profile_respects_the_lateral_and_longitudinal_limits():
    """At the profile's nodes v^2 |kappa| <= a_lat and |v dv/ds| <= a_max hold exactly (up to
    round-off); at the waypoints, v omega (centred speed) stays within 3% of a_lat and the
    speed changes by at most a_max dt (+ 3%): the discretization of turn and speed at 0.1 s."""
    a_lat, a_max = 0.8, 0.4
    for shape in ("bell", "figure_eight", "circle", "sine"):
        track = paths.shape_track(shape)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(track.points, axis=0).T))])
        kappa = np.abs(paths.curvature(track.points, paths.is_closed(track.points)))
        with np.errstate(divide="ignore"):
            v = np.minimum(2.0, np.sqrt(a_lat / kappa))
        v = paths.timing.limit_acceleration(s, v, a_max, paths.is_closed(track.points))
        assert np.all(v**2 * kappa <= a_lat * (1 + 1e-12))
        assert np.all(np.abs(np.diff(v**2)) / (2 * np.diff(s)) <= a_max * (1 + 1e-9))
        config = Config(
            {
                "path.shape": shape,
                "path.speed": 2.0,
                "path.speed_profile": "curvature",
                "path.max_lateral_accel": a_lat,
                "path.max_accel": a_max,
            }
        )
        k = build_scenario(config).kinematics
        centred = 0.5 * (k.speeds[:-1] + k.speeds[1:])
        assert np.max(np.abs(centred * k.turn_rates[:-1])) <= a_lat * 1.03, shape
        assert np.max(np.abs(np.diff(k.speeds))) <= a_max * config["dt"] * 1.03, shape
        assert k.speeds.max() <= 2.0 * (1 + 1e-3)
    # a circle of radius 3 m at a_lat 0.8: v = sqrt(0.8 * 3) everywhere, below the 2 m/s cap
    circle = build_scenario(
        Config(
            {
                "path.shape": "circle",
                "path.speed": 2.0,
                "path.speed_profile": "curvature",
                "path.max_lateral_accel": a_lat,
            }
        )
    )
    N = len(circle.waypoints)  # the speed is stretched by at most half a step over the path
    np.testing.assert_allclose(circle.kinematics.speeds, np.sqrt(a_lat * 3.0), rtol=0.5 / (N - 1) + 1e-3)


def test_profiles_name_what_they_need():
    with pytest.raises(ConfigError, match="path.speed: required"):
        build_scenario(Config({"path.speed_profile": "curvature"}))
    with pytest.raises(ConfigError, match="path.speed_profile: 'file' needs a speed column"):
        build_scenario(_ring_config(**{"path.speed_profile": "file"}))
    with pytest.raises(ConfigError, match="path.spacing: 'parameter'"):
        build_scenario(Config({"path.spacing": "parameter", "path.speed": 1.0}))


def test_half_widths_give_edges_and_track_metrics():
    scenario = build_scenario(_ring_config(**{"path.speed": 1.0}))
    left, right = scenario.edges
    N = len(scenario.waypoints)
    assert left.shape == right.shape == (N, 2)
    w = scenario.half_widths
    np.testing.assert_allclose(np.hypot(*(left - scenario.waypoints).T), w[:, 1], rtol=1e-12)
    np.testing.assert_allclose(np.hypot(*(right - scenario.waypoints).T), w[:, 0], rtol=1e-12)
    # the ring runs counter-clockwise: the left edge is inside, nearer the centre
    assert np.all(np.hypot(*left.T) < np.hypot(*right.T))
    # a loop that drives on the left edge, then 1.5 half-widths out to the right
    X = np.zeros((N, 7))
    X[:, :2] = left
    assert scenario.track_metrics(X)["max_track_fraction"] == pytest.approx(1.0, abs=0.02)
    X[:, :2] = scenario.waypoints + 1.5 * (right - scenario.waypoints)
    metrics = scenario.track_metrics(X)
    assert metrics["max_track_fraction"] == pytest.approx(1.5, abs=0.03) and metrics["knots_outside_track"] == N
    # the solution carries them
    solution = solve(scenario)
    for name, result in solution.results().items():
        assert 0.0 <= result["max_track_fraction"] < 1.0, name
        assert result["knots_outside_track"] == 0, name
    assert "max_track_fraction" not in solve(build_scenario(Config())).results()["ilqr"]


def test_degenerate_paths_are_refused_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match=r"path.waypoints: the path has no length: all 3 points lie within"):
        build_scenario(Config({"path.shape": "figure_eight", "path.waypoints": 3}))
    tiny = tmp_path / "tiny.csv"
    tiny.write_text("0,0\n0.0001,0\n0.0002,0.0001\n")
    with pytest.raises(ConfigError, match="path.file: .*no length"):
        build_scenario(Config({"path.shape": "file", "path.file": str(tiny), "path.waypoints": None}))
    with pytest.raises(ConfigError, match="path.points: .*no length"):
        with_uploaded_path(Config(), "t.csv", b"1,1\n1,1\n1,1\n1,1\n")


def test_near_duplicates_are_repeated_points_not_sideways_jumps(tmp_path):
    """Two points 1e-12 m apart sideways would be a 17 rad/s turn; below DUPLICATE_TOLERANCE x
    the median spacing they are one point held for a step."""
    file = tmp_path / "dup.csv"
    file.write_text("x,y\n0,0\n0.1,0\n0.2,0\n0.2,1e-12\n0.3,0.01\n0.4,0.02\n0.5,0.02\n")
    scenario = build_scenario(Config({"path.shape": "file", "path.file": str(file), "path.waypoints": None}))
    kin = scenario.kinematics
    assert kin.stops == [2]
    assert np.abs(kin.turn_rates).max() < 1.5  # the file's own turns: 0.1 rad over 0.1 s
    solution = solve(scenario)
    gains = np.abs(solution.lqr.gains).max(axis=(1, 2))
    assert gains.max() < 5 * np.median(gains)


def test_waypoint_cap_applies_to_files_used_as_given_and_to_speeds(tmp_path):
    long = tmp_path / "long.csv"
    x = np.arange(paths.MAX_WAYPOINTS + 1) * 0.01
    long.write_text(_rows(x, np.sin(x)))
    with pytest.raises(ConfigError, match="path.waypoints: the path has 20001 points; at most 20000"):
        build_scenario(Config({"path.shape": "file", "path.file": str(long), "path.waypoints": None}))
    assert (
        len(build_scenario(Config({"path.shape": "file", "path.file": str(long), "path.waypoints": 500})).waypoints)
        == 500
    )
    with pytest.raises(ConfigError, match="path.speed: .* needs 24\\d\\d\\d waypoints; at most 20000"):
        build_scenario(Config({"path.shape": "bell", "path.speed": 0.005, "dt": 0.1}))
    with pytest.raises(ConfigError, match="path.waypoints: .*allowed: \\[3, 20000\\]"):
        Config({"path.waypoints": 20001})


def test_smoothing_stays_within_its_tolerance():
    rng = np.random.default_rng(3)
    noisy = RING + rng.normal(scale=0.01, size=RING.shape)
    rows = noisy.tolist()
    rough = build_scenario(Config({"path.shape": "file", "path.points": rows, "path.speed": 1.0}))
    smooth = build_scenario(
        Config({"path.shape": "file", "path.points": rows, "path.speed": 1.0, "path.smoothing": 0.01})
    )
    # the file's points lie within the tolerance of the smoothed path (RMS; distance to a fine resampling)
    fine = paths.resample(smooth.waypoints, 20 * len(smooth.waypoints))
    d = np.array([np.hypot(*(fine - p).T).min() for p in noisy])
    assert np.sqrt(np.mean(d**2)) <= 0.0101 and d.max() < 0.05
    assert np.abs(smooth.kinematics.turn_rates).max() < 0.5 * np.abs(rough.kinematics.turn_rates).max()
    with pytest.raises(ConfigError, match="path.smoothing: 10 m smooths the path away"):
        build_scenario(Config({"path.shape": "file", "path.points": rows, "path.speed": 1.0, "path.smoothing": 10.0}))


def test_shapes_by_count_are_unchanged_and_closed_shapes_are_detected():
    for shape in paths.SHAPES:
        driven = config_path(Config({"path.shape": shape}))
        np.testing.assert_array_equal(driven.waypoints, paths.waypoints(shape, 100))
        assert driven.closed == (shape in ("circle", "figure_eight", "square")), shape


@needs_tracks
@pytest.mark.parametrize(
    "name, delimiter, xy",
    [
        ("f1tenth_Silverstone_centerline.csv", ",", [0, 1]),
        ("f1tenth_Sepang_raceline.csv", ";", [1, 2]),
        ("tum_Spielberg_track.csv", ",", [0, 1]),
        ("tum_Catalunya_raceline.csv", ",", [0, 1]),
    ],
)
def test_published_tracks_read_as_numpy_reads_them(name, delimiter, xy):
    file = SHARED_TRACKS / name
    expected = np.loadtxt(file, delimiter=delimiter, comments="#")
    track = paths.load_track(file)
    np.testing.assert_array_equal(track.points, expected[:, xy])
    config = Config({"path.shape": "file", "path.file": str(file), "path.scale": 0.05, "path.waypoints": None})
    scenario = build_scenario(config)
    assert scenario.closed
    np.testing.assert_allclose(scenario.waypoints[: len(expected)], 0.05 * expected[:, xy], rtol=1e-14)
    if "w_tr_right_m" in track.columns:
        assert scenario.edges is not None
    if name.startswith("f1tenth_Sepang"):
        np.testing.assert_array_equal(track.speeds, expected[:, 5])


@needs_tracks
def test_solutions_on_a_real_track_pass_the_reference_checks():
    """Spielberg (TUM) at 1/20 scale, curvature profile capped at 1.5 m/s: dynamics, scipy's
    DARE gains and iLQR stationarity, as on the reference problems."""
    config = Config(
        {
            "path.shape": "file",
            "path.file": str(SHARED_TRACKS / "tum_Spielberg_track.csv"),
            "path.scale": 0.05,
            "path.speed": 1.5,
            "path.speed_profile": "curvature",
            "path.smoothing": 0.01,
            "dt": 0.2,
            "initial_offset.dx": 0.05,  # the track is 0.6 m wide at this scale
            "initial_offset.dy": -0.05,
        }
    )
    scenario = build_scenario(config)
    problem = scenario.problem
    assert 600 < problem.N < 900
    X = rollout(problem, problem.ur, x0=problem.r[0])
    assert np.abs(X - problem.r).max() < 1e-9, "the reference is a trajectory of the model"
    solution = solve(scenario)
    assert_gains_match_scipy_dare(problem, solution.lqr.gains, every=97, rtol=1e-8)
    for result in (solution.lqr, solution.ilqr):
        assert_closed_loop_consistent(problem, result)
    assert solution.ilqr.status.converged, solution.ilqr.stats
    assert np.abs(cost_gradient(problem, solution.ilqr.plan_controls)).max() < 1e-5
    assert solution.ilqr.cost <= solution.lqr.cost
    assert solution.results()["ilqr"]["knots_outside_track"] == 0


@pytest.mark.parametrize("name", sorted(FORMATS))
def test_every_format_solves_from_the_cli(tmp_path, capsys, name):
    from app.cli import main

    file = tmp_path / name
    file.write_text(FORMATS[name])
    out = tmp_path / "out.json"
    sets = ["path.shape=file", f"path.file={file}", "path.speed=2.0", "path.speed_profile=curvature"]
    code = main(["solve", *[a for s in sets for a in ("--set", s)], "--quiet", "--json", str(out)])
    assert code == 0, capsys.readouterr().err
    doc = yaml.safe_load(out.read_text())
    assert doc["config"]["path"]["speed"] == 2.0
    assert len(doc["reference"]["states"]) > 100


def test_a_bad_track_file_is_exit_2_naming_the_line(tmp_path, capsys):
    from app.cli import main

    file = tmp_path / "bad.csv"
    file.write_text("x,y\n0,0\n1,secret\n2,0\n")
    code = main(["solve", "--set", "path.shape=file", "--set", f"path.file={file}", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "path.file" in err and "line 3: expected a number in column 2" in err
    assert "secret" not in err and "Traceback" not in err


def test_dashboard_refuses_an_undrivable_speed_and_shows_the_path_info(dashboard):
    d = dashboard
    before = d.solution
    d.controls["path.speed"].commit("0.001")  # the bell at 1 mm/s: 122,000 waypoints
    assert "path.speed" in d.status.content and "at most 20000" in d.status.content
    assert d.config["path.speed"] == 0.0 and d.solution is before
    d.controls["path.shape"].main.value = "circle"
    d.controls["path.speed"].commit("0.5")
    assert d.wait_idle(60)
    info = d.derived.content
    assert d.solution.scenario.config["path.speed"] == 0.5
    assert (
        "nominal speed 0.50" in info and "closed" in info and f"{len(d.solution.scenario.waypoints)} waypoints" in info
    )
