"""The dashboard's Auto-tune tab: a real tuning in the background, progress, cancel, and an
undoable Apply of the tuned weights."""

from __future__ import annotations

import numpy as np
import pytest

from test_browser import browser_page  # noqa: F401  (the module's real headless Chromium on a dashboard)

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


@pytest.fixture
def quiet_dashboard():
    """The default config: a noise-free plant."""
    import viser

    from app.config import Config
    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, Config({"path.waypoints": 40}))
    assert dash.wait_idle(60)
    yield dash
    dash.close()
    server.stop()


def press_run_refused(tune) -> str:
    """Press Run; the tab refuses at once: no tuning thread, no result, no chart. The status."""
    tune.run.value = True
    assert tune._thread is None and tune.result is None, "nothing ran"
    assert not tune.chart.visible and not tune.front_chart.visible and not tune.run.disabled
    return tune.status.content


def test_a_noise_free_plant_is_refused_at_once_naming_the_noise_settings(quiet_dashboard):
    """Trial: the tab tuned a noise-free plant (train = held-out); compare and the Monte Carlo refuse it."""
    from app.metrics import plain_markdown
    from app.session import NOISE_FREE

    status = press_run_refused(quiet_dashboard.tune)
    shown = plain_markdown(f"nothing to tune over seeds: {NOISE_FREE}")  # its `*` are text, not italics
    assert status.startswith("⚠ Auto-tune not run") and f"`plant`: {shown}" in status
    # trial: the refusal stayed after the plant was made noisy, until the next Run
    dash = quiet_dashboard
    dash._apply_config(dash.config.replace({"plant.process_noise.x": 0.01}), "a noisy plant")
    assert dash.tune.status.content == "", "a refusal of settings that changed is gone"


def test_mpc_without_mpc_enabled_is_refused_at_once(noisy_dashboard):
    """Trial: tuning MPC with mpc.enabled false ran (31 s) and applied weights of a controller not shown."""
    from app.export import MPC_DISABLED

    tune = noisy_dashboard.tune
    tune.controller.value = "MPC"
    status = press_run_refused(tune)
    assert f"`controller`: mpc: {MPC_DISABLED}" in status and "plant" not in status


def test_the_tab_and_the_cli_share_one_default_k_and_trials_and_their_samplers_need_only_optuna(noisy_dashboard):
    """Trial: the tab defaulted to K = 6 seeds, the CLI to --runs 10; and to 24 trials, the CLI to 40."""
    from app.cli import build_parser
    from app.tune import DEFAULT_RUNS, DEFAULT_TRIALS, TuneSpec, sampler_missing

    tune = noisy_dashboard.tune
    cli = build_parser().parse_args(["tune", "--out", "x.yaml"])
    assert int(tune.runs.value) == cli.runs == TuneSpec().runs == DEFAULT_RUNS
    assert tune.spec().runs == DEFAULT_RUNS
    assert int(tune.trials.value) == cli.trials == TuneSpec().trials == tune.spec().trials == DEFAULT_TRIALS == 40
    # the searches the tab runs (one objective, a front) need no package beyond optuna, which the tab checks
    assert tune.spec().sampler == "coordinate" and sampler_missing("coordinate") is None
    tune.objective2.value = "control_effort"
    assert tune.spec().sampler == "tpe" and sampler_missing("tpe") is None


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


def two_objective_run(dash, trials=8):
    tune = dash.tune
    tune.runs.value, tune.trials.value = 2, trials
    tune.objective2.value = "control_effort"
    tune.run.value = True
    assert tune.wait(600) and tune.result is not None, tune.status.content
    return tune.result


def test_two_objectives_plot_every_trial_and_the_pareto_front(noisy_dashboard):
    tune = noisy_dashboard.tune
    result = two_objective_run(noisy_dashboard)
    assert tune.front_chart.visible and not tune.chart.visible and len(result.best) >= 1
    x, y, front = tune.front_chart.data
    feasible = [t for t in result.trials if t.feasible]
    assert sorted(zip(x, y, strict=True)) == sorted(tuple(t.values) for t in feasible) and np.all(np.diff(x) >= 0)
    # the front line is the lowest 2nd objective reached at a 1st objective <= x (computed here
    # independently), up to the front's last point (the lowest 2nd objective); not drawn after it
    last = min(t.values[1] for t in feasible)
    for xi, yi, fi in zip(x, y, front, strict=True):
        reached = min(t.values[1] for t in feasible if t.values[0] <= xi)
        if reached > last or (yi == last and xi == min(t.values[0] for t in feasible if t.values[1] == last)):
            assert fi == reached
        else:
            assert np.isnan(fi), "the front's line runs past its last point"
    assert not np.isnan(front[0]) and front[~np.isnan(front)][-1] == last
    # the trials on that line, where it steps down, are exactly the result's Pareto front
    on_line = {
        (a, b) for i, (a, b) in enumerate(zip(x, y, strict=True)) if b == front[i] and (i == 0 or b < front[i - 1])
    }
    assert on_line == {tuple(t.values) for t in result.best}


def test_a_new_run_does_not_show_the_previous_runs_results(noisy_dashboard):
    """Trial: a 400-trial run showed the previous run's table while it ran."""
    tune = noisy_dashboard.tune
    two_objective_run(noisy_dashboard, trials=4)
    assert "held-out" in tune.table.content and tune.pick.value.startswith("trial ")
    tune.trials.value = 400
    tune.run.value = True
    try:
        assert tune.table.content == "" and tune.preview.content == "" and tune.apply.disabled
        assert not tune.pick.value.startswith("trial ")
    finally:
        tune._cancel.set()
        assert tune.wait(600)
    assert "cancelled" in tune.status.content and "held-out" in tune.table.content  # the new run's own table


def test_the_front_line_ends_at_its_last_point():
    from app.tune_panel import front_line

    second = np.array([5.0, 6.0, 3.0, 4.0, 2.0, 2.5, 7.0])  # sorted by the 1st objective
    np.testing.assert_array_equal(front_line(second), [5.0, 5.0, 3.0, 3.0, 2.0, np.nan, np.nan])
    np.testing.assert_array_equal(front_line(np.array([1.0, 2.0])), [1.0, np.nan])
    np.testing.assert_array_equal(front_line(np.array([2.0, 1.0])), [2.0, 1.0])


def test_a_click_on_a_chart_point_previews_that_trial_and_stale_clicks_are_ignored(noisy_dashboard):
    import json

    tune = noisy_dashboard.tune
    result = two_objective_run(noisy_dashboard)
    uuid = tune.front_chart._impl.uuid
    x, y, _ = tune.front_chart.data
    order = sorted((t for t in result.trials if t.feasible), key=lambda t: tuple(t.values))
    i = len(order) - 1  # the trial with the largest 1st objective: not the preselected front trial unless alone
    target = order[i]

    def click(**message):
        tune.on_chart_click(json.dumps({"chart": uuid, "index": i, "x": x[i], "y": y[i], "n": 1} | message))

    before = tune.preview.content
    click(x=x[i] + 1.0)  # values that are not the plotted point at this index: ignored
    click(index=len(order))
    tune.on_chart_click("not json")
    assert tune.preview.content == before
    click()
    assert tune.pick.value == f"trial {target.number}"
    assert f"Preview: trial {target.number}" in tune.preview.content
    assert f"{target.values[0]:.4g}" in tune.preview.content and f"{target.values[1]:.4g}" in tune.preview.content


POINT_JS = """([uuid, i]) => {
  const u = window.__viserTestpoints.uplots[uuid].chart;
  u.over.scrollIntoView({block: 'center'});
  const r = u.over.getBoundingClientRect();
  return [r.left + u.valToPos(u.data[0][i], 'x'), r.top + u.valToPos(u.data[1][i], 'y'), u.data[0][i], u.data[1][i]];
}"""


def test_in_the_browser_run_on_a_noise_free_plant_says_why_and_runs_nothing(browser_page):  # noqa: F811
    from app.config import parse_yaml

    from test_browser import close_toasts

    dash, page = browser_page
    dash._apply_config(parse_yaml("{}"), "reset")  # the defaults: a noise-free plant
    assert dash.wait_idle(120)
    close_toasts(page)
    page.get_by_role("tab", name="Auto-tune", exact=True).click()
    page.get_by_role("button", name="Run auto-tune").click()
    page.get_by_text("Auto-tune not run").first.wait_for(timeout=30_000)
    shown = page.get_by_text("Auto-tune not run").first.inner_text()
    assert "nothing to tune over seeds" in shown and "plant.process_noise" in shown, shown
    # trial: the message's asterisks were read as markdown (italics, two asterisks gone)
    assert "(plant.process_noise.*, plant.actuator_noise.* or plant.sensor_noise.*)" in shown, shown
    assert dash.tune._thread is None and dash.tune.result is None, "nothing ran"
    assert page.get_by_role("button", name="Run auto-tune").is_enabled()


def test_clicking_a_pareto_point_in_the_browser_previews_it_then_apply_and_undo(browser_page):  # noqa: F811
    from conftest import wait_until
    from test_browser import ARTIFACTS, close_toasts

    dash, page = browser_page
    tune = dash.tune
    dash._apply_config(dash.config.replace(NOISY), "a noisy plant")  # tuning refuses a noise-free one
    assert dash.wait_idle(120)
    page.get_by_role("tab", name="Auto-tune", exact=True).click()
    tune.runs.value, tune.trials.value = 2, 8
    tune.objective2.value = "control_effort"
    before = dash.config
    page.get_by_role("button", name="Run auto-tune").click()
    wait_until(lambda: "Auto-tune done" in tune.status.content, timeout=300, message="the tuning to finish")
    result = tune.result
    uuid = tune.front_chart._impl.uuid
    x, y, _ = tune.front_chart.data
    wait_until(
        lambda: page.evaluate(f"() => window.__viserTestpoints?.uplots?.['{uuid}']?.chart.data[0].length") == len(x),
        message="the front chart in the page",
    )
    close_toasts(page)
    legend = page.evaluate(
        f"() => window.__viserTestpoints.uplots['{uuid}'].chart.root.querySelector('.u-legend').innerText"
    )
    assert "trial" in legend and "Pareto front" in legend, legend
    assert "rms_position_error" not in legend and "--" not in legend, "the legend lists the series, no empty values"
    # a front trial other than the one previewed first (or, with a front of one, any other trial)
    plotted = sorted((t for t in result.trials if t.feasible), key=lambda t: tuple(t.values))
    others = [t for t in result.best if f"trial {t.number}" != tune.pick.value] or [
        t for t in plotted if f"trial {t.number}" != tune.pick.value
    ]
    target = others[-1]
    i = plotted.index(target)
    assert (x[i], y[i]) == tuple(target.values)
    cx, cy, px, py = page.evaluate(POINT_JS, [uuid, i])
    for _ in range(50):  # until the panel's layout has settled (late content above the chart moves it)
        page.wait_for_timeout(200)
        settled = page.evaluate(POINT_JS, [uuid, i])
        if settled[:2] == [cx, cy]:
            break
        cx, cy, px, py = settled
    assert (px, py) == tuple(target.values), "the page plots what the server sent"
    page.mouse.click(cx, cy)
    wait_until(lambda: tune.pick.value == f"trial {target.number}", message="the click to pick the trial")
    page.get_by_text(f"Preview: trial {target.number}").first.wait_for()
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "auto-tune-front.png"))
    assert f"{target.values[0]:.4g}" in tune.preview.content and f"{target.values[1]:.4g}" in tune.preview.content
    assert dash.config == before, "a preview changes nothing"
    page.get_by_role("button", name="Apply tuned weights").click()
    wait_until(lambda: all(dash.config[k] == v for k, v in target.params.items()), message="the clicked trial")
    wait_until(  # the controls show it right after the config changed
        lambda: all(float(dash.controls[k].main.value) == pytest.approx(v, rel=1e-3) for k, v in target.params.items()),
        message="the sliders to show the clicked trial",
    )
    if dash.config != before:
        assert dash.wait_idle(120), "the applied trial's solve"
        page.get_by_role("button", name="Undo").click()
        wait_until(lambda: dash.config == before, timeout=60, message="undo of the applied trial")


def test_applying_a_pareto_trial_exports_that_trials_provenance(noisy_dashboard):
    """The export after Apply names the applied trial and its own train and held-out values (on a
    front, not necessarily the first best); undoing the weights drops the provenance."""
    import yaml

    d = noisy_dashboard
    result = two_objective_run(d)
    trial = result.best[-1]
    d.tune.select(trial.number)
    d.tune.apply.value = True
    assert d.wait_idle(120)
    prov = yaml.safe_load(d.export_text())["provenance"]
    objectives = result.spec.objectives
    assert prov["best_trial"] == trial.number and prov["objective"] == list(objectives)
    assert prov["tool"] == "tracktune dashboard (Auto-tune)"
    assert prov["value"]["train"] == dict(zip(objectives, trial.values, strict=True))
    held = result.heldout["tuned" if len(result.best) == 1 else f"trial {trial.number}"]
    assert prov["value"]["heldout"] == {o: held[o] for o in objectives}
    if any(d.config[k] != v for k, v in result.config.items()):
        d._on_history("Undo")
        assert "provenance" not in yaml.safe_load(d.export_text())
