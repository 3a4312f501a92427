"""The dashboard's views of one job (issue 16): the field map, the solver messages and the
markers of rejected steps, one Gauss point's RVE and stress path.

In Debian's headless Chromium (``tests/browser.py``) on a real ``fe2dem api --workers 1``
(the ``local_app`` fixture of ``test_dashboard.py``) running the RVE job of
``helpers.job_toml`` (2 × 1 elements, 8 Gauss points): while it runs the map's step slider
follows the newest step and the live solver message is shown; then the map is drawn (pixels:
several colours inside the mesh, other ones for another field and another step; DOM: the
slider's range, the step and λ, the colour bar's min/max, the category legend of ``status``),
the messages panel lists the accepted steps, a click on an element shows its Gauss point
nearest to the click: its RVE drawn (pixels, ``data-particles`` = the API's count, at the
map's step) and its stress path chart. One job serves every check (the machine has 2
cores). A neo-Hookean job cut back on most steps (in-process, ``LocalApi``): its rejected
steps ringed on the curve and listed, the map at displacement × 0, a point's stress path and
the note that it has no RVE (none asked for). An RVE job of ellipses in a D frame: its
frame particles highlighted. Failures and bounds: the step cache keeps the drawn step (least
recently used out), a refused newest step is said so, a refused RVE is asked again, a
refused index is asked at most once a second while a job runs; a tri3 job's Gauss points
placed as the element registry's shape functions place them. The console stays clean.

``FE2DEM_SCREENSHOT_DIR=docs/figures`` writes the pictures of the map
(``dashboard_fields.png``) and of the Gauss-point view (``dashboard_rve.png``).
"""

import base64
import contextlib
import io
import json
import os
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from test_api import Client
from test_api_hardening import LocalApi
from test_api_toml import neo_hooke_toml
from test_dashboard import JOB_WAIT_S, _open, _row, _row_state, _text, _wait, local_app

from macro_server.fe.element_types import ELEMENT_TYPES

from browser import HEIGHT, WIDTH, drain, only_the_service
from helpers import job_toml

pytestmark = pytest.mark.zenoh  # `fe2dem api --workers 1`: its router and worker
__all__ = ["local_app"]  # the fixture, imported for this module
STEPS = 4

# the outlines' grey of the map and the background: not colours of a field
SKIP = {(255, 255, 255), (57, 65, 79)}


def _data(driver, element_id, name):
    return driver.find_element(By.ID, element_id).get_attribute(f"data-{name}")


def _colours(driver, least=400, canvas="map"):
    """The colours of ``canvas`` covering at least ``least`` pixels, SKIP left out: a few
    large flat patches, not the anti-aliased edges. Read as PNG (``toDataURL``), not with
    ``getImageData``, whose repeated readbacks Chromium warns about in the console."""
    url = driver.execute_script(f"return document.getElementById('{canvas}').toDataURL()")
    png = base64.b64decode(url.split(",", 1)[1])
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3)
    colours, counts = np.unique(pixels, axis=0, return_counts=True)
    return {tuple(int(x) for x in c) for c, n in zip(colours, counts) if n >= least} - SKIP


def _pixels(driver, canvas="map"):
    """The canvas's device pixels, (height, width, 3)."""
    url = driver.execute_script(f"return document.getElementById('{canvas}').toDataURL()")
    png = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def _viridis(table, t):
    """The page's colour map at ``t`` in [0, 1], from its own table (``colourOf``'s linear
    interpolation, rounded half up as ``Math.round``)."""
    x = min(1.0, max(0.0, t)) * (len(table) - 1)
    i = min(len(table) - 2, int(np.floor(x)))
    f = x - i
    return tuple(int(np.floor(a + f * (b - a) + 0.5)) for a, b in zip(table[i], table[i + 1]))


def _gauss_at(mesh, u, g, scale=1.0):
    """Gauss point ``g``'s deformed position (displacement × ``scale``), by the element
    registry's own shape functions at its Gauss points (macro_server/fe/element_types.py),
    not a table copied from it."""
    kind = ELEMENT_TYPES[mesh["kind"]]
    per = mesh["gauss_per_element"]
    e, j = divmod(g, per)
    N = kind.shape_functions(kind.gauss_points)[j]
    nodes = mesh["elements"][e]
    return [
        mesh["gauss"][g][c] + scale * sum(N[k] * u[n][c] for k, n in enumerate(nodes))
        for c in (0, 1)
    ]


def _centre(mesh, u, e):
    nodes = mesh["elements"][e]
    return [sum(mesh["nodes"][n][c] + u[n][c] for n in nodes) / len(nodes) for c in (0, 1)]


def _pixel_at(driver, pixels, x, y):
    """The colour of world point (x, y) on the map, through the page's world → canvas
    transform (CSS pixels × the device pixel ratio)."""
    f, dpr = driver.execute_script(
        "return [window.fe2demDashboard.state.views.frame, devicePixelRatio]"
    )
    px, py = dpr * (f["ox"] + f["s"] * x), dpr * (f["oy"] - f["s"] * y)
    return tuple(int(c) for c in pixels[int(round(py)), int(round(px))])


def _assert_colours(driver, where, values, lo, hi):
    """Each world point of ``where`` drawn in the colour the page's table gives its value
    over [lo, hi] (within 2 per channel: a flat fill, no edge)."""
    table = driver.execute_script("return window.fe2demDashboard.viridis")
    pixels = _pixels(driver)
    for (x, y), value in zip(where, values):
        want = _viridis(table, (value - lo) / (hi - lo) if hi > lo else 0.5)
        got = _pixel_at(driver, pixels, x, y)
        assert max(abs(a - b) for a, b in zip(got, want)) <= 2, (x, y, value, got, want)


def _redraw(driver, select_id, value):
    draws = int(_data(driver, "map", "draws"))
    _choose(driver, select_id, value)
    _wait(driver, lambda: int(_data(driver, "map", "draws")) > draws, f"{select_id} {value}")


def _slide(driver, step):
    """The step slider moved to ``step`` as a user would (an input event)."""
    driver.execute_script(
        "const s = document.getElementById('step-slider'); s.value = arguments[0];"
        "s.dispatchEvent(new Event('input'))",
        step,
    )


def _choose(driver, select_id, value):
    driver.execute_script(
        "const s = document.getElementById(arguments[0]); s.value = arguments[1];"
        "s.dispatchEvent(new Event('input'))",
        select_id,
        value,
    )


def _shot(driver, element_id, name):
    """The picture of one part of the page (the element alone, not the window)."""
    if os.environ.get("FE2DEM_SCREENSHOT_DIR"):
        element = driver.find_element(By.ID, element_id)
        driver.execute_script("arguments[0].scrollIntoView()", element)
        time.sleep(0.3)  # the chart's and the canvas's last frame
        Path(os.environ["FE2DEM_SCREENSHOT_DIR"], name).write_bytes(element.screenshot_as_png)


@pytest.fixture(scope="module")
def shown_job(browser, local_app):
    """The RVE job, submitted, followed in the page until done: its id and what the page
    showed while it ran (map step drawn, slider max, live solver message)."""
    client = Client(local_app)
    body = tomllib.loads(job_toml(steps=STEPS, name="views"))
    job_id = client.json("POST", "/jobs", body, expect=201)["id"]
    _open(browser, local_app)
    _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
    browser.execute_script(
        f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
    )
    seen = []
    deadline = time.monotonic() + JOB_WAIT_S
    while (state := _row_state(browser, job_id)) != "done":
        assert state in ("queued", "running"), state
        assert time.monotonic() < deadline, f"job still {state}: {seen[-3:]}"
        sample = browser.execute_script(
            "return [document.getElementById('map').dataset.step,"
            "document.getElementById('step-slider').max,"
            "document.getElementById('solver-live').textContent]"
        )
        if not seen or sample != seen[-1]:
            seen.append(sample)
        time.sleep(0.2)
    return job_id, seen


def test_the_map_follows_the_running_job_with_the_solver_message(browser, shown_job):
    job_id, seen = shown_job
    drawn = [int(s[0]) for s in seen if int(s[0]) >= 0]
    # the slider followed the newest step: a step before the last drawn while it ran,
    # later ones after it, the last one at the end (below)
    assert drawn == sorted(drawn) and any(k < STEPS for k in drawn), seen
    assert any(s[2].startswith("solver: step ") and "accepted" in s[2] for s in seen), seen
    _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the last step")
    slider = browser.find_element(By.ID, "step-slider")
    assert (slider.get_attribute("min"), slider.get_attribute("max")) == ("0", str(STEPS))
    assert slider.get_attribute("value") == str(STEPS)
    assert _text(browser, "step-label").startswith(f"step {STEPS} of {STEPS}, λ = 1.000")


def test_the_map_draws_the_field_with_its_colour_bar_and_changes_with_field_and_step(
    browser, local_app, shown_job
):
    job_id, _ = shown_job
    client = Client(local_app)
    index = client.json("GET", f"/jobs/{job_id}/fields")
    names = [f["name"] for f in index["fields"]]
    options = browser.execute_script(
        "return [...document.getElementById('field-select').options].map(o => o.value)"
    )
    assert options == names and "status" in names, options
    assert browser.find_element(By.ID, "field-select").get_attribute("value") == "dev_strain"
    last = _colours(browser)
    assert len(last) >= 3, last  # 8 Gauss points, each its quarter of its element
    values = client.json("GET", f"/jobs/{job_id}/fields/{STEPS}")["gauss"]["dev_strain"]
    low, high = float(_text(browser, "legend-min")), float(_text(browser, "legend-max"))
    assert low == pytest.approx(min(values), rel=2e-3) and high == pytest.approx(
        max(values), rel=2e-3
    )
    assert _text(browser, "legend-label") == index["fields"][0]["label"]
    assert _data(browser, "legend-range", "step") == str(STEPS)
    _shot(browser, "map-section", "dashboard_fields.png")
    # the pixel at each Gauss point is its value's colour (its quarter, the point-to-quarter
    # assignment and the element mapping right): 8 points, the lowest and highest among them
    mesh = client.json("GET", f"/jobs/{job_id}/mesh")
    step = client.json("GET", f"/jobs/{job_id}/fields/{STEPS}")
    assert mesh["kind"] == "quad4" and len(set(values)) >= 2, values
    points = [_gauss_at(mesh, step["u"], g) for g in range(len(values))]
    # the page places a point by the same shape functions (displacement × 1000: the
    # interpolation, not the tiny displacement, decides)
    placed = browser.execute_script(
        "const d = window.fe2demDashboard, v = d.state.views, u = v.cache.get(arguments[0]).u;"
        "return v.mesh.gauss.map((_, g) => d.gaussAt(v.mesh, g, u, 1000))",
        STEPS,
    )
    for g, xy in enumerate(placed):
        assert xy == pytest.approx(_gauss_at(mesh, step["u"], g, 1000), abs=1e-12), g
    _assert_colours(browser, points, values, min(values), max(values))
    # per element: its centre in the colour of the API's element value
    per_element = step["element"]["dev_strain"]
    centres = [_centre(mesh, step["u"], e) for e in range(len(per_element))]
    _redraw(browser, "field-where", "element")
    _assert_colours(browser, centres, per_element, min(per_element), max(per_element))
    # elements without quarters (as a kind with more points than corners would be): per
    # Gauss point, each element in its API element value's colour over the points' range
    browser.execute_script(
        "const m = window.fe2demDashboard.state.views.mesh;"
        "window.savedQuarters = m.quarters; m.quarters = m.quarters.map(() => null)"
    )
    _redraw(browser, "field-where", "gauss")
    _assert_colours(browser, centres, per_element, min(values), max(values))
    browser.execute_script(
        "window.fe2demDashboard.state.views.mesh.quarters = window.savedQuarters"
    )
    _redraw(browser, "disp-scale", "1")
    # another field: other colours
    draws = int(_data(browser, "map", "draws"))
    _choose(browser, "field-select", "pressure")
    _wait(browser, lambda: int(_data(browser, "map", "draws")) > draws, "the pressure map")
    assert _data(browser, "map", "field") == "pressure"
    pressure = _colours(browser)
    assert len(pressure) >= 3 and pressure != last, (pressure, last)
    # a category field: its legend, no colour bar
    _choose(browser, "field-select", "status")
    _wait(browser, lambda: _data(browser, "map", "field") == "status", "the status map")
    legend = browser.find_elements(By.CSS_SELECTOR, "#categories li")
    status = next(f for f in index["fields"] if f["name"] == "status")
    assert [li.get_attribute("data-code") for li in legend] == list(status["categories"])
    assert not browser.find_element(By.ID, "colorbar").is_displayed()
    _choose(browser, "field-select", "dev_strain")
    # another step: drawn when its fields come (step 1's strains are smaller)
    _slide(browser, 1)
    _wait(browser, lambda: _data(browser, "map", "step") == "1", "step 1 drawn")
    assert _text(browser, "step-label").startswith(f"step 1 of {STEPS}, λ = ")
    # (its colours may be step 4's: each step is coloured over its own range, and a
    # strain field growing in proportion keeps its pattern; its range says the step)
    high1 = float(_text(browser, "legend-max"))
    assert high1 < high, (high1, high)
    # over the newest step's range: step 4's max on the bar, step 1's strains darker
    _choose(browser, "field-range", "newest")
    _wait(browser, lambda: float(_text(browser, "legend-max")) == high, "the newest range")
    assert _data(browser, "map", "step") == "1" and _colours(browser) != last
    assert _data(browser, "legend-range", "step") == str(STEPS)
    assert _text(browser, "legend-range") == f"the newest step's range (step {STEPS})"
    _choose(browser, "field-range", "step")
    assert _data(browser, "legend-range", "step") == "1"
    _slide(browser, STEPS)
    _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the last step again")
    console, urls = drain(browser)
    assert console == [], console
    only_the_service(urls, local_app)


def test_the_step_cache_is_bounded_by_its_values_and_keeps_the_newest_step(browser, shown_job):
    """A bound of 2.5 steps' numbers: two steps kept, the oldest fetched evicted, never the
    newest one; the newest step's range, when its fields are not there, is fetched (the
    legend says this step's range meanwhile, then the newest's)."""
    cache = "const v = window.fe2demDashboard.state.views;"
    one = browser.execute_script(cache + "return v.cache.get(v.drawn).fe2demValues")
    browser.execute_script(  # only the drawn (the newest) step kept
        cache + "for (const k of [...v.cache.keys()]) if (k !== v.drawn) {"
        "v.cacheValues -= v.cache.get(k).fe2demValues; v.cache.delete(k); }"
    )
    browser.execute_script("window.fe2demDashboard.limits.cacheValues = arguments[0]", 2.5 * one)
    try:
        for k in (1, 2, 0):
            _slide(browser, k)
            _wait(browser, lambda k=k: _data(browser, "map", "step") == str(k), f"step {k}")
        kept = browser.execute_script(cache + "return [[...v.cache.keys()], v.cacheValues]")
        assert sorted(kept[0]) == [0, STEPS] and kept[1] <= 2.5 * one, kept
        # the newest step gone (as a running job's new step is not fetched yet)
        browser.execute_script(
            cache + "v.cacheValues -= v.cache.get(arguments[0]).fe2demValues;"
            "v.cache.delete(arguments[0])",
            STEPS,
        )
        _choose(browser, "field-range", "newest")
        _wait(
            browser,
            lambda: _data(browser, "legend-range", "step") == str(STEPS),
            "the newest step fetched for its range",
        )
        assert browser.execute_script(cache + "return v.cache.has(arguments[0])", STEPS)
    finally:
        browser.execute_script("window.fe2demDashboard.limits.cacheValues = 20e6")
        _choose(browser, "field-range", "step")
    _slide(browser, STEPS)
    _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the last step again")
    console, _ = drain(browser)
    assert console == [], console


def test_the_step_cache_never_evicts_the_drawn_step_and_evicts_the_least_used(browser, shown_job):
    """A bound of 2.5 steps' numbers, the newest step gone (as a running job's new step
    not fetched yet): steps 1, 2, 3 then 2 again (a hit: last in the eviction order); the
    newest step's range refused once (the legend says so, not that it is being fetched),
    then fetched: step 3 evicted, not the drawn step 2, so a click still picks a point and
    the field select still redraws."""
    cache = "const v = window.fe2demDashboard.state.views;"
    one = browser.execute_script(cache + "return v.cache.get(v.drawn).fe2demValues")
    browser.execute_script("window.fe2demDashboard.limits.cacheValues = arguments[0]", 2.5 * one)
    try:
        for k in (1, 2):
            _slide(browser, k)
            _wait(browser, lambda k=k: _data(browser, "map", "step") == str(k), f"step {k}")
        browser.execute_script(
            cache + "for (const k of [...v.cache.keys()]) if (k !== v.drawn) {"
            "v.cacheValues -= v.cache.get(k).fe2demValues; v.cache.delete(k); }"
        )
        for k in (3, 2):
            _slide(browser, k)
            _wait(browser, lambda k=k: _data(browser, "map", "step") == str(k), f"step {k}")
        assert browser.execute_script(cache + "return [...v.cache.keys()]") == [3, 2]
        # the drawn step first out by the order (as one shown long ago): kept all the same
        browser.execute_script(
            cache + "const d = v.cache.get(3); v.cache.delete(3); v.cache.set(3, d)"
        )
        browser.execute_script(SLOW, [{"match": f"/fields/{STEPS}$", "status": 409}])
        _choose(browser, "field-range", "newest")
        _wait(
            browser,
            lambda: "was not given: refused by the test" in _text(browser, "legend-range"),
            "the newest step's refusal in the legend",
        )
        assert _data(browser, "legend-range", "step") == "2"
        _redraw(browser, "field-select", "pressure")  # asks for the newest step again
        _wait(
            browser,
            lambda: _data(browser, "legend-range", "step") == str(STEPS),
            "the newest step fetched for its range",
        )
        kept = browser.execute_script(cache + "return [[...v.cache.keys()], v.cacheValues]")
        assert kept[0] == [2, STEPS] and kept[1] <= 2.5 * one, kept
        assert _data(browser, "map", "step") == "2"
        _redraw(browser, "field-select", "dev_strain")
        _click_point(browser, 0, 0)
        _wait(browser, lambda: _data(browser, "point-section", "point") == "0", "the point")
    finally:
        browser.execute_script("window.fe2demDashboard.limits.cacheValues = 20e6")
        _choose(browser, "field-range", "step")
    _slide(browser, STEPS)
    _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the last step again")
    console, _ = drain(browser)
    assert console == [], console


def test_the_newest_steps_range_and_the_slider_share_one_request(browser, local_app, shown_job):
    """The newest step not in the cache, its range asked for (its answer 1 s late), then
    the slider moved to it: one GET /fields/{newest}, both drawn from it."""
    job_id, _ = shown_job
    cache = "const v = window.fe2demDashboard.state.views;"
    _open(browser, local_app)  # one fetch wrapper: its `always` rule counts each request once
    _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
    browser.execute_script(
        f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
    )
    _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the map")
    _slide(browser, 1)
    _wait(browser, lambda: _data(browser, "map", "step") == "1", "step 1")
    browser.execute_script(
        cache + "v.cacheValues -= v.cache.get(arguments[0]).fe2demValues;"
        "v.cache.delete(arguments[0])",
        STEPS,
    )
    rule = {"match": f"/fields/{STEPS}$", "delay": 1000, "always": True}
    browser.execute_script(SLOW, [rule])
    try:
        _choose(browser, "field-range", "newest")  # asks for the newest step (late)
        _slide(browser, STEPS)  # while that is on its way
        _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the newest step")
        assert _data(browser, "legend-range", "step") == str(STEPS)
        assert len(browser.execute_script("return window.fe2demRules[0].times")) == 1
    finally:
        browser.execute_script("window.fe2demRules = []")
        _choose(browser, "field-range", "step")
    console, _ = drain(browser)
    assert console == [], console


def test_the_messages_list_the_accepted_steps_and_the_curve_marks_rejected_ones(
    browser, local_app, shown_job
):
    job_id, _ = shown_job
    client = Client(local_app)
    messages = client.json("GET", f"/jobs/{job_id}/messages")["messages"]
    _wait(
        browser,
        lambda: _data(browser, "messages", "count") == str(len(messages)),
        "the messages",
    )
    items = browser.find_elements(By.CSS_SELECTOR, "#messages li")
    shown = [(li.get_attribute("data-step"), li.get_attribute("data-kind")) for li in items]
    assert shown == [(str(m["step"]), m["kind"]) for m in messages]
    accepted = [int(s) for s, kind in shown if kind == "accepted"]
    assert accepted == list(range(STEPS + 1)), shown
    assert messages[-1]["text"] in items[-1].text
    steps = client.json("GET", f"/jobs/{job_id}/fields")["steps"]
    rejected = sum(1 for s in steps if s["rejected"])
    assert _data(browser, "curve", "rejected") == str(rejected)


def _click_point(driver, element, corner):
    """Click the map at the middle of ``element``'s quarter at its ``corner``: the Gauss
    point the page should pick is the one of that element nearest to the click (computed
    here from the mesh, in the page's own world → canvas transform)."""
    where = driver.execute_script(
        """
        const v = window.fe2demDashboard.state.views, f = v.frame;
        const p = v.mesh.outline[arguments[0]].map(n => v.xy[n]);
        const m = p.length, i = arguments[1];
        const c = p.reduce((a, q) => [a[0] + q[0] / m, a[1] + q[1] / m], [0, 0]);
        const x = (p[i][0] + c[0]) / 2, y = (p[i][1] + c[1]) / 2;
        const canvas = document.getElementById('map');
        return [x, y, f.ox + f.s * x - canvas.clientWidth / 2,
                f.oy - f.s * y - canvas.clientHeight / 2];
        """,
        element,
        corner,
    )
    canvas = driver.find_element(By.ID, "map")
    driver.execute_script("arguments[0].scrollIntoView()", canvas)
    ActionChains(driver).move_to_element_with_offset(canvas, where[2], where[3]).click().perform()
    return where[:2]


def test_a_click_on_an_element_shows_its_gauss_points_rve_and_stress_path(
    browser, local_app, shown_job
):
    job_id, _ = shown_job
    client = Client(local_app)
    mesh = client.json("GET", f"/jobs/{job_id}/mesh")
    per = mesh["gauss_per_element"]
    x, y = _click_point(browser, 1, 2)
    gauss = mesh["gauss"][per : 2 * per]  # element 1's points (u is tiny: the reference ones)
    point = per + min(range(per), key=lambda j: (gauss[j][0] - x) ** 2 + (gauss[j][1] - y) ** 2)
    _wait(browser, lambda: _data(browser, "point-section", "point") == str(point), "the point")
    assert _text(browser, "point-label") == f"{point} (element 1)"
    rve = client.json("GET", f"/jobs/{job_id}/rve/{point}?step={STEPS}")
    n = len(rve["particles"]["x"])
    _wait(browser, lambda: _data(browser, "rve", "particles") == str(n), "the RVE drawn")
    assert _data(browser, "rve", "step") == str(STEPS)
    assert int(_data(browser, "rve", "contacts")) == sum(f > 0 for f in rve["contacts"]["fn"])
    colours = _colours(browser, 30, "rve")
    assert (223, 227, 234) in colours, colours  # the particles' fill
    assert len(colours) >= 2, colours  # and the force chains
    path = client.json("GET", f"/jobs/{job_id}/gauss/{point}")
    _wait(
        browser,
        lambda: _data(browser, "path-chart", "points") == str(len(path["steps"])),
        "the stress path",
    )
    assert len(path["steps"]) == STEPS + 1
    chart = browser.execute_script(
        "const c = window.fe2demDashboard.state.views.pathChart;"
        "return [c.data[0], c.data[5], c.series.map(s => s.label)]"
    )
    assert chart[0] == path["steps"] and chart[1] == pytest.approx(path["q"])
    assert chart[2] == ["step", "σxx", "σyy", "σxy", "p", "q"]
    _shot(browser, "point-section", "dashboard_rve.png")
    # q against p: the path in step order
    _choose(browser, "path-kind", "qp")
    _wait(browser, lambda: _data(browser, "path-chart", "kind") == "qp", "the q–p path")
    qp = browser.execute_script(
        "const c = window.fe2demDashboard.state.views.pathChart; return [c.mode, c.data[1]]"
    )
    assert qp[0] == 2 and qp[1][0] == pytest.approx(path["pressure"])
    assert qp[1][1] == pytest.approx(path["q"])
    assert len(browser.find_elements(By.CSS_SELECTOR, "#path-chart canvas")) == 1
    _choose(browser, "path-kind", "step")
    # the RVE follows the map's step
    _slide(browser, 2)
    _wait(browser, lambda: _data(browser, "rve", "step") == "2", "the RVE at step 2")
    console, urls = drain(browser)
    assert console == [], console
    only_the_service(urls, local_app)


# the page's fetch wrapped: the first request matching each rule (a regular expression
# on the URL; with `always`, every one, their performance.now() in the rule's `times`)
# answered with `status`, or delayed by `delay` ms and, with `truncate`, its stress path
# cut to its first step
SLOW = """
const real = window.fetch.bind(window);
window.fe2demRules = arguments[0];
window.fetch = async (url, init) => {
  const i = window.fe2demRules.findIndex((r) => new RegExp(r.match).test(String(url)));
  if (i < 0) return real(url, init);
  const rules = window.fe2demRules;
  const rule = rules[i].always ? rules[i] : rules.splice(i, 1)[0];
  (rule.times = rule.times || []).push(performance.now());
  const json = { "Content-Type": "application/json" };
  if (rule.status) {
    const body = JSON.stringify({ detail: "refused by the test" });
    return new Response(body, { status: rule.status, headers: json });
  }
  const answer = await real(url, init);
  await new Promise((done) => setTimeout(done, rule.delay || 0));
  if (!rule.truncate) return answer;
  const data = await answer.json();
  const n = data.steps.length;
  for (const key of Object.keys(data)) {
    if (Array.isArray(data[key]) && data[key].length === n) data[key] = data[key].slice(0, 1);
  }
  return new Response(JSON.stringify(data), { status: 200, headers: json });
};
"""

RVE_DRAWN = """
window.rveDrawn = [];
new MutationObserver(() => window.rveDrawn.push(document.getElementById('rve').dataset.point))
  .observe(document.getElementById('rve'), { attributes: true, attributeFilter: ['data-point'] });
"""


def test_late_answers_of_a_point_left_or_of_an_older_request_are_not_drawn(
    browser, local_app, shown_job
):
    """A stress path asked for twice, the first answer late (and cut to one step): the
    second one's stays drawn. A point's RVE whose answer comes after another point was
    clicked: never drawn, only the new point's."""
    job_id, _ = shown_job
    browser.execute_script(SLOW, [{"match": "/gauss/\\d+$", "delay": 1500, "truncate": True}])
    _click_point(browser, 0, 0)
    _wait(browser, lambda: _data(browser, "point-section", "point") == "0", "point 0")
    _click_point(browser, 0, 0)  # again: a second request, answered first
    _wait(browser, lambda: _data(browser, "path-chart", "points") == str(STEPS + 1), "path")
    time.sleep(2.0)  # the first answer has come
    assert _data(browser, "path-chart", "points") == str(STEPS + 1)
    browser.execute_script(RVE_DRAWN)
    browser.execute_script(SLOW, [{"match": "/rve/", "delay": 1500}])
    _click_point(browser, 0, 2)
    first = _data(browser, "point-section", "point")
    _click_point(browser, 1, 0)
    second = _data(browser, "point-section", "point")
    assert first != second
    _wait(browser, lambda: _data(browser, "rve", "point") == second, "the second RVE")
    time.sleep(0.5)
    assert browser.execute_script("return window.rveDrawn") == [second]
    assert _text(browser, "point-label").startswith(second + " ")
    console, _ = drain(browser)
    assert console == [], console


def test_a_finished_job_whose_index_was_refused_once_shows_its_map(browser, local_app, shown_job):
    """GET /fields refused (a 409, as while the service restarts) the first two times: the
    page asks again and the finished job's map is shown, its step the last."""
    job_id, _ = shown_job
    _open(browser, local_app)
    _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
    browser.execute_script(SLOW, [{"match": "/fields$", "status": 409}] * 2)
    browser.execute_script(
        f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
    )
    _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the map", 30)
    assert browser.execute_script("return window.fe2demRules.length") == 0
    assert browser.find_element(By.ID, "map-section").is_displayed()
    console, _ = drain(browser)
    assert console == [], console


def test_an_rve_refused_once_is_asked_again_for_the_same_point_and_step(
    browser, local_app, shown_job
):
    """The first GET /rve refused (a 409, as while the service restarts): the page asks
    again, the RVE is drawn without another point or step chosen."""
    job_id, _ = shown_job
    client = Client(local_app)
    _open(browser, local_app)
    _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
    browser.execute_script(
        f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
    )
    _wait(browser, lambda: _data(browser, "map", "step") == str(STEPS), "the map")
    browser.execute_script(SLOW, [{"match": "/rve/", "status": 409}])
    _click_point(browser, 1, 0)
    point = _wait(browser, lambda: _data(browser, "point-section", "point"), "the point")
    rve = client.json("GET", f"/jobs/{job_id}/rve/{point}?step={STEPS}")
    n = len(rve["particles"]["x"])
    _wait(browser, lambda: _data(browser, "rve", "particles") == str(n), "the RVE drawn")
    assert browser.execute_script("return window.fe2demRules.length") == 0
    assert _data(browser, "point-section", "point") == point
    assert _data(browser, "rve", "step") == str(STEPS)
    console, _ = drain(browser)
    assert console == [], console


@contextlib.contextmanager
def _device_pixels(driver, ratio):
    """The browser's window at ``ratio`` device pixels per CSS pixel, then at 1 again."""

    def metrics(r):
        driver.execute_cdp_cmd(
            "Emulation.setDeviceMetricsOverride",
            {"width": WIDTH, "height": HEIGHT, "deviceScaleFactor": r, "mobile": False},
        )

    metrics(ratio)
    try:
        yield
    finally:
        metrics(1)


def test_a_job_with_rejected_steps_marks_them_and_has_no_rve_to_show(browser, tmp_path):
    """A neo-Hookean job whose Newton (at most 3 iterations) is cut back on most steps: the
    curve rings every step accepted after rejected attempts and the messages list the
    rejections; its map scales the displacement; a click shows the point's stress path and,
    without asking for an RVE, the note that the job has none. On a screen of 2 device
    pixels per CSS pixel: the map's canvas has twice the pixels, and the click still picks
    the point under it."""
    text = neo_hooke_toml("rejected", 2)
    text = text.replace("steps = 2", "steps = 2\nmax_iter = 3").replace("0.3", "0.6")
    with LocalApi(tmp_path / "store") as api, _device_pixels(browser, 2):
        status, _, body = api.client.request(
            "POST", "/jobs/toml", raw=text.encode(), headers={"Content-Type": "application/toml"}
        )
        assert status == 201, body
        job_id = json.loads(body)["id"]
        api.client.wait(job_id)
        steps = api.client.json("GET", f"/jobs/{job_id}/fields")["steps"]
        marked = [s["step"] for s in steps if s["rejected"]]
        messages = api.client.json("GET", f"/jobs/{job_id}/messages")["messages"]
        rejections = [m for m in messages if m["kind"] == "rejected"]
        assert len(marked) >= 2 and rejections, (steps, messages)
        _open(browser, api.port)
        _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
        browser.execute_script(
            f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
        )
        _wait(browser, lambda: _data(browser, "curve", "rejected") == str(len(marked)), "rings")
        ringed = browser.execute_script(
            "const c = window.fe2demDashboard.state.chart;"
            "return c.data[2].filter(y => y !== null).length"
        )
        assert ringed == len(marked)
        _wait(
            browser,
            lambda: _data(browser, "messages", "count") == str(len(messages)),
            "the messages",
        )
        shown = browser.find_elements(By.CSS_SELECTOR, "#messages li[data-kind='rejected']")
        assert [li.get_attribute("data-step") for li in shown] == [
            str(m["step"]) for m in rejections
        ]
        _wait(browser, lambda: _data(browser, "map", "step") == str(len(steps) - 1), "the map")
        # displacement × 0: the reference mesh
        draws = int(_data(browser, "map", "draws"))
        browser.execute_script(
            "const s = document.getElementById('disp-scale'); s.value = '0';"
            "s.dispatchEvent(new Event('input'))"
        )
        _wait(browser, lambda: int(_data(browser, "map", "draws")) > draws, "the redraw")
        nodes = api.client.json("GET", f"/jobs/{job_id}/mesh")["nodes"]
        assert browser.execute_script("return window.fe2demDashboard.state.views.xy") == nodes
        size = browser.execute_script(
            "const c = document.getElementById('map');"
            "return [c.width, c.height, c.clientWidth, c.clientHeight, devicePixelRatio]"
        )
        assert size[4] == 2 and size[:2] == [2 * size[2], 2 * size[3]], size
        _click_point(browser, 0, 0)
        _wait(browser, lambda: _data(browser, "point-section", "point") == "0", "the point")
        _wait(browser, lambda: _data(browser, "path-chart", "points") == str(len(steps)), "path")
        assert _text(browser, "rve-note") == f"job {job_id} has no RVEs (material neo_hooke)"
        assert not browser.find_element(By.ID, "rve").is_displayed()
        console, urls = drain(browser)
        assert console == [], console
        assert not any("/rve/" in url for url in urls), urls
        only_the_service(urls, api.port)


def test_an_ellipse_rve_in_a_frame_shows_its_frame_particles(browser, local_app):
    """An RVE job of ellipses in a D frame (one step): the RVE view draws ellipses and
    highlights the frame's particles (their fill among the canvas's colours, their count
    that of the API's frame)."""
    client = Client(local_app)
    material = 'shape = "ellipse"\nbc = "D"'
    body = tomllib.loads(job_toml(steps=1, name="framed", material=material))
    job_id = client.json("POST", "/jobs", body, expect=201)["id"]
    deadline = time.monotonic() + JOB_WAIT_S
    while client.json("GET", f"/jobs/{job_id}")["state"] in ("queued", "running"):
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert client.json("GET", f"/jobs/{job_id}")["state"] == "done"
    _open(browser, local_app)
    _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
    browser.execute_script(
        f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
    )
    _wait(browser, lambda: _data(browser, "map", "step") == "1", "the map")
    _click_point(browser, 0, 1)
    point = int(_wait(browser, lambda: _data(browser, "point-section", "point"), "the point"))
    rve = client.json("GET", f"/jobs/{job_id}/rve/{point}?step=1")
    assert rve["shape"] == "ellipse" and rve["frame"]["constraint"] == "D", rve["frame"]
    n = len(rve["particles"]["x"])
    _wait(browser, lambda: _data(browser, "rve", "particles") == str(n), "the RVE drawn")
    assert _data(browser, "rve", "shape") == "ellipse"
    assert _data(browser, "rve", "framed") == str(len(rve["frame"]["particles"]))
    colours = _colours(browser, 30, "rve")
    assert {(242, 193, 78), (223, 227, 234)} <= colours, colours  # frame and inner fills
    assert "frame D" in _text(browser, "rve-note")
    console, _ = drain(browser)
    assert console == [], console


def test_a_running_job_whose_index_is_refused_asks_again_at_most_once_a_second(browser, local_app):
    """GET /fields refused on every request while an RVE job runs (one status event per
    solver iteration): the page asks for it again at most once per VIEWS_RETRY_MS (1 s),
    not on every event."""
    client = Client(local_app)
    _open(browser, local_app)
    browser.execute_script(SLOW, [{"match": "/fields$", "status": 409, "always": True}])
    # long enough to be seen running for several seconds (4 steps ran for ~0.6 s, and a
    # poll could miss the running state altogether)
    body = tomllib.loads(job_toml(steps=40, name="index-refused"))
    job_id = client.json("POST", "/jobs", body, expect=201)["id"]
    _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
    browser.execute_script(
        f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
    )
    running = (
        "const jobs = window.fe2demDashboard.state.jobs;"
        "return [performance.now(), jobs.find((j) => j.id === arguments[0]).state]"
    )
    last_running = None
    deadline = time.monotonic() + JOB_WAIT_S
    while True:
        now, state = browser.execute_script(running, job_id)
        if state not in ("queued", "running"):
            break
        if state == "running":
            last_running = now
        assert time.monotonic() < deadline, state
        time.sleep(0.05)
    assert last_running is not None, f"job {job_id} was never seen running"
    times = browser.execute_script("return window.fe2demRules[0].times || []")
    browser.execute_script("window.fe2demRules = []")
    asked = [t for t in times if t <= last_running]
    assert asked, times
    elapsed = last_running - asked[0]
    assert len(asked) <= elapsed / 1000 + 1, (len(asked), elapsed, asked)
    console, _ = drain(browser)
    assert console == [], console


def test_a_tri3_jobs_gauss_points_are_placed_by_its_shape_functions(browser, tmp_path):
    """A neo-Hookean job of triangles (one step, in-process): the page places each Gauss
    point by tri3's shape functions at its Gauss point, as the element registry has them."""
    text = neo_hooke_toml("tri3", 1).replace("ny = 2", 'ny = 2\nelement = "tri3"')
    with LocalApi(tmp_path / "store") as api:
        status, _, body = api.client.request(
            "POST", "/jobs/toml", raw=text.encode(), headers={"Content-Type": "application/toml"}
        )
        assert status == 201, body
        job_id = json.loads(body)["id"]
        api.client.wait(job_id)
        mesh = api.client.json("GET", f"/jobs/{job_id}/mesh")
        step = api.client.json("GET", f"/jobs/{job_id}/fields/1")
        assert mesh["kind"] == "tri3" and mesh["gauss_per_element"] == 1, mesh["kind"]
        _open(browser, api.port)
        _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
        browser.execute_script(
            f"document.querySelector(\"#jobs tbody tr[data-id='{job_id}']\").click()"
        )
        _wait(browser, lambda: _data(browser, "map", "step") == "1", "the map")
        placed = browser.execute_script(
            "const d = window.fe2demDashboard, v = d.state.views, u = v.cache.get(1).u;"
            "return v.mesh.gauss.map((_, g) => d.gaussAt(v.mesh, g, u, 1000))"
        )
        assert len(placed) == len(mesh["gauss"])
        for g, xy in enumerate(placed):
            assert xy == pytest.approx(_gauss_at(mesh, step["u"], g, 1000), abs=1e-12), g
        console, urls = drain(browser)
        assert console == [], console
        only_the_service(urls, api.port)
