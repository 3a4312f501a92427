"""The API's docs pages in a real browser, offline (issue 16).

Debian's headless ``chromium``, driven by selenium through Debian's ``chromium-driver``
(``Service("/usr/bin/chromedriver")`` and the browser's path given: selenium-manager is
never asked to download anything), opens ``/docs`` and ``/redoc`` of a real ``fe2dem api``
process. What a user sees: every operation of ``/openapi.json`` rendered (Swagger UI's
operation blocks, ReDoc's operation sections), a picture that is not a white page, no
error in the browser console, and no request to any host but the service. With a token
set the docs stay open (as before), and "Try it out" is refused 401 until the token is
given with "Authorize", then answered 200.

The fixtures (``tests/services/conftest.py``, ``tests/browser.py``) install ``chromium``
and ``chromium-driver`` with apt when they are missing (as ``.ci/run`` does), and fail
naming the command when that fails.
``FE2DEM_SCREENSHOT_DIR=docs/figures`` writes the picture of ``/docs`` as ``api_docs.png``.
"""

import os
import time
from pathlib import Path

import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait
from test_api import Client, _ns, _start_api, _stop

from browser import WAIT_S
from browser import drain as _drain
from browser import only_the_service as _only_the_service
from browser import picture as _picture
from helpers import open_router

pytestmark = pytest.mark.zenoh  # a zenoh router and `fe2dem api` processes

TOKEN = "docs-t0ken"


@pytest.fixture(scope="module")
def router():
    """A zenoh router in this process, for the ``fe2dem api`` processes: its endpoint."""
    endpoint, session = open_router()
    try:
        yield endpoint
    finally:
        session.close()


def _api(endpoint, tmp_path_factory, token=None):
    env = {"FE2DEM_API_TOKEN": token} if token else {}
    store = tmp_path_factory.mktemp("store")
    return _start_api(store, endpoint, _ns(), env_extra=env)


@pytest.fixture(scope="module")
def open_api(router, tmp_path_factory):
    """A real ``fe2dem api`` without a token: its port."""
    port, proc = _api(router, tmp_path_factory)
    try:
        yield port
    finally:
        _stop(proc)


@pytest.fixture(scope="module")
def token_api(router, tmp_path_factory):
    """A real ``fe2dem api`` with ``FE2DEM_API_TOKEN`` set: its port."""
    port, proc = _api(router, tmp_path_factory, TOKEN)
    try:
        yield port
    finally:
        _stop(proc)


def _operations(port):
    """(METHOD, path, operationId) of every operation in the service's /openapi.json."""
    spec = Client(port).json("GET", "/openapi.json")
    return {
        (method.upper(), path, op["operationId"])
        for path, item in spec["paths"].items()
        for method, op in item.items()
    }


def _open(driver, port, page, css, count):
    """Load ``page`` and wait until ``count`` elements match ``css``: those elements."""
    _drain(driver)
    driver.get(f"http://127.0.0.1:{port}{page}")
    try:
        WebDriverWait(driver, WAIT_S).until(
            lambda d: len(d.find_elements(By.CSS_SELECTOR, css)) >= count
        )
    except Exception:
        found = len(driver.find_elements(By.CSS_SELECTOR, css))
        console, urls = _drain(driver)
        raise AssertionError(
            f"{page}: {found} of {count} `{css}` after {WAIT_S} s; console {console}; "
            f"requests {urls}"
        ) from None
    return driver.find_elements(By.CSS_SELECTOR, css)


def test_docs_page_shows_every_operation_offline(browser, open_api):
    operations = _operations(open_api)
    start = time.monotonic()
    blocks = _open(browser, open_api, "/docs", ".opblock", len(operations))
    seconds = time.monotonic() - start
    shown = {
        (
            block.find_element(By.CSS_SELECTOR, ".opblock-summary-method").text,
            block.find_element(By.CSS_SELECTOR, ".opblock-summary-path").get_attribute("data-path"),
        )
        for block in blocks
    }
    assert shown == {(method, path) for method, path, _ in operations}
    assert {"/jobs", "/jobs/{job_id}", "/health"} <= {path for _, path in shown}
    assert browser.title == "fe2dem job service - Swagger UI"
    png, std = _picture(browser)
    assert std > 20, f"/docs is a nearly uniform picture (grey std {std:.1f})"
    console, urls = _drain(browser)
    assert console == [], console
    _only_the_service(urls, open_api)
    assert seconds < WAIT_S
    if os.environ.get("FE2DEM_SCREENSHOT_DIR"):
        Path(os.environ["FE2DEM_SCREENSHOT_DIR"], "api_docs.png").write_bytes(png)


def test_redoc_page_shows_every_operation_offline(browser, open_api):
    operations = _operations(open_api)
    sections = _open(
        browser, open_api, "/redoc", "[data-section-id^='operation/']", len(operations)
    )
    ids = {s.get_attribute("data-section-id").removeprefix("operation/") for s in sections}
    assert ids == {op_id for _, _, op_id in operations}
    assert browser.title == "fe2dem job service - ReDoc"
    _, std = _picture(browser)
    assert std > 20, f"/redoc is a nearly uniform picture (grey std {std:.1f})"
    console, urls = _drain(browser)
    assert console == [], console
    _only_the_service(urls, open_api)


def _status_after_execute(driver, block, previous=None):
    """Click Execute on an opened operation block: the status code of the answer."""
    block.find_element(By.CSS_SELECTOR, ".execute").click()
    cell = ".live-responses-table tbody .response-col_status"

    def answered(_):
        cells = block.find_elements(By.CSS_SELECTOR, cell)
        return cells and cells[0].text.strip() not in ("", previous) and cells[0].text.strip()

    return WebDriverWait(driver, WAIT_S).until(answered)


def test_with_a_token_the_docs_are_open_and_try_it_out_needs_it(browser, token_api):
    """The docs need no token (as before the assets were vendored); the operations
    tried from the page do: 401 without it, 200 once given with Authorize."""
    anonymous = Client(token_api)
    assert anonymous.request("GET", "/jobs")[0] == 401
    assert anonymous.request("GET", "/docs")[0] == 200
    operations = _operations(token_api)  # /openapi.json without a token
    _open(browser, token_api, "/docs", ".opblock", len(operations))
    block = browser.find_element(By.CSS_SELECTOR, "#operations-default-list_jobs_jobs_get")
    block.find_element(By.CSS_SELECTOR, ".opblock-summary-control").click()
    WebDriverWait(browser, WAIT_S).until(
        lambda _: block.find_elements(By.CSS_SELECTOR, ".try-out__btn")
    )
    block.find_element(By.CSS_SELECTOR, ".try-out__btn").click()
    assert _status_after_execute(browser, block) == "401"
    console, _ = _drain(browser)
    assert [e["level"] for e in console] == ["SEVERE"] and "status of 401" in (
        console[0]["message"]
    ), console
    browser.find_element(By.CSS_SELECTOR, ".auth-wrapper .authorize").click()
    field = WebDriverWait(browser, WAIT_S).until(
        lambda d: d.find_elements(By.CSS_SELECTOR, ".modal-ux input")
    )[0]
    field.send_keys(TOKEN)
    browser.find_element(By.CSS_SELECTOR, ".modal-ux .auth-btn-wrapper .authorize").click()
    browser.find_element(By.CSS_SELECTOR, ".modal-ux .btn-done").click()
    assert _status_after_execute(browser, block, previous="401") == "200"
    text = block.find_element(By.CSS_SELECTOR, ".live-responses-table tbody").text
    assert '"jobs": []' in text, text
    console, urls = _drain(browser)
    assert console == [], console
    _only_the_service(urls, token_api)
