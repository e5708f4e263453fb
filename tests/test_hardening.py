"""Hostile and random input: nothing crashes, nothing is lost, every refusal names its cause."""

import logging
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from viser import UploadedFile

from app.access import FileAccess
from app.config import Config, ConfigError, load_yaml, parse_yaml, save_yaml
from app.metrics import plain_markdown
from app.params import FILE_SHAPE, PARAMS
from app.session import build_scenario, solve

from test_cli import run

BILLION_LAUGHS = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{c}: &{c} [{', '.join('*' + p for _ in range(9))}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True)
)
WRONG_VALUE = {"float": "fast", "int": 2.5, "bool": 3, "choice": 7, "text": [1], "points": "nope"}


def _wrong_types_document() -> dict:
    """Every setting given a value of the wrong type."""
    doc: dict = {}
    for key, p in PARAMS.items():
        node = doc
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = WRONG_VALUE[p.kind]
    return doc


WRONG_TYPES = yaml.safe_dump(_wrong_types_document())
HOSTILE = {
    "random bytes": bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
    "non-UTF-8": "dt: 0.1  # caf\u00e9".encode("latin-1"),
    "empty file": b"",
    "scalar at the top": b"42\n",
    "list at the top": b"- dt\n- 0.1\n",
    "deeply nested": b"cost: " + b"[" * 20000 + b"]" * 20000,
    "YAML aliases that expand hugely": BILLION_LAUGHS.encode(),
    "huge file": b"# padding\n" * 500_000,
    "python object tag": b"!!python/object/apply:os.system ['touch /tmp/tracktune-pwned']\n",
    "every field with a wrong type": WRONG_TYPES.encode(),
    "NaN and infinity": b"dt: .nan\ncost: {Q: {x: .inf}, R: {v: -.inf}}\n",
    "missing path file": b"path: {shape: file, file: /nonexistent/tracktune/points.csv}\n",
    "unreadable path file (a directory)": b"path: {shape: file, file: /}\n",
}
EXPECTED = {  # what the user is told (a part of the message)
    "random bytes": "not UTF-8",
    "non-UTF-8": "not UTF-8",
    "empty file": "is empty",
    "scalar at the top": "expected a mapping of sections, got int",
    "list at the top": "expected a mapping of sections, got list",
    "deeply nested": "nested too deeply",
    "YAML aliases that expand hugely": "aliases (*name) are refused",
    "huge file": "larger than 4000000 bytes",
    "python object tag": "not valid YAML",
    "every field with a wrong type": "is not one of",
    "NaN and infinity": "not finite",
    "missing path file": "cannot read",
    "unreadable path file (a directory)": "cannot read",
}


def refusal(content: bytes, tmp_path) -> str:
    """The message for a config: from parsing, or from building its scenario (path files)."""
    try:
        config = parse_yaml(content, "hostile.yaml")
        build_scenario(config, tmp_path)
    except ConfigError as exc:
        return str(exc)
    return ""


@pytest.mark.parametrize("name", HOSTILE)
def test_hostile_config_files_are_refused_with_a_clear_message(name, tmp_path):
    message = refusal(HOSTILE[name], tmp_path)
    assert EXPECTED[name] in message, message
    assert not os.path.exists("/tmp/tracktune-pwned")


@pytest.mark.parametrize("name", HOSTILE)
def test_hostile_upload_changes_nothing_in_the_dashboard(dashboard, name):
    d = dashboard
    config, solution = d.config, d.solution
    d.upload._impl.value = UploadedFile("hostile.yaml", HOSTILE[name])  # what viser stores for an upload
    d._on_upload(None)  # ... before it runs the on_upload callback (a real upload: test_browser.py)
    assert d.wait_idle(30)
    assert d.config == config and d.solution is solution
    # a server path in an uploaded config is refused before it is read (app/access.py)
    expected = "only files inside" if "path file" in name else EXPECTED[name]
    assert "Not applied" in d.status.content and plain_markdown(expected) in d.status.content  # markdown: as text
    assert float(d.controls["cost.Q.x"].main.value) == config["cost.Q.x"]
    assert d.controls["path.shape"].main.value == config["path.shape"]


@pytest.mark.parametrize("name", ["non-UTF-8", "deeply nested", "python object tag", "missing path file"])
def test_hostile_config_on_the_command_line(name, tmp_path):
    file = tmp_path / "hostile.yaml"
    file.write_bytes(HOSTILE[name])
    for command in (["solve", str(file)], ["serve", "--config", str(file), "--port", "0"]):
        proc = run(*command)
        assert proc.returncode == 2, proc.stderr
        assert EXPECTED[name] in proc.stderr and "Traceback" not in proc.stderr
    assert file.read_bytes() == HOSTILE[name], "the file on disk is untouched"


def test_a_failed_write_leaves_the_old_file_intact(tmp_path):
    """A write that fails half way (here: the file-size limit) keeps the previous file and leaves no temp files."""
    target = tmp_path / "tuned.yaml"
    save_yaml(target, Config({"cost.Q.x": 7.0}))
    before = target.read_bytes()
    script = textwrap.dedent(f"""
        import resource, signal, sys
        sys.path.insert(0, {os.getcwd()!r})
        from app.config import Config, save_yaml
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200, 200))
        try:
            save_yaml({str(target)!r}, Config({{"cost.Q.x": 8.0}}))
        except OSError as exc:
            print("refused:", exc)
            sys.exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert target.read_bytes() == before and load_yaml(target)["cost.Q.x"] == 7.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tuned.yaml"], "no temp file left behind"


def test_every_wrong_type_is_reported_at_once():
    with pytest.raises(ConfigError) as info:
        parse_yaml(WRONG_TYPES)
    assert sorted(key for key, _ in info.value.errors) == sorted(PARAMS)


def _value_in_bounds(p):
    if p.kind == "bool":
        return st.booleans()
    if p.kind == "choice":
        return st.sampled_from([c for c in p.choices if c != FILE_SHAPE])
    if p.kind == "int":
        hi = 400 if p.key == "path.waypoints" else min(int(p.max), 60)  # keep each example fast
        return st.integers(int(p.min), hi)
    if p.key == "path.speed":  # 0 (count from path.waypoints) or fast enough for few waypoints
        return st.one_of(st.just(0.0), st.floats(2.0, p.max))
    if p.log:
        lo = np.log10(p.min) if p.min > 0 else np.log10(p.max) - 7
        return st.one_of(st.just(p.min), st.floats(lo, np.log10(p.max)).map(lambda e: float(10**e)))
    return st.floats(p.min, p.max, allow_nan=False)


SETTABLE = [p for p in PARAMS.values() if p.kind not in ("text", "points")]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.dictionaries(st.sampled_from([p.key for p in SETTABLE]), st.none(), max_size=12).flatmap(
        lambda keys: st.fixed_dictionaries({k: _value_in_bounds(PARAMS[k]) for k in keys})
    )
)
def test_any_values_within_the_bounds_solve_to_finite_results_or_a_named_error(values):
    try:  # in-bounds values may still break a rule between settings: an MPC horizon that cannot see the pose,
        # a path they make undrivable (laps of an open path, > 20,000 waypoints)
        scenario = build_scenario(Config(values))
    except ConfigError as exc:
        assert all((key.startswith("path.") or key == "mpc.horizon") and message for key, message in exc.errors), (
            exc.errors
        )
        return
    solution = solve(scenario)
    for result in (solution.lqr, solution.ilqr):
        if result is None:
            assert solution.lqr_error.startswith("cost.Q: ")
            continue
        assert np.all(np.isfinite(result.states)) and np.all(np.isfinite(result.controls))
        assert np.isfinite(result.cost)
    assert solution.ilqr.status.converged or solution.ilqr.status in ("max_iterations", "stalled", "failed")
    if solution.ilqr.status == "failed":
        assert solution.ilqr.reason


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(
        st.tuples(
            st.sampled_from([p.key for p in SETTABLE]),
            st.one_of(
                st.floats(allow_nan=True, allow_infinity=True),
                st.integers(-(10**6), 10**6),
                st.text(max_size=5),
                st.booleans(),
            ),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_random_gui_values_never_raise_into_viser_threads(dashboard, caplog, values):
    d = dashboard
    caplog.set_level(logging.WARNING)
    for key, value in values:
        before = d.config
        d._on_value(key, value, "enter")  # exactly what a control's callback does
        try:
            expected = before.replace({key: value})
        except ConfigError:
            assert d.config == before and "Not applied" in d.status.content and key in d.status.content
        else:
            assert d.config == expected
    assert d.wait_idle(120)
    assert d.solution is not None and np.all(np.isfinite(d.solution.ilqr.states))
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], [r.getMessage() for r in caplog.records]


def test_waypoints_near_the_float_range_are_refused_before_anything_runs(dashboard, tmp_path):
    """Finite coordinates whose squares overflow the cost: refused with the reason, nothing changes."""
    d = dashboard
    config, solution, points = d.config, d.solution, d.scene.rollouts["ilqr"].points.copy()
    d.access = FileAccess.local(tmp_path)  # the folder the browser may read path files from
    huge = tmp_path / "huge.csv"
    huge.write_text("\n".join(f"{1e200 * k},{1e200 * k * k}" for k in range(6)))
    d._apply_config(Config({"path.shape": "file", "path.file": str(huge)}), "loaded huge.yaml")
    assert d.wait_idle(60)
    assert "path.file" in d.status.content and "line 2: a coordinate is beyond ±1e+07 m" in d.status.content
    assert d.config == config and d.solution is solution
    np.testing.assert_array_equal(d.scene.rollouts["ilqr"].points, points)
