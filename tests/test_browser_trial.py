"""Findings of the new-user trial, in a real headless Chromium: the boxes outside the config
(Auto-tune budget, playback speed) refuse a value out of range instead of clamping it, the noise
seed is a box, a log slider shows no exponent while dragged, the Auto-tune tab says up front when
the `tune` extra is missing, and the dashboard's export of applied tuned weights carries the
tuning's provenance. Screenshots land in tests/artifacts/trial_*.png.
"""

import pytest
import yaml

from app.config import parse_yaml
from app.tune import DEFAULT_RUNS, DEFAULT_TRIALS

from conftest import wait_until
from test_browser import ARTIFACTS, browser_page, enter, export, number_box, type_into  # noqa: F401  (the fixture)


@pytest.mark.parametrize(
    "field, tab, text, how, allowed, good, new",
    [
        ("runs", "Auto-tune", "1", "type", "[2, 50]", DEFAULT_RUNS, 3),
        ("trials", "Auto-tune", "0", "fill", "[4, 400]", DEFAULT_TRIALS, 24),
        ("speed", None, "100", "type", "[0.1, 5]", 1.0, 2.5),
        ("time", None, "-3", "type", "[0, 9.9]", 0.0, 4.5),  # its range: the run's duration (100 knots of 0.1 s)
        ("time", None, "99999", "fill", "[0, 9.9]", 0.0, 9.9),
    ],
)
def test_a_box_outside_the_config_refuses_out_of_range_and_keeps_the_last_good_value(
    browser_page, field, tab, text, how, allowed, good, new  # noqa: F811
):
    """Trial: seeds K `1` became 2 on blur, trials `0` became 4, speed `100` was taken (its slider
    pinned at 5), all without a word; the playback time kept -3 or 99999 in its box and said nothing."""
    dash, page = browser_page
    slider = {"speed": dash.speed, "time": dash.time}.get(field) or getattr(dash.tune, field)
    if tab:
        page.get_by_role("tab", name=tab, exact=True).click()
    box = number_box(page, slider)
    enter(page, box, text, how)
    wait_until(lambda: slider.message.visible, message=f"the refusal under {slider.label}")
    assert slider.label in slider.message.content and allowed in slider.message.content
    said = page.get_by_text(f"{slider.label}: {text} is out of range")  # as typed (100, not 100.0)
    said.first.wait_for()
    assert said.count() == 2, "under the box and in the status line (the latest refusal)"
    assert slider.value == good and slider.main.value == good, "the last good value is kept"
    assert box.input_value() == text, "the typed text stays while the box has the focus"
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"trial_refused_{field}.png"))
    page.keyboard.press("Tab")
    wait_until(lambda: float(box.input_value()) == good, message="the box to show the last good value")
    page.wait_for_timeout(300)
    assert slider.value == good and float(box.input_value()) == good, "no clamp on blur"
    # leaving the box with a bad text (no Enter) is refused too; then a good value is taken
    box.click()
    box.fill(text)
    page.keyboard.press("Tab")
    wait_until(lambda: float(box.input_value()) == good, message="the box back at the last good value after a blur")
    assert slider.value == good
    enter(page, box, str(new), how)
    taken = f"{slider.label} = {new}, the refusal gone"
    wait_until(lambda: slider.value == new and not slider.message.visible, message=taken)
    slider.value = good


def test_an_out_of_range_value_from_python_is_refused_too(browser_page):  # noqa: F811
    dash, _ = browser_page
    dash.tune.runs.value = 51
    runs = dash.tune.runs
    assert runs.value == DEFAULT_RUNS and runs.main.value == DEFAULT_RUNS and "[2, 50]" in runs.message.content
    dash.tune.runs.value = DEFAULT_RUNS
    assert not dash.tune.runs.message.visible


def test_the_noise_seed_is_a_typed_box_not_a_slider(browser_page):  # noqa: F811
    """Trial: a linear slider over 2^31 seeds."""
    dash, page = browser_page
    control = dash.controls["plant.seed"]
    type_into(page, control, "2147483647")
    wait_until(lambda: dash.config["plant.seed"] == 2147483647, message="the largest seed")
    row = page.locator(f'label[for="{control.uuid}"]').locator("xpath=ancestor::div[.//input][1]")
    assert row.locator('[role="slider"]').count() == 0, "no slider to drag over 2^31 values"
    type_into(page, control, "2147483648", "fill")
    wait_until(lambda: control.message.visible, message="the refusal of 2^31")
    assert "[0, 2147483647]" in control.message.content and dash.config["plant.seed"] == 2147483647
    page.keyboard.press("Tab")
    type_into(page, control, "0")
    wait_until(lambda: dash.config["plant.seed"] == 0, message="the seed back at 0")
    assert dash.wait_idle(60)


def test_dragging_a_log_slider_shows_the_weight_not_its_exponent(browser_page):  # noqa: F811
    """Trial: while dragging Q.theta its tooltip read `3.01` while the box read 1023."""
    dash, page = browser_page
    page.get_by_role("tab", name="Tune", exact=True).click()
    control = dash.controls["cost.Q.theta"]
    start = dash.config["cost.Q.theta"]
    root = page.locator(f'[id="{control.log_slider._impl.uuid}"]')
    thumb = root.locator('[role="slider"]').bounding_box()
    x, y = thumb["x"] + thumb["width"] / 2, thumb["y"] + thumb["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    try:
        for step in range(1, 7):
            page.mouse.move(x + 12 * step, y)
            page.wait_for_timeout(60)
        wait_until(lambda: dash.config["cost.Q.theta"] > start, message="the drag to reach the server")
        weight = format(dash.config["cost.Q.theta"], "g")
        wait_until(lambda: number_box(page, control).input_value() == weight, message="the box to show the weight")
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "trial_log_slider_drag.png"))
        labels = root.locator(".mantine-Slider-label")
        shown = [labels.nth(i).inner_text() for i in range(labels.count()) if labels.nth(i).is_visible()]
        assert shown == [], f"a label over the thumb while dragging: {shown} (the box reads {weight})"
        marks = [m for m in root.locator(".mantine-Slider-markLabel").all_inner_texts() if m]
        in_weights = marks and all(float(m) > 0 for m in marks) and max(map(float, marks)) >= 100
        assert in_weights, f"marks in weight units, not exponents: {marks}"
    finally:
        page.mouse.up()
    dash._apply_config(parse_yaml("{}"), "reset")
    assert dash.wait_idle(60)


def test_the_auto_tune_tab_without_the_tune_extra_says_so_before_run(browser_page, monkeypatch):  # noqa: F811
    """Trial: on the core install the tab said it needs the `tune` extra only after Run, and its
    chart showed an orange "best so far" line at 0 before any trial."""
    import sys

    import viser

    from app.dashboard import Dashboard

    _, page = browser_page
    monkeypatch.setitem(sys.modules, "optuna", None)  # as on the core install: `import optuna` fails
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    dash = Dashboard(server)
    other = page.context.new_page()
    try:
        assert dash.wait_idle(60)
        other.set_viewport_size({"width": 1280, "height": 800})
        other.goto(f"http://127.0.0.1:{server.get_port()}")
        other.wait_for_function("() => !document.body.innerText.includes('Connecting')", timeout=60_000)
        other.get_by_role("tab", name="Auto-tune", exact=True).click()
        other.get_by_text("pip install -e '.[tune]'").first.wait_for()
        run = other.get_by_role("button", name="Run auto-tune")
        assert run.is_disabled(), "Run is disabled up front"
        assert other.get_by_text("objective per trial").count() == 0, "no chart (no line at 0) before a trial"
        ARTIFACTS.mkdir(exist_ok=True)
        other.screenshot(path=str(ARTIFACTS / "trial_auto_tune_core_install.png"))
        dash.tune.start()  # a press that got through anyway starts nothing
        assert dash.tune.wait(1) and dash.tune.result is None and dash.tune._thread is None
    finally:
        other.close()
        dash.close()
        server.stop()


def test_the_trials_chart_shows_from_the_first_trial_and_export_keeps_the_provenance(browser_page):  # noqa: F811
    """Trial: after Apply tuned weights the dashboard's Export YAML had no `provenance` section
    (the CLI's `tune --out` has one); a later edit of a weight drops it."""
    pytest.importorskip("optuna")
    dash, page = browser_page
    noisy = {"plant.process_noise.x": 0.01, "plant.process_noise.y": 0.01}  # tuning refuses a noise-free plant
    dash._apply_config(dash.config.replace(noisy), "noisy plant")
    assert dash.wait_idle(120)
    page.get_by_role("tab", name="Auto-tune", exact=True).click()
    tune = dash.tune
    assert not tune.chart.visible and page.get_by_text("objective per trial").count() == 0, "no chart before a trial"
    assert "provenance" not in yaml.safe_load(export(page))
    page.get_by_role("tab", name="Auto-tune", exact=True).click()
    tune.runs.value, tune.trials.value = 2, 4
    page.get_by_role("button", name="Run auto-tune").click()
    wait_until(lambda: "Auto-tune done" in tune.status.content, timeout=300, message="the tuning to finish")
    page.get_by_text("objective per trial").first.wait_for()
    page.get_by_role("button", name="Apply tuned weights").click()
    result, trial = tune.result, tune.result.best[0]
    wait_until(lambda: all(dash.config[k] == v for k, v in trial.params.items()), message="the tuned weights")
    assert dash.wait_idle(60)
    doc = yaml.safe_load(export(page))
    prov = doc["provenance"]
    spec = result.spec
    assert prov["objective"] == list(spec.objectives) and prov["stat"] == spec.stat
    assert prov["train_seeds"] == [result.train_seeds.start, result.train_seeds.stop - 1]
    assert prov["heldout_seeds"] == [result.heldout_seeds.start, result.heldout_seeds.stop - 1]
    assert prov["best_trial"] == trial.number and prov["trials"] == len(result.trials) == 4
    assert prov["value"]["train"] == dict(zip(spec.objectives, trial.values, strict=True))
    assert prov["value"]["heldout"] == {o: result.heldout["tuned"][o] for o in spec.objectives}
    assert parse_yaml(yaml.safe_dump(doc)) == dash.config, "the export loads as the config on screen"
    key = next(iter(trial.params))
    type_into(page, dash.controls[key], format(trial.params[key] * 2, "g"))
    wait_until(lambda: dash.config[key] == float(format(trial.params[key] * 2, "g")), message=f"{key} edited")
    assert "provenance" not in yaml.safe_load(export(page)), "an edited weight is no longer the tuned one"
    dash._apply_config(parse_yaml("{}"), "reset")
    assert dash.wait_idle(60)


def test_escape_puts_back_the_value_in_effect_not_the_text_before_an_earlier_enter(browser_page):  # noqa: F811
    """Trial: `30` Enter (applied), `abc` Enter (refused), Escape: the box showed 10, the value before the 30,
    while 30 was in effect (the slider, the table, the export); `45` then Escape showed 10 too."""
    dash, page = browser_page
    control = dash.controls["cost.Q.x"]
    before = dash.config["cost.Q.x"]
    try:
        box = type_into(page, control, "30")
        wait_until(lambda: dash.config["cost.Q.x"] == 30.0 and dash.wait_idle(60), message="Q.x = 30")
        enter(page, box, "abc")
        wait_until(lambda: control.message.visible, message="the refusal of abc")
        page.keyboard.press("Escape")
        wait_until(lambda: box.input_value() == "30", message="the box at the value in effect after Escape")
        # review: Escape then at once Tab, or more keys: the abandoned text is never applied
        revision = dash.state.revision
        box.click()
        page.keyboard.press("Control+A")
        page.keyboard.type("45", delay=90)
        page.keyboard.press("Escape")  # no Enter: nothing applied
        assert box.input_value() == "30", "Escape puts the value in effect back at once"
        page.keyboard.press("Tab")  # leave the box: nothing to commit
        box.click()
        page.keyboard.press("End")
        page.keyboard.type("45", delay=90)
        page.keyboard.press("Escape")
        page.keyboard.type("7", delay=90)  # typed after Escape: added to the value in effect
        page.keyboard.press("Enter")
        wait_until(lambda: dash.config["cost.Q.x"] == 307.0, message="Q.x = 307 (30, then 7)")
        assert dash.state.revision == revision + 1, "one change: the 45s were never applied"
        assert dash.wait_idle(60) and box.input_value() == "307"
        # a box outside the config (the Auto-tune tab's trials) does the same
        trials = dash.tune.trials
        page.get_by_role("tab", name="Auto-tune", exact=True).click()
        trials_box = number_box(page, trials)
        enter(page, trials_box, "8")
        wait_until(lambda: trials.value == 8, message="trials = 8")
        page.keyboard.press("Control+A")
        page.keyboard.type("12", delay=90)
        page.keyboard.press("Escape")
        assert trials_box.input_value() == "8", "the trials box at 8 after Escape"
        page.keyboard.press("Tab")
        page.wait_for_timeout(300)
        assert trials.value == 8
    finally:
        dash.tune.trials.value = DEFAULT_TRIALS
        dash.controls["cost.Q.x"].main.value = format(before, "g")
        dash.wait_idle(60)
