"""Shared fixtures: the reference problems of tests/data (copied from the shared reference set,
optimal costs computed independently with CasADi + IPOPT)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from solvers import Status, TrackingProblem, get_model

DATA = Path(__file__).parent / "data"
REFERENCE_NAMES = sorted(p.stem for p in DATA.glob("bell_*.json"))


def load_reference(name: str) -> tuple[TrackingProblem, dict]:
    """The problem of `tests/data/<name>.json`, built from its raw arrays, and the raw data."""
    data = json.loads((DATA / f"{name}.json").read_text())
    problem = TrackingProblem(
        model=get_model(data["model"]["name"]),
        dt=data["dt"],
        r=np.array(data["reference"]["states"]),
        ur=np.array(data["reference"]["controls"]),
        Q=np.array(data["cost"]["Q"]),
        R=np.array(data["cost"]["R"]),
        Qf=np.array(data["cost"]["Qf"]),
        x0=np.array(data["x0"]),
    )
    return problem, data


@pytest.fixture(params=REFERENCE_NAMES)
def reference(request) -> tuple[TrackingProblem, dict]:
    return load_reference(request.param)


@pytest.fixture
def dashboard():
    """A dashboard on a fresh viser server (port 0), its first solve finished."""
    import viser

    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server)
    assert dash.wait_idle(60) and dash.published == 1
    yield dash
    dash.close()
    server.stop()


def wait_until(condition, timeout=30.0, interval=0.02, message="condition"):
    """Poll `condition()` until it is truthy; fail after `timeout` seconds."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {message}")


def failing_after(solve):
    """`solve`, then marked `failed` (no config within the table's bounds makes iLQR fail, see
    tests/test_hardening.py, so the failure branches are tested with this injected one)."""

    def failing_solve(*args, **kwargs):
        solution = solve(*args, **kwargs)
        stats = replace(solution.ilqr.stats, reason="injected failure")
        return replace(solution, ilqr=replace(solution.ilqr, status=Status.FAILED, stats=stats))

    return failing_solve


def tracktune_command(*args: str) -> list[str]:
    """The command line of `tracktune ARGS` (the installed script, else `python -m app.cli`)."""
    import shutil
    import sys

    exe = shutil.which("tracktune")
    return [exe, *args] if exe else [sys.executable, "-m", "app.cli", *args]


def reap(proc) -> None:
    """Kill `proc` if a test left it running, and close its pipes."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    for pipe in (proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()
