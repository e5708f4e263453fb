"""The dashboard's Auto-tune tab: a real tuning in the background, progress, cancel, and an
undoable Apply of the tuned weights."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("optuna")

NOISY = {"plant.kind": "continuous", "plant.process_noise.x": 0.01, "plant.process_noise.y": 0.01, "dt": 0.2}


@pytest.fixture
def noisy_dashboard():
    import viser

    from app.config import Config
    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, Config({**NOISY, "path.waypoints": 40}))
    assert dash.wait_idle(60)
    yield dash
    dash.close()
    server.stop()


def test_auto_tune_runs_reports_train_and_held_out_and_applies_undoably(noisy_dashboard):
    from app.tune import evaluate

    d = noisy_dashboard
    tune = d.tune
    tune.runs.value, tune.trials.value = 2, 6
    before = d.config
    tune.run.value = True  # a press from Python runs its on_click
    assert tune.wait(600) and tune.result is not None, tune.status.content
    result = tune.result
    assert len(result.trials) == 6 and "Auto-tune done" in tune.status.content
    numbers, values, best = tune.chart.data
    np.testing.assert_array_equal(numbers, [t.number for t in result.trials if t.feasible])
    assert np.all(np.isfinite(values)) and np.all(np.isfinite(best))
    np.testing.assert_allclose(best, np.minimum.accumulate(values))
    start = next(t for t in result.trials if t.number == 0)
    assert start.params == {k: before[k] for k in start.params}, "trial 0 is the current weights"
    tuned = result.best[0]
    assert tuned.values[0] <= start.values[0]
    # the table's numbers are the tuning's, checked by an independent evaluation of the tuned weights
    spec = result.spec
    again = evaluate(dict(before.replace(tuned.params)), None, spec.controller, result.train_seeds, spec.stat)
    assert again[spec.objectives[0]] == pytest.approx(tuned.values[0], rel=1e-9)
    assert f"{tuned.values[0]:.4g}" in tune.table.content and "held-out" in tune.table.content
    tune.apply.value = True
    assert d.wait_idle(120)
    assert all(d.config[k] == v for k, v in tuned.params.items())
    assert all(float(d.controls[k].main.value) == pytest.approx(v, rel=1e-3) for k, v in tuned.params.items())
    d._on_history("Undo")
    assert d.config == before


def test_auto_tune_cancel_keeps_the_best_so_far(noisy_dashboard):
    d = noisy_dashboard
    tune = d.tune
    tune.runs.value, tune.trials.value = 2, 400

    def cancel_after_some(done, total, best, trials, original=tune._on_progress):
        original(done, total, best, trials)
        if done >= 3:
            tune._cancel.set()

    tune._on_progress = cancel_after_some
    tune.run.value = True
    assert tune.wait(600)
    assert tune.result is not None and tune.result.cancelled and 3 <= len(tune.result.trials) < 400
    assert "cancelled, kept the best" in tune.status.content and not tune.apply.disabled
