"""The dashboard's state and jobs without a browser: proposals, history, baseline, and one test
per threading hazard of issue 11 (each failed against the old app/dashboard.py)."""

import threading

import numpy as np
import pytest

import app.jobs
import app.session
from app.config import Config
from app.state import DashboardState, Verdict

from conftest import wait_until


def test_only_the_latest_refusal_is_marked():
    """Trial: three bad values typed into three boxes left three "not applied" messages."""
    state = DashboardState(Config())
    for key, bad in (("path.waypoints", 99999), ("initial_offset.dtheta", 4.0), ("cost.R.v", 0.0)):
        assert state.propose({key: bad}).verdict is Verdict.REFUSED
        assert list(state.refused) == [key]
    assert state.config == Config()


def test_propose_accepts_refuses_and_undoes():
    state = DashboardState(Config())
    assert state.propose({"cost.R.v": 0.05}).verdict is Verdict.ACCEPTED and state.config["cost.R.v"] == 0.05
    refused = state.propose({"cost.R.v": 0.0})
    assert refused.verdict is Verdict.REFUSED and "[0.0001, 1000]" in refused.errors["cost.R.v"]
    assert state.config["cost.R.v"] == 0.05 and "cost.R.v" in state.refused
    assert state.propose({"cost.R.v": 0.05}).verdict is Verdict.UNCHANGED and "cost.R.v" not in state.refused
    state.propose({"cost.Q.x": 20.0})
    state.undo()
    assert state.config["cost.Q.x"] == 10.0 and state.config["cost.R.v"] == 0.05
    state.undo()
    assert state.config == Config()
    assert state.undo() is None
    state.redo()
    assert state.config["cost.R.v"] == 0.05


def test_a_commit_shows_the_value_in_its_control(dashboard):
    d = dashboard
    d.controls["cost.Q.y"].commit("15")
    d.controls["ilqr.tolerance"].commit("1e-8")
    assert d.controls["cost.Q.y"].main.value == "15" and d.controls["ilqr.tolerance"].main.value == "1e-08"
    d.controls["cost.R.v"].commit("0")
    assert d.controls["cost.R.v"].main.value == "0.1" and d.controls["cost.R.v"].message.visible
    assert d.wait_idle(60)


def test_a_later_refusal_takes_the_earlier_one_from_under_its_box(dashboard):
    """Trial: N `2.5` (refused), then dt `0` (refused): the N box still showed its refusal, which the status
    no longer listed; a later accepted change took both away."""
    d = dashboard
    waypoints, dt = d.controls["path.waypoints"], d.controls["dt"]
    waypoints.commit("2.5", "blur")
    assert waypoints.message.visible and "2.5" in waypoints.message.content
    dt.commit("0")
    assert dt.message.visible and not waypoints.message.visible
    d.controls["cost.Q.x"].commit("12")
    assert not dt.message.visible and not waypoints.message.visible
    assert d.wait_idle(60)


def test_a_refusal_outside_the_config_and_a_settings_refusal_replace_each_other(dashboard):
    """Review: a refused playback speed stayed under its box beside a later refused setting (two marked
    at once), and the other way round."""
    d = dashboard
    dt = d.controls["dt"]
    dt.commit("0")
    assert dt.message.visible and "dt" in d.state.refused
    d.speed.commit("100")
    assert d.speed.message.visible and not dt.message.visible and not d.state.refused
    d.tune.trials.commit("1")
    assert d.tune.trials.message.visible and not d.speed.message.visible
    dt.commit("0")
    assert dt.message.visible and not d.tune.trials.message.visible
    assert d.speed.value == 1.0 and d.config["dt"] == 0.1, "nothing refused was applied"
    # re-trial: a good speed after a refused one took the mark away but the status still said the refusal
    d.speed.commit("100")
    assert "speed ×" in d.status.content and "Not applied" in d.status.content
    d.speed.commit("2")
    assert d.speed.value == 2.0 and not d.speed.message.visible and "Not applied" not in d.status.content


def test_pin_is_an_undo_step(dashboard):
    d = dashboard
    first = d.solution
    assert "pinned" not in d.legend.content and "MPC" not in d.legend.content  # the legend: what is drawn
    d._on_history("Pin baseline")
    assert d.state.baseline is first and "pinned" in d.legend.content
    d.controls["cost.Q.x"].commit("50")
    assert d.wait_idle(60) and d.solution is not first
    assert "iLQR vs pin" in d.results.content
    d._on_history("Undo")  # the Q.x change
    assert d.config["cost.Q.x"] == 10.0 and d.state.baseline is first
    d._on_history("Undo")  # the pin
    assert d.state.baseline is None and "pinned" not in d.legend.content


def blocking_monte_carlo(entered: threading.Event, release: threading.Event):
    real = app.jobs.monte_carlo

    def run(*args, progress=None, **kwargs):
        entered.set()
        release.wait(60)
        return real(*args, progress=progress, **kwargs)

    return run


def enable_noisy_monte_carlo(d, runs="20"):
    d.controls["plant.process_noise.x"].main.value = 0.02
    d.controls["montecarlo.runs"].commit(runs)
    d.controls["montecarlo.enabled"].main.value = True


def test_a_new_solve_is_published_while_a_monte_carlo_runs(dashboard, monkeypatch):
    """Hazard: `_publish` joined the Monte Carlo thread while holding the dashboard lock."""
    d = dashboard
    entered, release = threading.Event(), threading.Event()
    monkeypatch.setattr(app.jobs, "monte_carlo", blocking_monte_carlo(entered, release))
    enable_noisy_monte_carlo(d)
    wait_until(entered.is_set, timeout=60, message="the Monte Carlo to start")
    published = d.published
    d.controls["cost.Q.x"].commit("30")
    try:
        wait_until(lambda: d.published > published, timeout=60, message="the new solve, Monte Carlo still running")
        assert d.solution.scenario.config["cost.Q.x"] == 30.0
        assert d.state.lock.acquire(timeout=5)
        d.state.lock.release()
    finally:
        release.set()


def test_a_notice_survives_the_solve_that_finishes_after_it(dashboard, tmp_path):
    """Hazard: the worker wrote the status without the lock, so "Saved" was overwritten."""
    from app.access import FileAccess

    d = dashboard
    d.access = FileAccess.local(tmp_path)  # the save folder
    d.controls["cost.Q.theta"].commit("3")
    d.save_path.value = "saved.yaml"
    d.save.value = True
    assert d.wait_idle(60)
    assert "Saved" in d.status.content and "Solved" in d.status.content
    d.controls["cost.R.v"].commit("0")
    assert "Not applied" in d.status.content
    d.controls["cost.Q.theta"].main.value = 4.0
    d.controls["cost.Q.theta"].commit("4")
    assert d.wait_idle(60)


def test_play_toggles_from_many_threads_stay_consistent(dashboard):
    """Hazard: the play flag was toggled from the button and the playback thread unlocked."""
    d = dashboard
    d.time.value = d.time.max - 0.05
    threads = [threading.Thread(target=lambda: [d.set_playing(None) for _ in range(51)]) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert d.playing == (d.play.label == "Pause")
    d.set_playing(True)
    wait_until(lambda: not d.playing, timeout=20, message="playback to stop at the end")
    assert d.play.label == "Play" and d.time.value == pytest.approx(d.time.max)


def test_close_stops_a_running_monte_carlo():
    """Hazard: `close()` left the Monte Carlo thread running."""
    import viser

    from app.dashboard import Dashboard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    d = Dashboard(server)
    try:
        assert d.wait_idle(60)
        enable_noisy_monte_carlo(d, "1000")
        wait_until(lambda: d.mc_cancel.visible, timeout=60, message="the Monte Carlo to run")
    finally:
        d.close()
        server.stop()
    assert not d.jobs.mc._thread.is_alive() and not d.jobs.solver._thread.is_alive()


def test_cancel_stops_the_running_monte_carlo(dashboard):
    """Hazard: the cancel button was wired to an event that a new run replaced."""
    d = dashboard
    d.mc_cancel.value = True  # before any Monte Carlo: nothing happens
    enable_noisy_monte_carlo(d, "1000")
    wait_until(lambda: d.mc_cancel.visible, timeout=60, message="the Monte Carlo to run")
    d.mc_cancel.value = True
    wait_until(lambda: "cancelled" in d.mc_results.content, timeout=30, message="the cancel")


def test_monte_carlo_refuses_a_noise_free_plant(dashboard):
    d = dashboard
    d.controls["montecarlo.enabled"].main.value = True
    assert d.wait_idle(60)
    assert "noise-free" in d.mc_results.content and d.mc_summary is None


def test_a_newer_change_stops_a_running_mpc(dashboard, monkeypatch):
    d = dashboard
    statuses = []
    real = app.session.mpc

    def recording_mpc(*args, **kwargs):
        result = real(*args, **kwargs)
        statuses.append(result.status)
        return result

    monkeypatch.setattr(app.session, "mpc", recording_mpc)
    d.controls["path.waypoints"].commit("400")
    d.controls["mpc.horizon"].commit("60")
    d.controls["mpc.enabled"].main.value = True
    wait_until(lambda: "MPC window" in d.state.progress, timeout=60, message="MPC to run")
    d.controls["cost.Q.x"].commit("25")
    assert d.wait_idle(300)
    assert "stopped" in statuses
    assert d.solution.scenario.config["cost.Q.x"] == 25.0 and d.solution.mpc.status.converged
    assert np.all(np.isfinite(d.solution.mpc.states))


def test_concurrent_commits_leave_the_last_one(dashboard):
    """viser runs callbacks on a pool: proposals from many threads end consistent."""
    d = dashboard
    values = [str(v) for v in range(11, 41)]
    threads = [threading.Thread(target=d.controls["cost.Q.y"].commit, args=(v,)) for v in values]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert d.wait_idle(60)
    assert d.solution.scenario.config == d.config and str(int(d.config["cost.Q.y"])) in values


def test_modified_settings_are_marked_and_reset_one_by_one(dashboard):
    d = dashboard
    assert d.panel.modified.label == "Modified settings (none)" and "●" not in d.controls["cost.Q.x"].main.label
    assert not d.panel.modified_pick.visible and not d.panel.modified_reset.visible
    d.controls["cost.Q.x"].commit("70")
    d.controls["dt"].commit("0.2")
    assert d.wait_idle(60)
    assert d.panel.modified.label == "Modified settings (2)"
    assert set(d.panel.modified_pick.options) == {"cost.Q.x", "dt"}
    assert d.panel.modified.visible and d.panel.modified_pick.visible and d.panel.modified_reset.visible
    assert d.controls["cost.Q.x"].main.label.endswith("●") and "(default 10)" in d.panel.modified_list.content
    d.panel.modified_pick.value = "cost.Q.x"
    d.panel.modified_reset.value = True
    assert d.wait_idle(60)
    assert d.config["cost.Q.x"] == 10.0 and d.config["dt"] == 0.2
    assert not d.controls["cost.Q.x"].main.label.endswith("●") and d.controls["dt"].main.label.endswith("●")
    d._on_history("Undo")
    assert d.config["cost.Q.x"] == 70.0


def test_an_unusable_path_upload_changes_nothing(dashboard):
    from viser import UploadedFile  # what viser stores for an upload (a real one: test_browser.py)

    d = dashboard
    config, solution = d.config, d.solution
    d.upload_path._impl.value = UploadedFile("bad.csv", b"x,y\n0,0\n1,nope\n")
    d._on_upload_path(None)
    assert d.wait_idle(30)
    assert d.config == config and d.solution is solution
    assert "Not applied" in d.status.content and "path.points" in d.status.content
    d.upload_path._impl.value = UploadedFile("ok.csv", b"0,0\n1,1\n2,1\n3,0\n")
    d._on_upload_path(None)
    assert d.wait_idle(60)
    assert d.solution.scenario.config["path.points"] == ((0.0, 0.0), (1.0, 1.0), (2.0, 1.0), (3.0, 0.0))


def test_an_open_path_uploaded_after_a_closed_one_of_two_laps_is_driven_once(dashboard):
    """Trial: with `path.laps: 2` (a circle) an open track's upload was refused whole ("more than one lap needs a
    closed path"); the laps were the previous path's. Now it is driven once, and the status says so."""
    from viser import UploadedFile

    d = dashboard
    for key, value in (("path.shape", "circle"), ("path.laps", 2)):
        d.controls[key].main.value = value
        assert d.wait_idle(60) and d.config[key] == value, d.status.content
    rows = b"".join(b"%d,%d\n" % (i, i % 3) for i in range(40))  # a zigzag: open
    d.upload_path._impl.value = UploadedFile("open.csv", b"x,y\n" + rows)
    d._on_upload_path(None)
    assert d.wait_idle(60)
    assert d.config["path.shape"] == "file" and d.config["path.laps"] == 1 and len(d.config["path.points"]) == 40
    assert "an open path: `path.laps` 2 → 1" in d.status.content
    assert d.solution.scenario.config == d.config and not d.solution.scenario.closed


def test_choosing_the_file_shape_without_a_path_says_how_to_get_one(dashboard):
    d = dashboard
    d.controls["path.shape"].main.value = "file"
    assert d.config["path.shape"] == "bell" and d.controls["path.shape"].main.value == "bell"
    assert "Upload path" in d.status.content and d.controls["path.shape"].message.visible
    assert "path.file" in d.controls["path.shape"].message.content


def test_monte_carlo_waits_until_the_inputs_are_still(dashboard, monkeypatch):
    d = dashboard
    entered, release = threading.Event(), threading.Event()
    release.set()
    monkeypatch.setattr(app.jobs, "monte_carlo", blocking_monte_carlo(entered, release))
    monkeypatch.setattr(app.jobs, "MC_QUIET_S", 3.0)
    enable_noisy_monte_carlo(d)
    for i in range(15):  # a tuner dragging a slider: changes 0.1 s apart
        d.controls["cost.Q.x"].main.value = 11.0 + i
        assert not entered.is_set(), f"a Monte Carlo started during the changes (change {i})"
        threading.Event().wait(0.1)
    wait_until(entered.is_set, timeout=60, message="the Monte Carlo once the inputs are still")
    wait_until(lambda: d.mc_summary is not None, timeout=60, message="the Monte Carlo result")
    assert d.solution.scenario.config["cost.Q.x"] == 25.0


def test_a_shorter_path_while_the_playback_is_past_its_end_does_not_hang(dashboard):
    """Hazard: rewinding the time slider inside the render ran its callback in the same thread,
    which took the (non-reentrant) view lock again: the solver thread hung inside
    `server.atomic()`, and no browser got another message."""
    d = dashboard
    d.time.value = 9.0  # 100 waypoints at 0.1 s: 9.9 s
    published = d.published
    d.controls["path.waypoints"].commit("20")  # 1.9 s
    assert d.wait_idle(60), "the solver thread hung"
    wait_until(lambda: d.published > published, timeout=30, message="the shorter path on screen")
    assert d.time.value == 0.0 and d.time.max == pytest.approx(1.9)
    d.controls["cost.Q.x"].commit("20")  # and the dashboard goes on
    assert d.wait_idle(60) and d.solution.scenario.config["cost.Q.x"] == 20.0


def test_the_waypoint_box_shows_the_count_the_path_has(dashboard):
    """An uploaded file is used as given and `path.speed` decides the count: the box says how many
    waypoints the path has (not its minimum or a stale N), and is disabled while a speed is set."""
    from app.session import with_uploaded_path

    d = dashboard
    d._apply_config(
        with_uploaded_path(d.config, "w.csv", b"x,y\n" + b"".join(b"%d,%d\n" % (i, i % 3) for i in range(40))), "upload"
    )
    assert d.wait_idle(60)
    assert d.solution.scenario.problem.N == 40 and int(d.controls["path.waypoints"].main.value) == 40
    d.controls["path.speed"].commit("0.5")
    assert d.wait_idle(60)
    n = d.solution.scenario.problem.N
    assert n != 40 and int(d.controls["path.waypoints"].main.value) == n and d.controls["path.waypoints"].main.disabled
    d.controls["path.speed"].commit("0")
    assert d.wait_idle(60) and not d.controls["path.waypoints"].main.disabled


def test_a_drag_is_one_undo_step_and_a_typed_commit_or_another_setting_starts_a_new_one():
    """Trial: one drag of R omega 0.1 -> 5.37 was ~20 undo steps (one per value the browser sent)."""
    now = [0.0]
    state = DashboardState(Config(), clock=lambda: now[0])
    start = state.config["cost.R.omega"]
    for value in np.linspace(0.2, 5.37, 20):  # the browser sends the dragged value every ~50 ms
        now[0] += 0.05
        assert state.propose({"cost.R.omega": float(value)}, live=True).verdict is Verdict.ACCEPTED
    assert len(state.undo_stack) == 1 and state.config["cost.R.omega"] == 5.37
    now[0] += 0.05
    state.propose({"cost.R.omega": 4.0})  # typed: a new step even within the interval
    now[0] += 0.05
    state.propose({"cost.R.omega": 3.0}, live=True)  # a drag right after the typed value: a new step
    now[0] += 0.05
    state.propose({"cost.R.v": 0.5}, live=True)  # another setting: a new step
    now[0] += 0.05
    state.propose({"cost.R.omega": 2.0}, live=True)  # back to omega: a new step again
    now[0] += 2.0
    state.propose({"cost.R.omega": 1.0}, live=True)  # after a quiet second: a new step
    assert len(state.undo_stack) == 6
    walked = []
    while state.undo() is not None:
        walked.append(state.config["cost.R.omega"])
    assert walked == [2.0, 3.0, 3.0, 4.0, 5.37, start]
    assert state.config == Config()
    state.redo()
    assert state.config["cost.R.omega"] == 5.37, "redo gives the value after the drag's last change"


def test_a_drag_back_to_its_start_leaves_no_step():
    now = [0.0]
    state = DashboardState(Config(), clock=lambda: now[0])
    for value in (10.5, 11.0, 10.0, 12.0):  # Q.x starts at 10: passes it, ends elsewhere
        now[0] += 0.1
        state.propose({"cost.Q.x": value}, live=True)
    assert len(state.undo_stack) == 1
    state.undo()
    assert state.config == Config() and state.undo() is None


def test_a_slider_drag_in_the_dashboard_is_undone_in_one_step(dashboard):
    d = dashboard
    slider = d.controls["cost.R.omega"].log_slider  # a log-scale weight: dragged on its log10 slider
    for exponent in np.linspace(-0.9, 0.73, 12):  # assigned from Python: the callbacks run as for a drag
        slider.value = float(exponent)
    assert d.config["cost.R.omega"] == pytest.approx(10**0.73, rel=1e-3)
    assert not d.history["Undo"].disabled
    d._on_history("Undo")
    assert d.config == Config() and d.controls["cost.R.omega"].main.value == "0.1"
    assert d.history["Undo"].disabled and not d.history["Redo"].disabled
    assert d.wait_idle(60)


def test_history_buttons_are_disabled_when_they_would_do_nothing(dashboard):
    """Trial: Undo, Redo and Unpin looked active at the first load and did nothing."""
    d = dashboard
    assert [d.history[n].disabled for n in ("Undo", "Redo", "Pin baseline", "Unpin")] == [True, True, False, True]
    d._on_history("Pin baseline")
    assert not d.history["Undo"].disabled and not d.history["Unpin"].disabled and d.history["Redo"].disabled
    d._on_history("Unpin")
    assert d.history["Unpin"].disabled
    d._on_history("Undo")  # the unpin: the pin is back
    assert not d.history["Unpin"].disabled and not d.history["Redo"].disabled
    d._on_history("Undo")  # the pin
    assert d.history["Undo"].disabled and d.history["Unpin"].disabled and not d.history["Redo"].disabled
    d.controls["cost.Q.x"].commit("20")
    assert not d.history["Undo"].disabled and d.history["Redo"].disabled
    assert d.wait_idle(60)


def test_a_refused_upload_leaves_the_controls_at_the_last_good_config(dashboard):
    """Trial: after Silverstone (1179 waypoints) a bad CSV was refused but the waypoints box showed 3."""
    from viser import UploadedFile

    d = dashboard
    d.upload_path._impl.value = UploadedFile("w.csv", b"x,y\n" + b"".join(b"%d,%d\n" % (i, i % 3) for i in range(40)))
    d._on_upload_path(None)
    assert d.wait_idle(60) and d.solution.scenario.problem.N == 40
    assert int(d.controls["path.waypoints"].main.value) == 40
    config, solution = d.config, d.solution
    d.upload_path._impl.value = UploadedFile("bad.csv", b"x,y\n0,0\n1,abc\n2,2")
    d._on_upload_path(None)
    assert "Not applied" in d.status.content and "Kept the last good result" in d.status.content
    assert d.config == config and d.solution is solution
    assert int(d.controls["path.waypoints"].main.value) == 40, "the box shows the path that is still solved"
    assert all(c.main.value == d.controls[k].main.value for k, c in d.controls.items())  # nothing half-applied
    assert d.controls["path.shape"].main.value == config["path.shape"]


def test_an_old_refusal_is_cleared_once_another_change_is_applied(dashboard):
    """Trial: `abc` in waypoints N, then 0.05 in dt: the box was back at 100 but its red line stayed."""
    d = dashboard
    d.controls["path.waypoints"].commit("abc")
    assert d.controls["path.waypoints"].message.visible and "abc" in d.controls["path.waypoints"].message.content
    d.controls["path.waypoints"].commit("abc", "leave")  # the user leaves the box: it shows 100 again
    d.controls["dt"].commit("0.05")
    assert d.config["dt"] == 0.05 and d.config["path.waypoints"] == 100
    assert not d.controls["path.waypoints"].message.visible and d.controls["path.waypoints"].message.content == ""
    assert "path.waypoints" not in d.state.refused
    d.controls["dt"].commit("-1")  # a refusal of this box still shows under it
    assert d.controls["dt"].message.visible and d.config["dt"] == 0.05
    assert d.wait_idle(60)


def test_the_monte_carlo_refusal_names_every_noise_source_and_sensor_noise_alone_runs_it(dashboard):
    from app.jobs import monte_carlo_refusal

    d = dashboard
    d.controls["montecarlo.enabled"].main.value = True
    assert d.wait_idle(60)
    message = d.mc_results.content
    assert all(word in message for word in ("process", "actuator", "sensor")), message
    assert monte_carlo_refusal(d.config.replace({"plant.sensor_noise.x": 0.01})) is None


def test_a_preview_is_shown_until_the_solution_of_its_config_and_never_pinned():
    from app.session import build_scenario, preview, solve

    state = DashboardState(Config({"path.waypoints": 40}))
    first = solve(build_scenario(state.config))
    assert state.accept_solution(first, state.revision)
    outcome = state.propose({"cost.Q.x": 30.0})
    scenario = build_scenario(outcome.config)
    quick = preview(scenario, first.ilqr.plan_controls)
    assert quick.preview and not first.preview
    assert not state.accept_preview(quick, outcome.revision - 1), "a preview of an older revision is dropped"
    assert state.accept_preview(quick, outcome.revision)
    assert state.shown is quick and state.solution is first  # exports and pins use the solution, never a preview
    assert "**Preview**" in state.status_markdown()
    assert not state.pin() and state.baseline is None and "preview" in state.notice
    assert state.shown_results() is None  # the solution shown before is of another config
    final = solve(scenario)
    assert state.accept_solution(final, outcome.revision)
    assert state.shown is final and state.preview is None and "Preview" not in state.status_markdown()
    assert not state.accept_preview(quick, outcome.revision), "its solution is already shown"
    assert state.pin() and state.baseline is final
    with pytest.raises(ValueError, match="plan_controls"):
        preview(scenario, first.ilqr.plan_controls[:-1])


def test_a_failed_solve_drops_the_preview_and_keeps_the_last_solution():
    from app.session import build_scenario, preview, solve

    state = DashboardState(Config({"path.waypoints": 40}))
    first = solve(build_scenario(state.config))
    state.accept_solution(first, state.revision)
    outcome = state.propose({"cost.Q.x": 30.0})
    state.accept_preview(preview(build_scenario(outcome.config), first.ilqr.plan_controls), outcome.revision)
    assert state.fail(outcome.revision, "iLQR failed (test)")
    assert state.shown is first and "Kept the last good result" in state.status_markdown()


def test_the_current_value_typed_after_a_refused_one_clears_the_refusal(dashboard):
    """Trial: `4` in the heading offset was refused; then its current value typed again (no change to apply)
    left "4.0 ... out of range" in the status line. A refused box says which value it kept."""
    d = dashboard
    control = d.controls["initial_offset.dtheta"]
    kept = d.config["initial_offset.dtheta"]
    control.commit("4")
    assert "⚠ Not applied" in d.state.notice and "out of range" in control.message.content
    assert f"kept {kept:g}" in control.message.content
    control.commit(f"{kept}")
    assert d.state.notice == "" and not control.message.visible and "initial_offset.dtheta" not in d.state.refused
    assert "out of range" not in d.status.content
