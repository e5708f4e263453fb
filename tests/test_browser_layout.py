"""The panel's layout in a real headless Chromium at 1440x900, measured on the page's boxes.

The leftovers of the last new-user trial: the results table's number columns ran together, the
max-iterations slider crowded the tick labels of the row above, tooltips covered the box being
edited and the "Modified settings" row pushed the panel down when it appeared. Screenshots land in
tests/artifacts/layout_*.png. In CI (CI=true) a missing chromium fails these tests instead of
skipping them.
"""

import pytest

from app.params import PARAMS

from conftest import wait_until
from test_browser import ARTIFACTS, browser_page, close_toasts, number_box, open_tab, type_into  # noqa: F401

# per row of the first results table: each cell's text extent (left, right, top, bottom; px) or null when empty
CELL_TEXT_JS = """() => {
  const table = document.querySelector('.tt-table table');
  return [...table.rows].map(row => [...row.cells].map(cell => {
    if (!cell.innerText.trim()) return null;
    const range = document.createRange();
    range.selectNodeContents(cell);
    const r = range.getBoundingClientRect();
    return [r.left, r.right, r.top, r.bottom];
  }));
}"""

BOX_JS = """(selector) => [...document.querySelectorAll(selector)].map(e => {
  const r = e.getBoundingClientRect();
  return [r.left, r.right, r.top, r.bottom];
})"""

# the tooltips on screen (viser's hints), as boxes
TOOLTIPS_JS = """() => [...document.querySelectorAll('.mantine-Tooltip-tooltip')].filter(e => {
  const s = getComputedStyle(e);
  return s.display !== 'none' && s.visibility !== 'hidden' && Number(s.opacity) > 0.5 && e.offsetParent !== null;
}).map(e => { const r = e.getBoundingClientRect(); return [r.left, r.right, r.top, r.bottom]; })"""


def _box(page, locator) -> tuple[float, float, float, float]:
    b = locator.bounding_box()
    return b["x"], b["x"] + b["width"], b["y"], b["y"] + b["height"]


def _shot(page, name: str, x: float, y: float, width: float, height: float) -> None:
    page.screenshot(path=str(ARTIFACTS / f"layout_{name}.png"), clip={"x": x, "y": y, "width": width, "height": height})


def _overlap(a, b) -> bool:
    return a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]


@pytest.fixture(scope="module")
def page_ready(browser_page):  # noqa: F811 (the fixture imported above)
    dash, page = browser_page
    close_toasts(page)
    page.mouse.move(700, 450)  # over the scene: no tooltip
    return dash, page


def test_the_results_table_columns_keep_apart_and_numbers_are_right_aligned(page_ready):
    dash, page = page_ready
    wait_until(lambda: page.locator(".tt-table table").count() >= 1, message="the results table")
    page.locator(".tt-table").first.screenshot(path=str(ARTIFACTS / "layout_results_table.png"))
    rows = page.evaluate(CELL_TEXT_JS)
    assert len(rows) > 10
    for row in rows:
        cells = [c for c in row if c is not None]
        for left, right in zip(cells[:-1], cells[1:], strict=True):
            assert left[1] + 6 <= right[0], ("adjacent texts closer than 6 px", row)
    columns = len(rows[0])
    for j in range(1, columns - 1):  # the number columns (not the metric, not "better")
        rights = [row[j][1] for row in rows[1:] if j < len(row) and row[j] is not None]
        assert max(rights) - min(rights) <= 1.5, (f"column {j} not right-aligned", rights)


def test_the_max_iterations_slider_keeps_clear_of_the_tick_labels_above(page_ready):
    dash, page = page_ready
    open_tab(page, dash.controls["ilqr.max_iterations"])
    above = dash.controls["ilqr.gradient_tolerance"].log_slider._impl.uuid
    row = dash.controls["ilqr.max_iterations"].uuid
    page.locator(f'[id="{row}"]').scroll_into_view_if_needed()
    ticks = page.evaluate(BOX_JS, f'[id="{above}"] .mantine-Slider-markLabel')
    slider = page.evaluate(BOX_JS, f'[id="{row}"]')[0]
    label = _box(page, page.locator(f'label[for="{row}"]'))
    assert ticks, "the log slider's tick labels"
    lowest = max(t[3] for t in ticks)
    assert lowest + 4 <= slider[2], ("the slider track against the tick labels above", lowest, slider)
    assert not any(_overlap(t, label) for t in ticks), "the row's label against the tick labels above"
    top = min(t[2] for t in ticks) - 60
    _shot(page, "max_iterations", 0, top, 390, 200)


def test_no_tooltip_covers_the_box_being_edited(page_ready):
    dash, page = page_ready
    edited, below = dash.controls["cost.Q.x"], dash.controls["cost.Q.y"]
    open_tab(page, edited)
    box, under = number_box(page, edited), number_box(page, below)
    box.scroll_into_view_if_needed()
    under.hover()  # nothing focused: the hint shows (the tooltips work)
    wait_until(lambda: page.evaluate(TOOLTIPS_JS), timeout=10, message="the hover tooltip")
    _shot(page, "tooltip_hover", 0, 40, 700, 260)
    page.mouse.move(700, 450)
    wait_until(lambda: not page.evaluate(TOOLTIPS_JS), timeout=10, message="the tooltip to close")
    box.click()
    page.keyboard.type("1", delay=90)  # typing in the box, the pointer then rests on the box below
    under.hover()
    edited_box = _box(page, box)
    for _ in range(15):  # the hint opens 0.5 s after the hover: watch for 1.5 s
        covering = [t for t in page.evaluate(TOOLTIPS_JS) if _overlap(t, edited_box)]
        assert not covering, ("a tooltip over the box being edited", covering, edited_box)
        page.wait_for_timeout(100)
    _shot(page, "tooltip_typing", 0, 40, 700, 260)
    page.keyboard.press("Escape")  # back to the value in effect
    wait_until(lambda: box.input_value() == format(dash.config["cost.Q.x"], "g"), message="the value in effect")
    page.mouse.move(700, 450)
    box.evaluate("e => e.blur()")  # leave the box with its old text: nothing to commit
    assert dash.wait_idle(60) and dash.config["cost.Q.x"] == PARAMS["cost.Q.x"].default
    assert dash.wait_idle(60)


def test_the_modified_settings_row_does_not_move_the_panel(page_ready):
    dash, page = page_ready
    control = dash.controls["cost.Q.theta"]
    open_tab(page, control)
    tabs = page.get_by_role("tab", name="Tune", exact=True)
    first_row = page.locator(f'label[for="{dash.controls["cost.Q.x"].uuid}"]')
    page.evaluate("() => document.querySelector('#root').scrollIntoView()")
    before = [*_box(page, tabs), *_box(page, first_row)]
    _shot(page, "modified_none", 0, 0, 390, 300)
    value = dash.config["cost.Q.theta"]
    type_into(page, control, "3")
    wait_until(lambda: dash.config["cost.Q.theta"] == 3.0, message="Q.theta = 3")
    wait_until(lambda: page.get_by_text("Modified settings (", exact=False).count() == 1, message="the title")
    wait_until(lambda: "none" not in page.get_by_text("Modified settings (", exact=False).inner_text(), message="count")
    _shot(page, "modified_one", 0, 0, 390, 300)
    after = [*_box(page, tabs), *_box(page, first_row)]
    assert after == pytest.approx(before, abs=0.5), "the tabs and the first control stay where they were"
    type_into(page, control, format(value, "g"))
    wait_until(lambda: dash.config["cost.Q.theta"] == value, message="Q.theta back")
    assert dash.wait_idle(60)
