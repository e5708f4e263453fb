"""The dashboard on a real viser server, driven from Python: handles in, solutions and scene out."""

import numpy as np
import pytest
import yaml

from app.config import Config, parse_yaml
from app.params import PARAMS
from app.plots import controller_curves
from app.scene import polyline_segments
from solvers.starts import CAREFUL

from conftest import failing_after, wait_until


def scene_matches(dash):
    s = dash.solution
    for name, result in (("lqr", s.lqr), ("ilqr", s.ilqr)):
        expected = polyline_segments(dash.scene.to_scene(result.states), 0.0)
        shown = dash.scene.rollouts[name].points
        np.testing.assert_allclose(shown[..., :2], expected[..., :2], atol=1e-5)
    shown_waypoints = dash.scene.waypoints.points[:, :2] + dash.scene.origin
    np.testing.assert_allclose(shown_waypoints, s.scenario.problem.r[:, :2], atol=1e-5)


def test_initial_solve_is_on_screen(dashboard):
    d = dashboard
    assert d.solution.scenario.config == Config()
    scene_matches(d)
    assert "Solved" in d.status.content and "| cost J |" in d.results.content
    p = d.solution.scenario.problem
    data = d.plots.data("position_error")
    np.testing.assert_allclose(data[0], np.arange(p.N) * p.dt)
    np.testing.assert_allclose(data[1], controller_curves(p, d.solution.lqr)["position_error"])
    np.testing.assert_allclose(data[2], controller_curves(p, d.solution.ilqr)["position_error"])
    cost = d.plots.data("cost")[1]  # the kept start's run on the transient window, then the whole horizon's
    facts = d.solution.ilqr.stats.ilqr
    window = facts.window_run()
    assert window is not None and window.knots < p.N and facts.starts[-1].knots == p.N
    np.testing.assert_allclose(cost, window.cost_history + d.solution.ilqr.cost_history[1:])
    assert len(cost) == len(window.cost_history) + len(d.solution.ilqr.cost_history) - 1  # the junction once
    legend = d.plots.cost.series[1]["label"]
    assert legend.startswith(f"iLQR J, {facts.init} start: {window.iterations} iteration"), legend
    assert f"on knots 0-{window.knots - 1}, then {d.solution.ilqr.iterations} on all {p.N}" in legend
    assert "nominal speed 1.232 m/s" in d.derived.content
    assert d.time.max == pytest.approx(9.9)


def test_the_iterates_shown_are_the_kept_starts_window_run_then_its_whole_horizon_run(dashboard):
    d = dashboard
    facts, p = d.solution.ilqr.stats.ilqr, d.solution.scenario.problem
    window = facts.window_run()
    other = next(s for s in facts.starts if s.start != facts.init)  # the start not kept: its iterates are not drawn
    assert other.iterations > 0
    shapes = [X.shape for X in d._iterates]
    accepted_window, accepted_whole = len(window.cost_history) - 1, len(d.solution.ilqr.cost_history) - 1
    assert shapes == [(window.knots, 3)] * accepted_window + [(p.N, 3)] * accepted_whole


def test_every_parameter_has_a_control_in_its_folder(dashboard):
    assert set(dashboard.controls) == {k for k, p in PARAMS.items() if p.kind != "points"}  # points: by upload
    assert dashboard.controls["cost.Q.x"].log_slider is not None
    # the unicycle hides the weights of the states it lacks
    dashboard.controls["model"].main.value = "unicycle3"
    assert not dashboard.controls["cost.Q.dv"].visible and dashboard.controls["cost.Q.theta"].visible
    assert dashboard.controls["path.bell.height"].visible and not dashboard.controls["path.circle.radius"].visible


def test_a_slider_change_resolves_and_redraws(dashboard):
    d = dashboard
    before = d.scene.rollouts["ilqr"].points.copy()
    d.controls["cost.Q.x"].main.value = 200.0
    assert d.wait_idle(60)
    assert d.published == 2 and d.solution.scenario.config["cost.Q.x"] == 200.0
    assert d.solution.scenario.problem.Q[0, 0] == 200.0
    assert d.controls["cost.Q.x"].log_slider.value == pytest.approx(np.log10(200.0))
    assert not np.allclose(before, d.scene.rollouts["ilqr"].points)
    scene_matches(d)
    assert d.latencies[-1] > 0


def test_the_path_line_says_what_the_numbers_do_not(dashboard):
    """On a noisy plant the table is one draw of the noise, and a reference beyond the plant's limits cannot be
    followed: both under the path line, as `tracktune solve` prints them; gone when they no longer hold."""
    d = dashboard
    assert "⚠" not in d.derived.content
    for key, value in (("plant.limits.enabled", True), ("plant.limits.v_max", 0.8), ("plant.process_noise.x", 0.01)):
        published = d.published
        d.controls[key].main.value = value
        assert d.wait_idle(60) and d.published == published + 1, d.status.content
    cautions = d.solution.scenario.cautions()
    assert len(cautions) == 2 and "plant.limits.v_max = 0.8" in cautions[1] and "one draw of the noise" in cautions[0]
    for caution in cautions:
        assert f"⚠ {caution}" in d.derived.content
    d.controls["plant.limits.enabled"].main.value = False
    assert d.wait_idle(60)
    assert "plant.limits.v_max" not in d.derived.content and "one draw of the noise" in d.derived.content


@pytest.fixture(params=[None, 0.0], ids=["no previews", "previews"])
def any_dashboard(request):
    """A dashboard without previews, and one that previews every change (`preview_after_s=0`)."""
    import viser

    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server, preview_after_s=request.param)
    assert dash.wait_idle(60) and dash.published == 1
    yield dash
    dash.close()
    server.stop()


def test_the_solution_is_a_function_of_the_config_alone(any_dashboard):
    """Trial: iLQR was warm-started from the plan on screen, so a slider moved away and back showed
    another J than before (with one iteration allowed: 4.641857 against 4.641869), and another
    than `tracktune solve`. Now every solve starts from the config's `ilqr.init`: the same config
    gives the same solution whatever came before (a preview, where there is one, is replaced)."""
    from app.session import build_scenario, solve

    d = any_dashboard

    def move(key: str, value) -> float:
        published = d.published
        d.controls[key].main.value = PARAMS[key].default if value is None else value
        assert d.wait_idle(60) and d.published == published + 1, d.status.content
        return d.solution.ilqr.cost

    move("ilqr.max_iterations", 1)  # where the start shows in J
    first = d.solution
    history = [("cost.Q.x", 12.0), ("cost.Q.x", None), ("initial_offset.dtheta", 1.0), ("initial_offset.dtheta", None)]
    shown = [move(key, value) for key, value in history]
    assert d.config == first.scenario.config  # away and back
    assert shown[0] != first.ilqr.cost and shown[2] != first.ilqr.cost  # each away is another problem
    for again in (shown[1], shown[3]):
        assert again == first.ilqr.cost
    np.testing.assert_array_equal(d.solution.ilqr.controls, first.ilqr.controls)
    assert d.solution.lqr.cost == first.lqr.cost
    assert d.solution.ilqr.stats.ilqr.init in ("lqr", "nominal (careful)")  # a start of the config's, not the plan
    cli = solve(build_scenario(d.config))  # what `tracktune solve` runs
    assert d.solution.ilqr.cost == pytest.approx(cli.ilqr.cost, rel=1e-9)
    assert d.solution.lqr.cost == pytest.approx(cli.lqr.cost, rel=1e-12)
    assert d.solution.ilqr.cost <= d.solution.lqr.cost
    assert len(d.preview_latencies) == (len(history) + 1 if d.jobs.preview_after_s == 0.0 else 0)
    assert d.state.shown is d.solution and not d.solution.preview


def test_a_preview_is_labelled_and_replaced_by_the_solve_of_the_config():
    """Where the solve is slow a preview (iLQR warm-started from the plan shown) comes first; it is
    said to be one, and the config's solve replaces it."""
    import viser

    from app.dashboard import Dashboard
    from app.results import PREVIEW_NOTE, results_markdown
    from app.session import build_scenario, solve

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    d = Dashboard(server, preview_after_s=0.0)
    try:
        assert d.wait_idle(60)
        shown_before = d.solution
        previews = []
        accept = d.state.accept_preview

        def spy(solution, revision):
            accepted = accept(solution, revision)
            if accepted:
                previews.append((solution, d.state.status_markdown(), d.state.pin()))
            return accepted

        d.state.accept_preview = spy
        d.controls["ilqr.max_iterations"].main.value = 1  # one iteration: the start decides J
        assert d.wait_idle(60)
        (quick, status, pinned), = previews
        assert quick.preview and quick.ilqr.stats.ilqr.init == "warm start (preview)"
        assert quick.scenario.config == d.config and quick.mpc is None
        assert "**Preview**" in status and not pinned and d.state.baseline is None
        assert PREVIEW_NOTE in results_markdown(quick, None)
        final = d.solution
        assert not final.preview and d.state.shown is final and "Preview" not in d.results.content
        assert PREVIEW_NOTE not in results_markdown(final, None)
        fresh = solve(build_scenario(d.config))
        assert final.ilqr.cost == pytest.approx(fresh.ilqr.cost, rel=1e-9)
        # the preview started from the converged plan shown before: one more iteration stays there
        assert quick.ilqr.cost == pytest.approx(shown_before.ilqr.cost, rel=1e-9)
        assert final.ilqr.stats.ilqr.init in ("lqr", CAREFUL)  # the config's own start, not the plan shown
    finally:
        d.close()
        server.stop()


def test_fifty_rapid_changes_coalesce_to_the_last(dashboard):
    d = dashboard
    values = np.linspace(1.0, 60.0, 50)
    for value in values:
        d.controls["cost.Q.y"].main.value = float(value)
    assert d.wait_idle(60)
    assert d.solution.scenario.config["cost.Q.y"] == values[-1]
    assert d.solution.scenario.problem.Q[1, 1] == values[-1]
    scene_matches(d)


def test_invalid_value_is_reported_and_changes_nothing(dashboard):
    d = dashboard
    solution, points = d.solution, d.scene.rollouts["ilqr"].points.copy()
    d.controls["cost.R.v"].main.value = 0.0
    assert d.wait_idle(10)
    assert "cost.R.v" in d.status.content and "[0.0001, 1000]" in d.status.content
    assert "Kept the last good result" in d.status.content
    assert d.solution is solution and d.config["cost.R.v"] == 0.1
    assert d.controls["cost.R.v"].message.visible and "[0.0001, 1000]" in d.controls["cost.R.v"].message.content
    assert d.controls["cost.R.v"].main.value == "0.0", "the box keeps what was typed"
    np.testing.assert_array_equal(points, d.scene.rollouts["ilqr"].points)


def test_an_unusable_path_file_is_refused_and_keeps_the_last_good_result(dashboard, tmp_path):
    from app.access import FileAccess

    d = dashboard
    d.access = FileAccess.local(tmp_path)  # the folder the browser may read path files from
    solution = d.solution
    d.controls["path.file"].main.value = str(tmp_path / "missing.csv")
    d.controls["path.shape"].main.value = "file"
    assert d.wait_idle(10)
    assert "path.file" in d.status.content and "cannot read" in d.status.content
    assert d.config["path.shape"] == "bell" and d.controls["path.shape"].main.value == "bell"
    assert d.solution.scenario.config["path.shape"] == "bell"
    (tmp_path / "w.csv").write_text("x,y\n0,0\n1,0\n2,1\n3,1\n4,1\n5,0\n")
    d.controls["path.file"].main.value = str(tmp_path / "w.csv")
    d.controls["path.shape"].main.value = "file"
    assert d.wait_idle(30) and d.solution is not solution
    assert d.solution.scenario.config["path.shape"] == "file"
    assert d.solution.scenario.problem.N == 6, "switching to a file drives its own points (as --set and an upload do)"
    np.testing.assert_allclose(d.solution.scenario.waypoints[[0, -1]], [[0, 0], [5, 0]], atol=1e-12)


def test_export_loads_back_with_results(dashboard):
    d = dashboard
    d.controls["cost.Qf.theta"].main.value = 33.0
    assert d.wait_idle(30)
    text = d.export_text()
    assert parse_yaml(text) == d.config
    doc = yaml.safe_load(text)
    assert doc["results"]["ilqr"]["cost"] == pytest.approx(d.solution.ilqr.cost)


def test_save_to_the_server_is_atomic_with_backup(dashboard, tmp_path):
    from app.access import FileAccess

    d = dashboard
    d.access = FileAccess.local(tmp_path)  # the save folder
    target = tmp_path / "tuned.yaml"
    d.save_path.value = "tuned.yaml"
    d.save.value = True  # a button press from Python runs its on_click
    assert parse_yaml(target.read_bytes()) == d.config and "Saved" in d.status.content
    d.save.value = True
    assert (tmp_path / "tuned.yaml.bak").exists() and "previous version kept" in d.status.content
    gone = tmp_path / "gone"
    gone.mkdir()
    d.access = FileAccess.local(gone)
    gone.rmdir()  # the save folder vanished: refused before writing (config.write_problem)
    d.save.value = True
    assert "Not saved" in d.status.content and f"folder {gone} does not exist" in d.status.content
    assert not gone.exists()


def test_playback_moves_the_robots_along_the_rollouts(dashboard):
    d = dashboard
    d.time.value = 5.0
    k = 50
    for name in ("lqr", "ilqr"):
        np.testing.assert_allclose(
            d.scene.robots[name].position[:2] + d.scene.origin, getattr(d.solution, name).states[k, :2], atol=1e-6
        )
    elapsed = d.plots.data("position_error")[-1]  # 1 up to the playback knot, then 0
    assert np.flatnonzero(elapsed).tolist() == list(range(k + 1))
    d.play.value = True
    assert d.play.label == "Pause"
    wait_until(lambda: d.time.value > 5.2, timeout=10, message="playback to advance")
    d.play.value = True
    assert d.play.label == "Play"


def test_reset_restores_the_defaults(dashboard):
    d = dashboard
    d.controls["cost.Q.x"].main.value = 500.0
    d.controls["dt"].main.value = 0.2
    assert d.wait_idle(30)
    d.reset.value = True
    assert d.wait_idle(30)
    assert d.config == Config() and d.solution.scenario.config == Config()
    assert d.controls["cost.Q.x"].main.value == "10" and d.controls["dt"].main.value == pytest.approx(0.1)


def test_monte_carlo_toggle_draws_bundles_and_can_be_cancelled(dashboard):
    d = dashboard
    d.controls["plant.process_noise.x"].main.value = 0.02
    d.controls["montecarlo.runs"].main.value = 30
    d.controls["montecarlo.enabled"].main.value = True
    assert d.wait_idle(60)
    wait_until(
        lambda: d.mc_summary is not None and "30 runs" in d.mc_results.content,
        timeout=60,
        message="the Monte Carlo to finish",
    )
    for name in ("lqr", "ilqr"):
        bundle = d.scene.bundles[name]
        assert bundle.visible and len(bundle.points) == 20 * (d.solution.scenario.problem.N - 1)
    s = d.mc_summary["ilqr"]["rms_position_error"]
    assert s["mean"] <= s["p95"] <= s["worst"]
    d.controls["montecarlo.runs"].main.value = 1000  # a long one, then cancel it
    assert d.wait_idle(60)
    wait_until(lambda: d.mc_cancel.visible, timeout=30, message="the Monte Carlo to start")
    d.mc_cancel.value = True
    wait_until(lambda: "cancelled" in d.mc_results.content, timeout=30, message="the cancel")
    d.controls["montecarlo.enabled"].main.value = False
    assert d.wait_idle(30)
    wait_until(lambda: not d.scene.bundles["lqr"].visible, timeout=10, message="the bundles to hide")


def test_mpc_option_adds_its_rollout_to_the_scene_and_table(dashboard):
    d = dashboard
    assert not d.scene.rollouts["mpc"].visible
    d.controls["path.waypoints"].main.value = 30
    d.controls["mpc.horizon"].main.value = 10
    d.controls["mpc.enabled"].main.value = True
    assert d.wait_idle(60)
    assert d.solution.mpc is not None and d.solution.mpc.stats.mpc.horizon == 10
    assert d.scene.rollouts["mpc"].visible and "| MPC |" in d.results.content
    np.testing.assert_allclose(
        d.scene.rollouts["mpc"].points[:, 0, :2] + d.scene.origin, d.solution.mpc.states[:-1, :2], atol=1e-5
    )
    d.controls["mpc.enabled"].main.value = False
    assert d.wait_idle(60)
    assert not d.scene.rollouts["mpc"].visible


def test_core_install_dashboard_solves_with_the_parallel_passes():
    """Without numba (the core install) a 300-waypoint dashboard re-solves through the parallel
    backend and shows the optimum the sequential numpy backend finds from the same start."""
    import viser

    from app.dashboard import Dashboard
    from solvers import BackendChoice, ILQROptions, cost_gradient, ilqr

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    core = BackendChoice().without("numba")  # what "auto" picks without numba
    dash = Dashboard(server, Config({"path.waypoints": 300, "ilqr.tolerance": 1e-12}), backends=core)
    try:
        assert dash.wait_idle(120) and dash.published == 1
        warm = dash.solution.ilqr.plan_controls
        dash.controls["cost.Q.theta"].main.value = 3.0
        assert dash.wait_idle(120) and dash.published == 2
        shown = dash.solution.ilqr
        assert shown.stats.ilqr.backend == "parallel" and shown.status.converged
        problem = dash.solution.scenario.problem
        sequential = ilqr(problem, U_init=warm, options=ILQROptions(ddp=True, backend="numpy", tolerance=1e-12))
        assert shown.cost == pytest.approx(sequential.cost, rel=1e-9)
        assert np.abs(cost_gradient(problem, shown.plan_controls)).max() < 1e-6
        scene_matches(dash)
    finally:
        dash.close()
        server.stop()


def test_a_failed_ilqr_solve_keeps_the_last_good_result(dashboard, monkeypatch):
    """The real solve runs, then reports `failed` (`conftest.failing_after`)."""
    import app.jobs

    real_solve = app.jobs.solve
    d = dashboard
    good, scene_before = d.solution, d.scene.rollouts["ilqr"].points.copy()
    monkeypatch.setattr(app.jobs, "solve", failing_after(real_solve))
    d.controls["cost.Q.x"].main.value = 50.0
    assert d.wait_idle(60)
    assert d.published == 1 and d.solution is good
    np.testing.assert_array_equal(d.scene.rollouts["ilqr"].points, scene_before)
    assert "iLQR failed (injected failure)" in d.status.content and "Kept the last good result" in d.status.content
    monkeypatch.setattr(app.jobs, "solve", real_solve)  # the next good solve is shown again
    d.controls["cost.Q.x"].main.value = 60.0
    assert d.wait_idle(60) and d.published == 2 and d.solution.scenario.config["cost.Q.x"] == 60.0


@pytest.mark.parametrize(
    "name, label, hint, allowed",
    [
        ("speed", "speed ×", "seconds of the run per second", "[0.1, 5]"),
        ("runs", "seeds K", "closed loops per trial; K more seeds are held out", "[2, 50]"),
        ("trials", "trials", "weights tried", "[4, 400]"),
    ],
)
def test_checked_sliders_show_and_refuse_under_their_params_names(dashboard, name, label, hint, allowed):
    slider = dashboard.speed if name == "speed" else getattr(dashboard.tune, name)
    assert (slider.label, slider.main.label, slider.main.hint) == (label, label, f"{hint}. Allowed: {allowed}")
    good = slider.value
    slider.value = 1000
    assert slider.value == good and slider.message.visible
    assert f"`{label}`: 1000 is out of range; allowed: {allowed}" in slider.message.content
