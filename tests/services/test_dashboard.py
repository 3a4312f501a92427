"""The dashboard at ``/`` of ``fe2dem api`` (issue 16: the Jobs page, the Workers panel).

Over HTTP: the page and its scripts are served from the package with a
Content-Security-Policy of this origin only, no absolute URL on it, the Host/Origin rules
of every route, and with a token the page (only) without it.

In Debian's headless Chromium (``tests/browser.py``) on a real ``fe2dem api --workers 1``
(its own router and micro worker) and the RVE job of ``helpers.job_toml``: the page loads
with a clean console and no request off the service; a bad job pasted shows its field
error next to the field name (with the wrong value and the admissible ones, as the 422
gives them) and is not queued; a good one uploaded as a file appears in the list, its
progress bar and step advance and its load–displacement curve gets a point per accepted
step while it runs, the files of the finished job are linked; cancel turns a running job
"cancelled"; the Workers panel lists the one live worker and its RVE solves grow while a
job runs. With a token (and no dispatcher: the Workers panel's "no workers"): only the
login form until the token is entered, a wrong one refused, then the list (and after a
reload still, from the tab's sessionStorage).

``FE2DEM_SCREENSHOT_DIR=docs/figures`` writes the picture of the page with a running job
as ``dashboard_jobs.png``.
"""

import json
import os
import re
import time
import tomllib
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait
from test_api import Client, api_with_local_workers
from test_api_hardening import LocalApi
from test_api_toml import neo_hooke_toml

from services.api.dashboard import CONTENT_SECURITY_POLICY, dashboard_html

from browser import HEIGHT, WAIT_S, drain, only_the_service, picture
from helpers import job_toml

pytestmark = pytest.mark.zenoh  # `fe2dem api --workers 1`: its router and worker
TOKEN = "dash-t0ken"
JOB_WAIT_S = 600  # a shared machine: the RVE job's steps take seconds each


# ------------------------------------------------------------------ over HTTP
def test_the_page_is_served_with_its_assets_and_the_host_rules(tmp_path):
    with LocalApi(tmp_path / "store", token=TOKEN) as api:
        anon = Client(api.port)
        status, headers, body = anon.request("GET", "/")
        html = body.decode()
        assert status == 200 and headers["content-type"].startswith("text/html")
        assert headers["content-security-policy"] == CONTENT_SECURITY_POLICY
        assert "'unsafe-inline'" not in CONTENT_SECURITY_POLICY
        assert not re.search(r"(https?:)?//[A-Za-z0-9]", html), html
        assert "<script>" not in html and "{{" not in html
        assets = re.findall(r'(?:src|href)="(/static/[^"]+)"', html)
        assert len(assets) == 5, assets  # favicon, uPlot js + css, app js + css
        for url in assets:
            status, headers, _ = anon.request("GET", url)
            assert status == 200 and headers["x-content-type-options"] == "nosniff", url
        assert anon.request("GET", "/jobs")[0] == 401  # the page is open, the jobs are not
        for extra in ({"Host": "evil.example"}, {"Origin": "http://evil.example"}):
            status, _, body = anon.request("GET", "/", headers=extra)
            assert status == 403 and b"header" in body, extra
        assert anon.request("POST", "/")[0] == 405
    assert '<meta name="fe2dem-token-required" content="yes">' in html
    page = dashboard_html("/fe2dem")
    assert '<meta name="fe2dem-token-required" content="no">' in page
    urls = re.findall(r'(?:src|href|content)="([^"]*/[^"]*)"', page)
    assert urls and all(u.startswith("/fe2dem/") or u == "/fe2dem" for u in urls), urls


# ------------------------------------------------------------------ in the browser
@pytest.fixture(scope="module")
def local_app(tmp_path_factory):
    """``fe2dem api --workers 1`` (no token), a worker alive: its port."""
    with api_with_local_workers(tmp_path_factory.mktemp("local_app")) as (port, store):
        yield port


def _wait(driver, condition, what, timeout=WAIT_S):
    try:
        return WebDriverWait(driver, timeout, poll_frequency=0.1).until(lambda d: condition())
    except Exception:
        console, urls = drain(driver)
        raise AssertionError(f"{what} not within {timeout} s; console {console}") from None


def _shown(driver, element_id):
    return driver.find_element(By.ID, element_id).is_displayed()


def _open(driver, port):
    drain(driver)
    driver.get(f"http://127.0.0.1:{port}/")
    _wait(driver, lambda: _shown(driver, "app") or _shown(driver, "login"), "the page")


# the list is redrawn every second: its rows are read in one script (never stale)
ROW = "const r = document.querySelector(`#jobs tbody tr[data-id='${arguments[0]}']`);"


def _row(driver, job_id):
    """(state, progress bar value) of the job's row, None when it is not in the list."""
    found = driver.execute_script(
        ROW + "return r && [r.dataset.state, r.querySelector('progress').value]", job_id
    )
    return tuple(found) if found else None


def _row_state(driver, job_id):
    row = _row(driver, job_id)
    return row[0] if row is not None else None


def _bar(driver, job_id):
    return float(_row(driver, job_id)[1])


def _click_cancel(driver, job_id):
    return driver.execute_script(
        ROW + "const b = r && r.querySelector('button.cancel'); if (b) b.click(); return !!b",
        job_id,
    )


def _points(driver):
    return int(driver.find_element(By.ID, "curve").get_attribute("data-points"))


def _text(driver, element_id):
    return driver.find_element(By.ID, element_id).text


def _submit(driver):
    driver.find_element(By.ID, "submit").click()
    return _wait(
        driver,
        lambda: re.match(r"(queued as \S+|The job was refused)", _text(driver, "submit-message")),
        "the answer to the submission",
    ).group(0)


def _only_422s(console):
    assert console and all(
        e["level"] == "SEVERE" and "status of 422" in e["message"] for e in console
    ), console


def test_the_page_loads_with_a_clean_console_and_nothing_off_the_service(browser, local_app):
    _open(browser, local_app)
    _wait(browser, lambda: _shown(browser, "no-jobs"), "the empty job list")
    assert not _shown(browser, "login") and browser.title == "fe2dem jobs"
    assert _shown(browser, "submit-section") and not _shown(browser, "job-panel")
    assert not _shown(browser, "map-section") and not _shown(browser, "point-section")
    assert browser.execute_script("return typeof window.uPlot") == "function"
    console, urls = drain(browser)
    assert console == [], console
    only_the_service(urls, local_app)


def test_a_bad_job_shows_its_field_error_next_to_the_field_name(browser, local_app):
    _open(browser, local_app)
    bad = job_toml(steps=2, name="bad", method="newtn")
    browser.execute_script("document.getElementById('toml').value = arguments[0]", bad)
    assert _submit(browser) == "The job was refused"
    errors = browser.find_elements(By.CSS_SELECTOR, "#field-errors .field-error")
    assert [e.get_attribute("data-field") for e in errors] == ["solver.method"]
    name = errors[0].find_element(By.CSS_SELECTOR, ".field-name")
    msg = errors[0].find_element(By.CSS_SELECTOR, ".field-msg")
    assert name.text == "solver.method"
    assert msg.text == (
        "= 'newtn': Input should be 'newton', 'modified_newton' or 'dynamic_relaxation'"
    )
    # next to it: the message on the name's line, right of it
    assert abs(name.location["y"] - msg.location["y"]) < 5
    assert msg.location["x"] > name.location["x"] + name.size["width"]
    # and its line in the text: a click selects it
    line = bad.splitlines().index('method = "newtn"') + 1
    assert errors[0].get_attribute("data-line") == str(line)
    button = errors[0].find_element(By.CSS_SELECTOR, ".field-line")
    assert button.text == f"line {line}"
    button.click()
    selected = browser.execute_script(
        "const t = document.getElementById('toml');"
        "return t.value.slice(t.selectionStart, t.selectionEnd)"
    )
    assert selected == 'method = "newtn"'
    # two wrong fields, one in the second [[bc.displacement]]: each on its own line
    worse = bad.replace(
        'set = "bottom_left"\ncomponent = "x"', 'set = "bottom_left"\ncomponent = "z"'
    )
    browser.execute_script("document.getElementById('toml').value = arguments[0]", worse)
    assert _submit(browser) == "The job was refused"
    errors = browser.find_elements(By.CSS_SELECTOR, "#field-errors .field-error")
    lines = worse.splitlines()
    assert [(e.get_attribute("data-field"), e.get_attribute("data-line")) for e in errors] == [
        ("bc.displacement.1.component", str(lines.index('component = "z"') + 1)),
        ("solver.method", str(lines.index('method = "newtn"') + 1)),
    ]
    assert "= 'z': Input should be 'x' or 'y'" in errors[0].text, errors[0].text
    assert Client(local_app).json("GET", "/jobs") == {"jobs": []}
    console, _ = drain(browser)
    _only_422s(console)


def test_a_good_job_runs_with_its_progress_and_curve_live(browser, local_app, tmp_path):
    _open(browser, local_app)
    steps = 4
    path = tmp_path / "good.toml"
    path.write_text(job_toml(steps=steps, name="good"))
    browser.find_element(By.ID, "toml-file").send_keys(str(path))
    _wait(
        browser,
        lambda: "[material]" in browser.find_element(By.ID, "toml").get_attribute("value"),
        "the uploaded file in the text field",
    )
    answer = _submit(browser)
    assert answer.startswith("queued as "), answer
    job_id = answer.removeprefix("queued as ")
    _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
    assert _text(browser, "job-id") == job_id  # the panel follows the new job
    seen = []  # (points on the curve, step shown, progress bar, λ shown) while it runs
    shot = None
    eta_read = False
    deadline = time.monotonic() + JOB_WAIT_S
    while (state := _row_state(browser, job_id)) != "done":
        assert state in ("queued", "running"), state
        assert time.monotonic() < deadline, f"job still {state}: {seen[-3:]}"
        if state == "running":
            sample = (
                _points(browser),
                _text(browser, "live-step"),
                _bar(browser, job_id),
                _text(browser, "live-load"),
            )
            if not seen or sample != seen[-1]:
                seen.append(sample)
            if not eta_read and sample[0] >= 2:
                # the panel's own state and its ETA read at once: the list's row can still
                # say "running" when the panel has just shown the job done (ETA "–")
                panel, eta = browser.execute_script(
                    "return ['job-state', 'live-eta'].map((i) => "
                    "document.getElementById(i).textContent)"
                )
                if panel == "running":
                    assert re.fullmatch(r"\d+(\.\d)? (s|min|h)", eta), eta
                    assert _text(browser, "live-residual") != ""
                    eta_read = True
            if shot is None and sample[0] >= 3:
                shot = picture(browser, HEIGHT)[0]
        time.sleep(0.1)
    assert eta_read, f"the ETA was never read while the panel showed the job running: {seen}"
    running = seen
    points = [s[0] for s in running]
    bars = [s[2] for s in running]
    assert points == sorted(points) and bars == sorted(bars), running
    # the curve grew while the job ran: several counts of points seen, up to the last steps
    assert len(set(points)) >= 3 and max(points) >= steps - 1, running
    assert len({s[1] for s in running}) >= 3 and any(0 < b < 1 for b in bars), running
    _wait(browser, lambda: _points(browser) == steps + 1, "the whole curve")
    assert _bar(browser, job_id) == 1.0 and _text(browser, "job-state") == "done"
    assert _text(browser, "live-step") == str(steps) and _text(browser, "live-load") == "1.000"
    links = _wait(
        browser,
        lambda: browser.find_elements(By.CSS_SELECTOR, "#files a.file"),
        "the file links",
    )
    paths = {a.get_attribute("data-path") for a in links}
    assert {"result.json", "load_displacement.csv", "checkpoint.h5"} <= paths, paths
    csv_link = next(a for a in links if a.get_attribute("data-path") == "load_displacement.csv")
    href = urlsplit(csv_link.get_attribute("href"))
    assert href.netloc == f"127.0.0.1:{local_app}", href
    status, _, body = Client(local_app).request("GET", href.path)
    assert status == 200 and len(body.decode().strip().splitlines()) == steps + 2
    chart = browser.execute_script(
        "const c = window.fe2demDashboard.state.chart; return [c.data[0].length, "
        "c.series[1].label, c.data[0].every(x => Number.isFinite(x))]"
    )
    assert chart == [steps + 1, "R top_y", True], chart
    canvas = browser.find_element(By.CSS_SELECTOR, "#curve canvas")
    assert canvas.size["width"] > 200 and canvas.size["height"] > 100
    console, urls = drain(browser)
    assert console == [], console
    only_the_service(urls, local_app)
    if os.environ.get("FE2DEM_SCREENSHOT_DIR") and shot is not None:
        Path(os.environ["FE2DEM_SCREENSHOT_DIR"], "dashboard_jobs.png").write_bytes(shot)


def test_cancel_turns_a_running_job_cancelled(browser, local_app):
    _open(browser, local_app)
    long = job_toml(steps=40, name="long")
    browser.execute_script("document.getElementById('toml').value = arguments[0]", long)
    job_id = _submit(browser).removeprefix("queued as ")
    _wait(browser, lambda: _row_state(browser, job_id) == "running", "the job running", 300)
    _wait(browser, lambda: _points(browser) >= 2, "two accepted steps", JOB_WAIT_S)
    assert _click_cancel(browser, job_id)
    _wait(browser, lambda: _row_state(browser, job_id) == "cancelled", "cancelled", 120)
    _wait(browser, lambda: _text(browser, "job-state") == "cancelled", "the panel cancelled")
    assert not _shown(browser, "cancel")
    job = Client(local_app).json("GET", f"/jobs/{job_id}")
    assert job["state"] == "cancelled" and job["progress"]["step"] < 40, job
    # its converged steps are kept: their curve and files
    _wait(browser, lambda: _points(browser) == job["progress"]["step"] + 1, "the kept curve")
    _wait(
        browser,
        lambda: browser.find_elements(By.CSS_SELECTOR, "#files a[data-path='result.json']"),
        "the kept files",
    )
    console, _ = drain(browser)
    assert console == [], console


# the workers table is redrawn every second: read in one script (never stale)
WORKERS = """return [...document.querySelectorAll('#workers tbody tr')].map(r => [
  r.dataset.worker, r.dataset.state, Number(r.querySelector('.solved').textContent),
  Number(r.querySelector('.in-flight').textContent)])"""


def test_the_workers_panel_shows_the_live_worker_and_its_solves_grow(browser, local_app):
    """One live worker listed; while an RVE job runs its RVE solves grow in the page."""
    _open(browser, local_app)
    rows = _wait(browser, lambda: browser.execute_script(WORKERS), "the workers table")
    assert len(rows) == 1 and rows[0][1] == "alive", rows
    assert not _shown(browser, "no-workers") and "1 alive" in _text(browser, "workers-summary")
    before = rows[0][2]
    client = Client(local_app)
    body = tomllib.loads(job_toml(steps=16, name="w"))
    job_id = client.json("POST", "/jobs", body, expect=201)["id"]
    solved = [before]  # the worker's RVE solves shown, each new value, until the job ends
    deadline = time.monotonic() + JOB_WAIT_S
    while client.json("GET", f"/jobs/{job_id}")["state"] in ("queued", "running"):
        assert time.monotonic() < deadline
        if (now := browser.execute_script(WORKERS)[0][2]) != solved[-1]:
            solved.append(now)
        time.sleep(0.1)
    assert client.json("GET", f"/jobs/{job_id}")["state"] == "done"
    total = client.json("GET", "/workers")["workers"][0]["solved"]
    _wait(browser, lambda: browser.execute_script(WORKERS)[0][2] == total, "the final count")
    # it grew while the job ran: a count between the one before and the final one was shown
    assert solved == sorted(solved) and any(before < x < total for x in solved), solved
    console, urls = drain(browser)
    assert console == [], console
    only_the_service(urls, local_app)


def test_with_a_token_only_the_login_form_until_the_token_is_given(browser, tmp_path):
    """Only the login form (no job in the page) until the token is entered, a wrong one
    refused; then the list, also after a reload; a finished job's file downloads (fetched
    with the token and saved from a blob: a plain link could not send the header)."""
    with LocalApi(tmp_path / "store", token=TOKEN) as api:
        status, _, body = api.client.request(
            "POST",
            "/jobs/toml",
            raw=_neo_hooke_toml().encode(),
            headers={"Content-Type": "application/toml"},
        )
        assert status == 201, body
        job_id = json.loads(body)["id"]
        _open(browser, api.port)
        assert _shown(browser, "login") and not _shown(browser, "app")
        assert _row(browser, job_id) is None
        assert browser.find_elements(By.CSS_SELECTOR, "#jobs tbody tr") == []
        console, urls = drain(browser)
        assert console == [], console  # the login form without a 401 first
        assert not any("/jobs" in url for url in urls), urls
        field = browser.find_element(By.ID, "token")
        field.send_keys("wrong-token")
        browser.find_element(By.CSS_SELECTOR, "#login-form button").click()
        _wait(
            browser,
            lambda: _text(browser, "login-message") == "The token was refused.",
            "the refusal",
        )
        assert not _shown(browser, "app") and _row(browser, job_id) is None
        field.clear()
        field.send_keys(TOKEN)
        browser.find_element(By.CSS_SELECTOR, "#login-form button").click()
        _wait(browser, lambda: _shown(browser, "app"), "the job list")
        _wait(browser, lambda: _row(browser, job_id) is not None, "the job in the list")
        assert not _shown(browser, "login")
        # no dispatcher here: the workers panel's empty state
        _wait(browser, lambda: _shown(browser, "no-workers"), "no workers")
        assert not _shown(browser, "workers")
        browser.refresh()  # the token is kept in the tab
        _wait(browser, lambda: _row(browser, job_id) is not None, "the list after a reload")
        assert not _shown(browser, "login")
        api.client.wait(job_id)
        browser.execute_script(ROW + "r.click()", job_id)
        link = _wait(
            browser,
            lambda: browser.find_elements(By.CSS_SELECTOR, "#files a[data-path='result.json']"),
            "the file links",
        )[0]
        downloads = tmp_path / "downloads"
        downloads.mkdir()
        browser.execute_cdp_cmd(
            "Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)}
        )
        link.click()
        _wait(browser, lambda: (downloads / "result.json").is_file(), "the download")
        status, _, expected = api.client.request("GET", f"/jobs/{job_id}/files/result.json")
        assert status == 200
        deadline = time.monotonic() + WAIT_S
        while (downloads / "result.json").read_bytes() != expected:
            assert time.monotonic() < deadline, "the downloaded file differs"
            time.sleep(0.1)
        console, urls = drain(browser)
        assert len(console) == 1 and "status of 401" in console[0]["message"], console
        only_the_service(urls, api.port)
        browser.find_element(By.ID, "logout").click()
        _wait(browser, lambda: _shown(browser, "login"), "the login form again")
        browser.refresh()
        _wait(browser, lambda: _shown(browser, "login"), "the login form after a reload")
        drain(browser)


def _neo_hooke_toml():
    return neo_hooke_toml("guarded", 2)
