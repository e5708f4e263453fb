"""The views on a real viser server, without a browser: results tables, cost by term, CSV export,
decimation, plots and scene handles."""

import csv
import io

import numpy as np
import pytest
import viser

from app.config import Config
from app.controllers import BY_KEY
from app.metrics import fmt
from app.plots import MAX_PLOT_POINTS, TIME_CHARTS, Plots
from app.results import (
    METRICS,
    better,
    cost_terms,
    legend_html,
    metric,
    monte_carlo_markdown,
    results_markdown,
    trajectories_csv,
)
from app.scene import MAX_DRAWN, TrackScene, draw_indices, polyline_segments
from app.session import build_scenario, plant_spec, solve
from solvers.montecarlo import monte_carlo, summarize


def solved(**settings):
    return solve(build_scenario(Config().replace(settings)))


@pytest.fixture(scope="module")
def default():
    return solved()


@pytest.fixture(scope="module")
def noisy_mpc():
    """MPC on, a noisy continuous plant with control limits: every controller differs."""
    return solved(
        **{
            "path.waypoints": 40,
            "mpc.enabled": True,
            "mpc.horizon": 10,
            "plant.kind": "continuous",
            "plant.process_noise.x": 0.01,
            "plant.limits.enabled": True,
            "plant.limits.v_max": 1.5,
        }
    )


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def table(markdown: str) -> dict[str, dict[str, str]]:
    """The first markdown table as {first cell: {header: cell}}."""
    lines = [line for line in markdown.splitlines() if line.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = dict(zip(header, cells, strict=True))
    return rows


def expected_delta(value: float, base: float, spec: str) -> str:
    return f"{format(value - base, '+' + spec)}<br>{100 * (value - base) / abs(base):+.1f}%"


def test_results_table_shows_differences_computed_independently(default):
    rows = table(results_markdown(default, None))
    lqr, ilqr = default.lqr.metrics, default.ilqr.metrics
    row = rows["RMS position error [m]"]
    assert row["LQR"] == f"{lqr['rms_position_error']:.4f}" and row["iLQR"] == f"{ilqr['rms_position_error']:.4f}"
    assert row["iLQR − LQR"] == expected_delta(ilqr["rms_position_error"], lqr["rms_position_error"], ".4f")
    cost = rows["cost J"]
    assert cost["iLQR − LQR"] == expected_delta(default.ilqr.cost, default.lqr.cost, ".4g")
    # the initial offset makes the max error equal for both: printed equal, never "better"
    assert rows["max position error [m]"]["iLQR − LQR"] == "=" and rows["max position error [m]"]["better"] == "≈"
    assert not any(key in rows for key in METRICS if "_" in key), "labels, not raw keys"


def test_pinned_baseline_adds_delta_columns(default):
    changed = solved(**{"cost.Q.x": 40.0})
    rows = table(results_markdown(changed, default))
    for key, label in (("lqr", "LQR"), ("ilqr", "iLQR")):
        now, pinned = getattr(changed, key), getattr(default, key)
        cell = rows["RMS position error [m]"][f"{label} vs pin"]
        assert cell == expected_delta(now.metrics["rms_position_error"], pinned.metrics["rms_position_error"], ".4f")
        # J of other weights measures other things: not compared against the pin, and the table says so
        assert rows["cost J"][f"{label} vs pin"] == "" and rows["J: state error"][f"{label} vs pin"] == ""
    assert "the J rows are not compared: the pin was solved with other weights" in results_markdown(changed, default)
    moved = solved(**{"initial_offset.dx": 0.2})  # the same weights: J is compared
    rows = table(results_markdown(moved, default))
    assert rows["cost J"]["iLQR vs pin"] == expected_delta(moved.ilqr.cost, default.ilqr.cost, ".4g")
    assert "not compared" not in results_markdown(moved, default)
    same = table(results_markdown(default, default))
    assert same["cost J"]["iLQR vs pin"] == "="


def test_better_only_beyond_the_stated_threshold(default):
    m = METRICS["rms_position_error"]
    assert better(m, {"lqr": 1.0, "ilqr": 0.995}) == "≈"  # 0.5 % < 1 %
    assert better(m, {"lqr": 1.0, "ilqr": 0.95}) == "iLQR"
    assert better(m, {"lqr": 1.0, "ilqr": 0.95, "mpc": 0.955}, threshold=0.01) == "iLQR, MPC"  # a tie for best
    assert better(m, {"lqr": 0.96, "ilqr": 0.95, "mpc": 0.955}, threshold=0.02) == "≈"  # all within 2 %
    assert better(METRICS["iterations"], {"lqr": 0, "ilqr": 3}) == ""  # not compared
    # audit: LQR ran away (delay 8); iLQR, alone on the path, was "better" on control effort at 10216 against 9419
    assert better(m, {"lqr": 9419.089, "ilqr": 10216.17}, ran_away={"lqr"}) == ""  # no verdict against the values
    assert better(m, {"lqr": 12.0, "ilqr": 3.0}, ran_away={"lqr"}) == "iLQR"
    assert better(m, {"lqr": 9.0, "ilqr": 3.0, "mpc": 2.0}, ran_away={"lqr"}) == "MPC"  # the others among themselves
    assert better(m, {"lqr": 1.0, "ilqr": 3.0, "mpc": 2.0}, ran_away={"lqr"}) == ""  # ... unless a runaway's is lower
    nan = float("nan")  # review: the answer depended on the order of a NaN runaway
    first, second = ({"lqr": nan, "ilqr": 5.0}, {"ilqr": 5.0, "lqr": nan})
    assert better(m, first, ran_away={"lqr"}) == better(m, second, ran_away={"lqr"}) == "iLQR"
    assert fmt(METRICS["ran_away"], 4 / 1000) == "0.004"  # 4 of 1000 runs ran away: not 0.00
    assert better(m, {"lqr": 0.10001, "ilqr": 0.10003}, threshold=0.0) == "≈"  # they print equal
    gap = 1 - default.ilqr.metrics["rms_position_error"] / default.lqr.metrics["rms_position_error"]
    assert 0.01 < gap < 0.05
    loose = table(results_markdown(default, None, threshold=0.05))["RMS position error [m]"]["better"]
    strict = table(results_markdown(default, None, threshold=0.01))["RMS position error [m]"]["better"]
    assert (loose, strict) == ("≈", "iLQR")
    assert "more than 5%" in results_markdown(default, None, threshold=0.05)


def test_every_metric_is_rendered_with_a_readable_label(default):
    solution = solved()
    for result in (solution.lqr, solution.ilqr):
        result.metrics["max_position_error_after_k0"] = 0.25 if result is solution.lqr else 0.2
    text = results_markdown(solution, None)
    assert "max_position_error_after_k0" not in text
    row = table(text)["max position error after knot 0 [m]"]
    assert row["LQR"] == "0.2500" and row["iLQR"] == "0.2000" and row["better"] == "iLQR"
    assert metric("final_heading_error").title == "final heading error [rad]"


def test_mpc_and_cost_terms_in_the_table(noisy_mpc):
    rows = table(results_markdown(noisy_mpc, None))
    assert "MPC" in rows["cost J"] and "MPC − LQR" in rows["cost J"]
    problem = noisy_mpc.scenario.problem
    for key, result in noisy_mpc.controllers().items():
        terms = cost_terms(problem, result.states, result.controls)
        assert rows["J: control"][BY_KEY[key].label] == f"{terms['control'].sum():.4f}"


def test_cost_terms_sum_to_j(noisy_mpc, default):
    for solution in (default, noisy_mpc):
        problem = solution.scenario.problem
        for result in solution.controllers().values():
            terms = cost_terms(problem, result.states, result.controls)
            assert all(v.shape == (problem.N,) for v in terms.values())
            assert terms["terminal"][:-1].sum() == 0 and terms["state"][-1] == 0 and terms["control"][-1] == 0
            total = sum(v.sum() for v in terms.values())
            assert total == pytest.approx(result.cost, rel=1e-9)
            assert total == pytest.approx(float(problem.cost(result.states, result.controls)), rel=1e-9)


def test_trajectories_csv_parses_back(noisy_mpc, default):
    data = trajectories_csv(noisy_mpc, default)
    reader = csv.reader(io.StringIO(data.decode()))
    header = next(reader)
    rows = list(reader)
    columns = {name: [row[i] for row in rows] for i, name in enumerate(header)}

    def column(name: str) -> np.ndarray:
        return np.array([float(v) for v in columns[name] if v != ""])

    problem = noisy_mpc.scenario.problem
    assert len(rows) == max(problem.N, default.scenario.problem.N)
    np.testing.assert_allclose(column("t"), np.arange(problem.N) * problem.dt, rtol=0, atol=1e-12)
    assert columns["t"][3] == repr(round(3 * problem.dt, 12))  # 0.3, not 0.30000000000000004
    for i, name in enumerate(problem.model.state_names):
        np.testing.assert_array_equal(column(f"ref_{name}"), problem.r[:, i])
    for key, result in noisy_mpc.controllers().items():
        for i, name in enumerate(problem.model.state_names):
            np.testing.assert_array_equal(column(f"{key}_{name}"), result.states[:, i])
        for i, name in enumerate(problem.model.control_names):
            np.testing.assert_array_equal(column(f"{key}_u_{name}"), result.controls[:, i])
    np.testing.assert_array_equal(column("pinned_ilqr_x"), default.ilqr.states[:, 0])
    assert "mpc_x" in header and "pinned_mpc_x" not in header


def test_decimation_keeps_the_endpoints_and_bounds_the_points():
    for n in (2, 10, MAX_DRAWN, MAX_DRAWN + 1, 20_000):
        keep = draw_indices(n)
        assert keep[0] == 0 and keep[-1] == n - 1 and len(keep) == min(n, MAX_DRAWN)
        assert np.all(np.diff(keep) > 0)
    xy = np.column_stack([np.linspace(0, 50, 20_000), np.sin(np.linspace(0, 9, 20_000))])
    segments = polyline_segments(xy, 0.1)
    assert len(segments) == MAX_DRAWN - 1
    np.testing.assert_allclose(segments[0, 0, :2], xy[0], atol=1e-5)
    np.testing.assert_allclose(segments[-1, 1, :2], xy[-1], atol=1e-5)


def test_long_paths_are_decimated_in_the_scene_and_plots(server):
    long = solved(**{"path.waypoints": 5000, "path.shape": "sine"})
    N = long.scenario.problem.N
    scene = TrackScene(server)
    scene.show(long, long, [long.ilqr.states] * 3)
    for handle in (*scene.rollouts.values(), scene.reference, scene.baseline):
        if handle.visible:
            assert len(handle.points) < MAX_DRAWN
    last = scene.to_scene(long.ilqr.states[-1])
    np.testing.assert_allclose(scene.rollouts["ilqr"].points[-1, 1, :2], last, atol=1e-4)
    with server.gui.add_folder("plots"):
        plots = Plots(server.gui)
    plots.show(long, None, N // 2)
    t = plots.data("position_error")[0]
    assert len(t) == MAX_PLOT_POINTS and t[0] == 0 and t[-1] == pytest.approx((N - 1) * long.scenario.problem.dt)


def test_plots_are_finite_with_mpc_baseline_and_limits(server, noisy_mpc, default):
    with server.gui.add_folder("plots"):
        plots = Plots(server.gui)
    problem = noisy_mpc.scenario.problem
    for k in (0, problem.N // 2, problem.N - 1):
        plots.show(noisy_mpc, default, k)
        for key in (*TIME_CHARTS, "cost"):
            assert all(np.all(np.isfinite(y)) for y in plots.data(key)), key
        elapsed = plots.data("v")[-1]
        assert elapsed.sum() == k + 1 and plots.labels("v")[-1] == "elapsed"
    labels = plots.labels("v")
    assert {"reference", "LQR", "iLQR", "MPC", "LQR pinned", "iLQR pinned", "+limit 1.5 m/s"} <= set(labels)
    np.testing.assert_allclose(plots.data("v")[labels.index("MPC") + 1][:-1], noisy_mpc.mpc.controls[:, 0])
    np.testing.assert_allclose(plots.data("v")[labels.index("+limit 1.5 m/s") + 1], 1.5)
    assert "MPC state error" in plots.labels("cost_terms")
    cumulative = plots.data("cost_terms")[plots.labels("cost_terms").index("MPC state error") + 1]
    terms = cost_terms(problem, noisy_mpc.mpc.states, noisy_mpc.mpc.controls)
    assert cumulative[-1] == pytest.approx(terms["state"].sum(), rel=1e-12)
    for chart in plots.charts.values():
        assert all("[" in axis["label"] for axis in chart.axes), "units on both axes"
    plots.show(default, None, 5)  # MPC and the baseline leave again
    assert "MPC" not in plots.labels("v") and "LQR pinned" not in plots.labels("v")
    before = plots.charts["v"].data
    plots.mark(5)
    assert plots.charts["v"].data is before, "an unchanged mark sends nothing"


def test_the_scene_is_drawn_about_the_reference_whatever_its_edges(server, default):
    """Review: the drawing's origin followed the edges too, so new half-widths on the same reference moved the
    drawing under a camera the dashboard does not frame again (it frames on a new reference)."""
    scene = TrackScene(server)
    r = default.scenario.problem.r[:, :2]
    scene.show(default, None, [], edges=(r + [0.0, 1.0], r - [0.0, 1.0]))
    origin, drawn = scene.origin.copy(), scene.rollouts["ilqr"].points.copy()
    np.testing.assert_array_equal(origin, np.round((r.min(axis=0) + r.max(axis=0)) / 2))
    scene.show(default, None, [], edges=(r + [0.0, 9.0], r - [0.0, 3.0]))
    np.testing.assert_array_equal(scene.origin, origin)
    np.testing.assert_array_equal(scene.rollouts["ilqr"].points[..., :2], drawn[..., :2])  # (heights follow framing)


def test_scene_draws_baseline_edges_robots_and_frames_the_path(server, default, noisy_mpc):
    scene = TrackScene(server)
    assert scene.camera_pose(1.6, 1.3) is None
    r = default.scenario.problem.r[:, :2]
    left, right = r + [0.0, 1.0], r - [0.0, 1.0]
    scene.show(noisy_mpc, default, [], edges=(left, right))
    assert all(e.visible for e in scene.edges) and scene.baseline.visible
    np.testing.assert_allclose(scene.edges[0].points[0, 0, :2], scene.to_scene(left[0]), atol=1e-5)
    assert all(scene.rollouts[k].visible and scene.robots[k].visible for k in noisy_mpc.controllers())
    k = scene.set_time(0.5 * (noisy_mpc.scenario.problem.N - 1) * noisy_mpc.scenario.problem.dt)
    for key, result in noisy_mpc.controllers().items():
        np.testing.assert_allclose(scene.robots[key].position[:2], scene.to_scene(result.states[k]), atol=1e-6)
    scene.show(default, None, [default.ilqr.states])
    assert not scene.baseline.visible and not any(e.visible for e in scene.edges)
    assert not scene.rollouts["mpc"].visible and not scene.robots["mpc"].visible
    assert not scene.iterates.visible
    scene.set_iterates_visible(True)
    assert scene.iterates.visible
    scene.frame_path()
    position, look_at = server.initial_camera.position, server.initial_camera.look_at
    assert position[2] > 0 and np.linalg.norm(position - look_at) < 4 * np.ptp(r, axis=0).max()
    scene.show_bundles({"lqr": np.stack([r, r + 0.1]), "ilqr": np.stack([r])})
    assert scene.bundles["lqr"].visible and len(scene.bundles["lqr"].points) == 2 * (len(r) - 1)
    assert not scene.bundles["mpc"].visible
    scene.show_bundles(None)
    assert not any(b.visible for b in scene.bundles.values())


def test_monte_carlo_table(default):
    config = default.scenario.config.replace({"plant.kind": "continuous", "plant.process_noise.x": 0.02})
    solution = solve(build_scenario(config))
    controllers = {k: r for k, r in solution.controllers().items() if r is not None}
    values = monte_carlo(solution.scenario.problem, controllers, plant_spec(config), 8, jobs=1)
    summary = {k: summarize(v) for k, v in values.items()}
    text = monte_carlo_markdown(summary, 8, (0, 7), baseline_summary=summary)
    assert "8 runs" in text and "seeds 0..7" in text and "rms_position_error" not in text
    lines = [line for line in text.splitlines() if line.startswith("| RMS position error")]
    cells = [c.strip() for c in lines[0].strip("|").split("|")]
    mean = {k: summary[k]["rms_position_error"]["mean"] for k in summary}
    assert cells[1] == "mean" and cells[2] == f"{mean['lqr']:.4f}" and cells[3] == "="
    assert cells[6] == expected_delta(mean["ilqr"], mean["lqr"], ".4f")
    assert "LQR vs pin" in text


def test_legend_names_every_controller_and_the_pin():
    html = legend_html()
    assert all(label in html for label in ("reference", "LQR", "iLQR", "MPC", "pinned"))
    # trial: the legend listed MPC, the pin and the Monte Carlo paths when none of them was on screen
    shown = legend_html(("lqr", "ilqr"), pinned=False, monte_carlo=False)
    assert "</span>iLQR</span>" in shown and "</span>LQR</span>" in shown  # each controller's own item
    assert not any(x in shown for x in ("MPC", "pinned", "Monte Carlo"))
    assert "</span>LQR</span>" not in legend_html(("ilqr",), pinned=False, monte_carlo=False)


def test_a_closed_loop_that_ran_away_is_flagged_on_the_dashboard_and_never_better(default):
    from app.state import solved_line

    away = solved(**{"plant.delay_steps": 3, "cost.Q.x": 1000, "cost.Q.y": 1000})
    text = results_markdown(away, None)
    assert "LQR: ok, closed loop diverged" in text and "iLQR: converged_gradient, closed loop diverged" in text
    assert "⚠ iLQR's closed loop ran away: the robot ran" in text
    rows = [line.split("|") for line in text.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert rows and all(row[-2].strip() == "" for row in rows), "no 'better' between two runaways"
    assert "ran away from the path" in solved_line(away)
    calm = results_markdown(default, None)
    assert "diverged" not in calm and "ran away" not in calm and "ran away" not in solved_line(default)
