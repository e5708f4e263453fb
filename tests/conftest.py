"""Shared fixtures: the reference problems of tests/data (copied from the shared reference set,
optimal costs computed independently with CasADi + IPOPT)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from solvers import TrackingProblem, get_model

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
