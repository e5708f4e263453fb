"""The config: one parameter table, validation with named errors, YAML round trips."""

import re
import subprocess

import numpy as np
import pytest
import yaml

import paths
from app.config import MAX_CONFIG_BYTES, Config, ConfigError, dump_yaml, load_yaml, parse_yaml, save_yaml
from app.params import PARAMS
from app.session import build_scenario, solve

from conftest import load_reference, tracktune_command


def test_defaults_are_the_papers_setting():
    """With the bell sampled as in the paper, the default config *is* the reference problem."""
    scenario = build_scenario(Config({"path.spacing": "parameter"}))
    problem, data = load_reference("bell_diffdrive7_N100")
    for name in ("r", "ur", "Q", "R", "Qf", "x0"):
        np.testing.assert_allclose(getattr(scenario.problem, name), getattr(problem, name), rtol=0, atol=1e-11)
    assert scenario.problem.dt == problem.dt and scenario.problem.model.name == "diffdrive7"
    solution = solve(scenario)
    assert solution.lqr.cost == pytest.approx(data["lqr"]["cost"], rel=1e-10)
    assert solution.ilqr.cost <= solution.lqr.cost
    assert solution.ilqr.cost == pytest.approx(data["optimum"]["J"], rel=1e-6)


def test_every_parameter_is_declared_with_range_and_help():
    for p in PARAMS.values():
        assert p.help and p.group
        if p.kind in ("float", "int"):
            assert p.min <= p.default <= p.max, p.key
        if p.kind == "choice":
            assert p.default in p.choices
    assert Config() == Config.from_nested(Config().nested())


def test_weights_are_named():
    doc = Config().nested()
    assert doc["cost"]["Q"] == {"x": 10, "y": 10, "theta": 1, "v": 0.5, "omega": 0.5, "dv": 0.1, "domega": 0.1}
    assert doc["cost"]["R"] == {"v": 0.1, "omega": 0.1}


def test_several_errors_reported_together_naming_key_value_and_range():
    text = """
cost:
  Q: {x: -1, yy: 3}
  R: {v: 0}
ilqr: {tolerance: abc, max_iterations: 2.5, ddp: "maybe"}
dt: .nan
modle: unicycle3
path: {shape: circel}
"""
    with pytest.raises(ConfigError) as info:
        parse_yaml(text)
    errors = dict(info.value.errors)
    assert errors["cost.Q.x"] == "-1 is out of range; allowed: [0, 10000]"
    assert "did you mean 'cost.Q.y'" in errors["cost.Q.yy"]
    assert errors["cost.R.v"] == "0 is out of range; allowed: [0.0001, 1000]"
    assert "not a number" in errors["ilqr.tolerance"]
    assert "whole number" in errors["ilqr.max_iterations"]
    assert errors["ilqr.ddp"].startswith("'maybe' is not a boolean; allowed: true or false")
    assert "not finite" in errors["dt"]
    assert "did you mean 'model'" in errors["modle"]
    assert "did you mean 'circle'" in errors["path.shape"]
    assert len(errors) == 9


@pytest.mark.parametrize(
    "text, message",
    [
        ("- 1\n- 2\n", "expected a mapping of sections, got list"),
        ("42", "got int"),
        ("cost: 3", "cost: expected a section"),
        ("cost: {Q: [1, 2]}", "cost.Q: expected a section"),
        ("dt: [0.1]", "dt: expected a single value"),
        ("a: &x [1]\nb: *x\n", "aliases .\\*name. are refused"),
        ("!!python/object/apply:os.system ['true']", "not valid YAML"),
        ("dt: [[[[", "not valid YAML"),
        ("version: 2", "version: 2 is not supported"),
        ("path: {shape: file}", "path.file: required"),
        ("path: {waypoints: null}", "path.waypoints: null is only allowed"),
    ],
)
def test_malformed_documents_are_clear_errors(text, message):
    with pytest.raises(ConfigError, match=message):
        parse_yaml(text)


def test_bytes_and_size_limits():
    with pytest.raises(ConfigError, match="not UTF-8"):
        parse_yaml(b"dt: 0.1\n\xff\xfe")
    with pytest.raises(ConfigError, match="larger than"):
        parse_yaml(b"#" * (MAX_CONFIG_BYTES + 1))
    with pytest.raises(ConfigError, match="is empty"):
        parse_yaml(b"  \n# only a comment\n")


def test_yaml_11_exponent_strings_are_numbers():
    assert parse_yaml("ilqr: {tolerance: 1e-8}")["ilqr.tolerance"] == 1e-8


def test_save_load_round_trip_gives_the_same_config_and_results(tmp_path):
    config = Config(
        {
            "cost.Q.x": 25.0,
            "model": "unicycle3",
            "path.shape": "sine",
            "path.waypoints": 80,
            "ilqr.ddp": True,
            "initial_offset.dtheta": -0.2,
        }
    )
    solution = solve(build_scenario(config))
    file = tmp_path / "tuned.yaml"
    assert save_yaml(file, config, solution.results()) is None
    doc = yaml.safe_load(file.read_text())
    assert doc["version"] == 1 and doc["results"]["ilqr"]["cost"] == pytest.approx(solution.ilqr.cost)
    loaded = load_yaml(file)
    assert loaded == config
    again = solve(build_scenario(loaded))
    assert again.results()["ilqr"]["cost"] == solution.results()["ilqr"]["cost"]
    assert again.results()["lqr"]["rms_position_error"] == solution.results()["lqr"]["rms_position_error"]


def test_saving_over_a_file_keeps_a_backup(tmp_path):
    file = tmp_path / "tuned.yaml"
    save_yaml(file, Config({"cost.Q.x": 1.0}))
    backup = save_yaml(file, Config({"cost.Q.x": 2.0}))
    assert load_yaml(backup)["cost.Q.x"] == 1.0 and load_yaml(file)["cost.Q.x"] == 2.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tuned.yaml", "tuned.yaml.bak"]


def test_waypoint_file_is_used_as_given_unless_N_is_set(tmp_path):
    (tmp_path / "w.csv").write_text("0,0\n1,0\n2,0.5\n3,1\n4,1\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("path: {shape: file, file: w.csv}\n")
    config = load_yaml(cfg)
    assert config["path.waypoints"] is None
    assert len(build_scenario(config, base_dir=tmp_path).waypoints) == 5
    resampled = build_scenario(config.replace({"path.waypoints": 9}), base_dir=tmp_path)
    assert len(resampled.waypoints) == 9


def test_switching_to_a_file_uses_it_as_given_unless_N_is_set_too(tmp_path):
    """`--set path.shape=file --set path.file=F` on the defaults (100 waypoints for the bell) drives the
    file's own points, as an upload in the dashboard does; N set alongside resamples it."""
    (tmp_path / "w.csv").write_text("".join(f"{i},{0.1 * i * i}\n" for i in range(37)))
    switched = Config().replace({"path.shape": "file", "path.file": "w.csv"})
    assert Config()["path.waypoints"] == 100 and switched["path.waypoints"] is None
    assert len(build_scenario(switched, base_dir=tmp_path).waypoints) == 37
    with_n = Config().replace({"path.shape": "file", "path.file": "w.csv", "path.waypoints": 50})
    assert len(build_scenario(with_n, base_dir=tmp_path).waypoints) == 50
    # a config that already drives a file keeps its N when other settings change
    assert with_n.replace({"path.shape": "file", "dt": 0.05})["path.waypoints"] == 50
    printed = parse_yaml(dump_yaml(switched))  # `tracktune config` / the dashboard's export round-trip
    assert printed["path.waypoints"] is None


@pytest.mark.parametrize("n", [None, 9])
def test_a_document_and_a_replace_that_switch_to_a_file_agree_on_N(n):
    """One rule for both ways in: the file is used as given unless N is set alongside."""
    updates = {"path.shape": "file", "path.file": "w.csv"} | ({} if n is None else {"path.waypoints": n})
    doc = {"path": {k.removeprefix("path."): v for k, v in updates.items()}}
    assert Config.from_nested(doc)["path.waypoints"] == Config().replace(updates)["path.waypoints"] == n


@pytest.mark.parametrize("path", ["3", "[1, 2]", "file"])
def test_a_path_section_that_is_not_a_mapping_is_named(path):
    with pytest.raises(ConfigError) as info:
        parse_yaml(f"path: {path}\ndt: 0.1\n")
    assert info.value.errors == [("path", f"expected a section (mapping), got {yaml.safe_load(path)!r}")]


@pytest.mark.parametrize(
    "text, message",
    [
        ("- 1\n", "{file}: expected a mapping of sections, got list"),
        ("3\n", "{file}: expected a mapping of sections, got int"),
        ("plain words\n", "{file}: expected a mapping of sections, got str"),
        ("path: 3\n", "path: expected a section (mapping), got 3"),
    ],
)
def test_solve_on_a_yaml_file_that_is_not_a_config_exits_2_naming_what_is_wrong(tmp_path, text, message):
    file = tmp_path / "not_a_config.yaml"
    file.write_text(text)
    proc = subprocess.run(tracktune_command("solve", str(file)), capture_output=True, text=True, timeout=120)
    assert (proc.returncode, proc.stdout, proc.stderr) == (2, "", f"tracktune: {message.format(file=file)}\n")


def test_a_parsed_document_that_is_not_a_mapping_is_refused_at_the_top_level():
    with pytest.raises(ConfigError) as info:
        Config.from_nested([1, 2])
    assert info.value.errors == [("(top level)", "expected a mapping of sections, got list")]
    assert Config.from_nested(None) == Config()


def test_a_yaml_error_is_placed_at_the_same_line_in_a_config_and_in_a_track():
    """Both messages count lines (and the config's columns) from 1, where the parser stopped."""
    text = "- [0, 0]\n- [1, @1]\n- [2, 2]\n"
    line, column = 2, text.splitlines()[1].index("@") + 1
    with pytest.raises(ConfigError) as info:
        parse_yaml(text, "c.yaml")
    problem = "found character '@' that cannot start any token"
    assert info.value.errors == [("c.yaml", f"not valid YAML: {problem} at line {line}, column {column}")]
    with pytest.raises(paths.PathError) as track_info:
        paths.parse_track(text, "yaml", "t.yaml")
    assert str(track_info.value) == f"t.yaml, line {line}: not valid YAML"


def test_inline_points_are_written_one_line_each_and_read_back_exactly():
    points = tuple((0.1 * i, (0.1 * i) ** 2 / 7.0) for i in range(300))
    config = Config({"path.shape": "file", "path.points": points, "path.waypoints": None})
    text = dump_yaml(config)
    assert sum(line.lstrip().startswith("- [") for line in text.splitlines()) == len(points)
    assert len(text.splitlines()) < len(points) + 150
    assert parse_yaml(text) == config


def test_a_file_that_is_not_a_yaml_config_is_named_and_not_quoted(tmp_path):
    csv = tmp_path / "track.csv"
    csv.write_text("x,y\n1,2\n3,4\n")
    with pytest.raises(ConfigError, match=r"track\.csv: expected a mapping of sections, got str"):
        load_yaml(csv)
    broken = tmp_path / "broken.yaml"
    broken.write_text("cost:\n  Q: {x: [1, 2 secret\n")
    with pytest.raises(ConfigError) as info:
        load_yaml(broken)
    (key, message), = info.value.errors
    assert key.endswith("broken.yaml") and "line 3, column 1" in message and "secret" not in message


def test_missing_path_file_names_the_field(tmp_path):
    config = Config({"path.shape": "file", "path.file": str(tmp_path / "nope.csv")})
    with pytest.raises(ConfigError, match="path.file: .*cannot read"):
        build_scenario(config)


def test_dump_is_complete():
    doc = yaml.safe_load(dump_yaml(Config()))
    flat = Config.from_nested(doc)
    assert set(flat) == set(PARAMS)


def test_inline_points_round_trip_through_yaml_and_drive_the_path():
    from app.session import build_scenario, with_uploaded_path

    base = Config()
    csv_text = b"x,y\n0,0\n1,0.5\n2,1.5\n3,1.0\n4,0\n"
    config = with_uploaded_path(base, "my_track.csv", csv_text)
    assert config["path.shape"] == "file" and config["path.file"] == "my_track.csv"
    assert config["path.points"] == ((0.0, 0.0), (1.0, 0.5), (2.0, 1.5), (3.0, 1.0), (4.0, 0.0))
    again = parse_yaml(dump_yaml(config))
    assert again == config
    scenario = build_scenario(again)
    np.testing.assert_allclose(scenario.waypoints, np.array(config["path.points"]))


def test_bad_inline_points_name_the_field():
    from app.session import with_uploaded_path

    with pytest.raises(ConfigError, match="path.points"):
        Config({"path.points": [[0, 0], [1]]})
    with pytest.raises(ConfigError, match="path.points: .*line 3"):
        with_uploaded_path(Config(), "t.csv", b"0,0\n1,1\n2,oops\n")
    with pytest.raises(ConfigError, match="path.points: .*UTF-8"):
        with_uploaded_path(Config(), "t.csv", b"\xff\xfe0,0\n")


def test_a_refusal_shows_the_number_as_the_field_reads_it_and_a_range_that_is_inside():
    """Trial: a whole-number field echoed 25000.0 (the dashboard reads typed text as a float); the heading's range
    read [-3.14159, 3.14159] (pi rounded to the nearest), then [-3.141592, 3.141592] with 3.1415926 accepted
    beyond it: the range shows the bounds themselves, typing one is accepted, one ulp past it is refused."""
    from app.config import coerce

    with pytest.raises(ValueError, match=r"^25000 is out of range; allowed: \[3, 20000\]"):
        coerce(PARAMS["path.waypoints"], 25000.0)
    with pytest.raises(ValueError, match=r"^-1 is out of range"):
        coerce(PARAMS["plant.seed"], -1.0)
    # trial: a float field echoed -5.0 for -5 and 1000000000.0 for 1e9, an empty box "null is not allowed"
    for raw, shown in ((-5.0, "-5"), (1e9, "1e+09"), (123456.789, "123456.789")):
        with pytest.raises(ValueError, match=rf"^{re.escape(shown)} is out of range; allowed: \[0, 10000\]$"):
            coerce(PARAMS["cost.Q.x"], raw)
    with pytest.raises(ValueError, match=r"^a value is required \(null, or an empty box, is not allowed\)"):
        coerce(PARAMS["cost.Q.x"], None)
    heading = PARAMS["initial_offset.dtheta"]
    low, high = (float(b) for b in heading.range_text().strip("[]").split(", "))
    assert (low, high) == (-np.pi, np.pi) and coerce(heading, high) == high and coerce(heading, low) == low
    for beyond in (np.nextafter(np.pi, 4.0), np.nextafter(-np.pi, -4.0)):
        with pytest.raises(ValueError, match=r"out of range; allowed: \[-3\.141592653589793, 3\.141592653589793\]"):
            coerce(heading, beyond)
    assert PARAMS["cost.R.v"].range_text() == "[0.0001, 1000]"  # bounds shown exactly stay as they are
