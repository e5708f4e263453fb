"""Paths: shapes, resampling, files and the forward-difference reference construction."""

import json

import numpy as np
import pytest
import yaml

import paths
from solvers import MODELS, get_model

from conftest import DATA, REFERENCE_NAMES


@pytest.mark.parametrize("name", REFERENCE_NAMES)
def test_reference_files_waypoints_give_their_reference_arrays(name):
    data = json.loads((DATA / f"{name}.json").read_text())
    kin = paths.kinematics(np.array(data["waypoints"]), data["dt"])
    r, ur = get_model(data["model"]["name"]).lift_reference(kin.positions, kin.headings, kin.speeds, kin.turn_rates)
    # to a few ulps of the values (up to ~10): numpy's sin, cos and arctan2 differ by an ulp between releases
    np.testing.assert_allclose(r, data["reference"]["states"], rtol=0, atol=1e-14)
    np.testing.assert_allclose(ur, data["reference"]["controls"], rtol=0, atol=1e-14)
    # the paper's bell, sampled evenly in its abscissa, is the file's waypoints
    bell = paths.waypoints("bell", data["N"], spacing="parameter")
    np.testing.assert_allclose(bell, data["waypoints"], rtol=0, atol=1e-13)


def rollout_from_first(model, r, ur, dt):
    X = [r[0]]
    for u in ur:
        X.append(model.step(X[-1], u, dt))
    return np.array(X)


@pytest.mark.parametrize("shape", sorted(paths.SHAPES))
@pytest.mark.parametrize("model_name", sorted(MODELS))
def test_reference_is_reproduced_by_the_model_for_every_shape(shape, model_name):
    model, dt = get_model(model_name), 0.05
    points = paths.waypoints(shape, 60)
    kin = paths.kinematics(points, dt)
    r, ur = model.lift_reference(kin.positions, kin.headings, kin.speeds, kin.turn_rates)
    assert r.shape == (60, model.n) and ur.shape == (59, model.m)
    np.testing.assert_allclose(rollout_from_first(model, r, ur, dt), r, rtol=0, atol=1e-12)
    assert np.all(np.abs(np.diff(kin.headings)) < np.pi), "headings are unwrapped"


@pytest.mark.parametrize("shape", sorted(set(paths.SHAPES) - {"square"}))
def test_arc_length_resampling_is_even(shape):
    points = paths.waypoints(shape, 80)
    chords = np.hypot(*np.diff(points, axis=0).T)
    assert len(points) == 80
    np.testing.assert_allclose(chords, chords.mean(), rtol=1e-2)  # chords are shorter than arcs where curved
    # on a polyline, resampling is exactly even in arc length
    line = paths.resample(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]]), 9)
    np.testing.assert_allclose(np.hypot(*np.diff(line, axis=0).T), 0.5, rtol=1e-12)


def test_square_keeps_sharp_corners_and_perimeter():
    points = paths.waypoints("square", 41, side=4.0)  # spacing 0.4 m lands on the corners
    for corner in ([4, 0], [4, 4], [0, 4]):
        assert np.min(np.hypot(*(points - corner).T)) < 1e-9
    kin = paths.kinematics(points, 0.1)
    assert kin.length == pytest.approx(16.0, rel=1e-9)
    assert np.max(np.abs(kin.turn_rates)) == pytest.approx(np.pi / 2 / 0.1, rel=1e-6)


def test_larger_N_at_the_same_dt_is_a_slower_reference():
    slow, fast = (
        paths.kinematics(paths.waypoints("bell", 500), 0.1),
        paths.kinematics(paths.waypoints("bell", 100), 0.1),
    )
    assert slow.length == pytest.approx(fast.length, rel=1e-3)
    assert slow.duration == pytest.approx(49.9) and fast.duration == pytest.approx(9.9)
    assert slow.mean_speed < fast.mean_speed / 4


def test_repeated_waypoints_are_stops_with_heading_held(tmp_path):
    file = tmp_path / "stops.csv"
    file.write_text("x,y\n0,0\n1,0\n1,0\n1,0\n1,1\n2,1\n")
    points = paths.load_waypoints(file)
    assert points.shape == (6, 2), "used exactly as given"
    kin = paths.kinematics(points, 0.5)
    assert kin.stops == [1, 2]
    np.testing.assert_allclose(kin.speeds, [2, 0, 0, 2, 2])
    np.testing.assert_allclose(kin.headings, [0, 0, 0, np.pi / 2, 0, 0])
    for name in MODELS:
        model = get_model(name)
        r, ur = model.lift_reference(kin.positions, kin.headings, kin.speeds, kin.turn_rates)
        np.testing.assert_allclose(rollout_from_first(model, r, ur, 0.5), r, atol=1e-12)


def test_leading_stop_takes_the_first_moving_heading():
    kin = paths.kinematics(np.array([[0, 0], [0, 0], [0, 1], [0, 2]]), 1.0)
    np.testing.assert_allclose(kin.headings, np.pi / 2)


def test_yaml_waypoint_file(tmp_path):
    file = tmp_path / "w.yaml"
    file.write_text("- [0, 0]\n- [1, 0.5]\n- [2, 0]\n")
    np.testing.assert_array_equal(paths.load_waypoints(file), [[0, 0], [1, 0.5], [2, 0]])


def test_a_comma_separated_file_aligned_by_tabs_still_reads():
    """Review: trying tabs before commas read `0.0,<tab>0.0` as one cell `0.0,`."""
    points = [[0.0, 0.0], [1.5, 0.5], [3.25, -1.0]]
    text = "x,\ty\n" + "\n".join(f"{x},\t{y}" for x, y in points) + "\n"
    np.testing.assert_array_equal(paths.parse_waypoints(text, "csv"), points)


@pytest.mark.parametrize("sep", [";", "\t"])
def test_a_spreadsheet_export_with_decimal_commas_reads_as_its_numbers(tmp_path, sep):
    """A spreadsheet in a German or French locale writes `1,5` for 1.5 and separates its columns by `;` (or tabs)."""
    points = [[0.0, 0.0], [1.5, 0.5], [3.25, 1.5], [4.5, -1.0]]
    file = tmp_path / "track.csv"
    rows = [f"{x};{y}".replace(".", ",").replace(";", sep) for x, y in points]
    file.write_text(f"x_m{sep}y_m\n" + "\n".join(rows) + "\n")
    np.testing.assert_array_equal(paths.load_waypoints(file), points)


@pytest.mark.parametrize(
    "text, suffix, message",
    [
        ("0,0\n1,1\n", ".csv", "at least 3 points"),
        ("0,0\n1,nan\n2,2\n", ".csv", "line 2: x and y must be finite"),
        ("0,0\n0,0\n0,0\n", ".csv", "no length"),
        ("0,0\n1,1\n2e7,2\n", ".csv", "line 3: a coordinate is beyond"),
        ("0,0\n1,1,1\n2,2\n", ".csv", "line 2: expected 2 values like line 1, got 3"),
        ("x,y\n0,0\nfoo,1\n2,2\n", ".csv", "line 3: expected a number in column 1"),
        ("# x y\n\n0 0\n1 1\n2 2e\n", ".txt", "line 5: expected a number in column 2"),
        ("x;y\nz;w\n0;0\n", ".csv", "line 2: expected numbers"),
        ("x,y,z\n0,0\n1,1\n", ".csv", "line 1: the header names 3 columns but line 2 has 2"),
        ("# only comments\n", ".csv", "no data lines"),
        ("x,y\n0,0,0,0\n1,5,0,5\n3,0,1,5\n", ".csv", "line 2: 4 values where the header .line 1. names 2 .decimal"),
        ("a,b\n0,0,0,0\n1,5,0,5\n3,0,1,5\n", ".csv", "header names 2 columns but line 2 has 4 .decimal commas\\?"),
        ("0,0 0,0\n1,5 0,5\n3,0 1,5\n", ".txt", "line 1: expected a number in column 2 .decimal commas\\? .* or tabs"),
        ("# x_m,y_m\n0,5,1,5\n1,5,2,5\n3,0,1,5\n", ".csv", "line 2: 4 values where the header .line 1. names 2"),
        ("x;y\n691.000,5;5.334.000,25\n1;2\n2;3\n", ".csv", "line 2: expected a number in column 1 .thousands"),
        ("x;y\n1;2\n2;3\n3;691.000,5\n", ".csv", "line 4: expected a number in column 2 .thousands"),
        ("5\n6\n7\n", ".csv", "line 1: expected at least 2 values"),
        ("{a: 1}", ".yaml", "expected a YAML list of \\[x, y\\] rows"),
        ("- [0, 0]\n- [1, true]\n- [2, 2]\n", ".yaml", "point 2: every coordinate must be a number"),
        ("- [0, 0]\n- [1, 1e7]\n- [2, 2]\n", ".yaml", "point 2: .* .'1e7' is text to YAML"),
        ("- [0, 0\n", ".yaml", "line 2: not valid YAML"),
        ("- &p [0, 0]\n- [1, 1]\n- *p\n", ".yaml", "line 3: YAML aliases .\\*name. are refused"),
        ("poses:\n- pose: {position: {x: 0}}\n", ".yaml", "poses\\[0\\]: expected pose.position.x"),
    ],
)
def test_bad_paths_say_what_is_wrong(tmp_path, text, suffix, message):
    file = tmp_path / f"bad{suffix}"
    file.write_text(text)
    with pytest.raises(paths.PathError, match=message) as info:
        paths.load_waypoints(file)
    assert str(file) in str(info.value)


@pytest.mark.parametrize(
    "text, where",
    [
        ("- [0, 0]\n- [1, @1]\n", (2, 7)),  # a character that cannot start a token
        ("a: 1\n  b: 2\n", (2, 4)),  # a mapping value where none is allowed
        ("- [0, 0\n", (2, 1)),  # an unclosed list: noticed at the end
    ],
)
def test_yaml_position_is_the_problem_line_and_column_from_1(text, where):
    with pytest.raises(yaml.YAMLError) as info:
        yaml.load(text, Loader=paths.NoAliasLoader)  # noqa: S506 - a SafeLoader subclass
    assert paths.yaml_position(info.value) == where
    assert paths.yaml_position(yaml.YAMLError("no position")) is None


def test_unreadable_files(tmp_path):
    with pytest.raises(paths.PathError, match="cannot read"):
        paths.load_waypoints(tmp_path / "missing.csv")
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(paths.PathError, match="not UTF-8"):
        paths.load_waypoints(binary)


def test_shape_errors_name_the_field():
    with pytest.raises(paths.PathError, match="path.shape: unknown shape 'blob'"):
        paths.waypoints("blob", 10)
    with pytest.raises(paths.PathError, match="path.waypoints: a path needs at least 3"):
        paths.waypoints("bell", 2)
