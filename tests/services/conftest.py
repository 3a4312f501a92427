"""Fixtures of the browser tests (``test_browser_docs.py``, ``test_dashboard.py``): Debian's
headless Chromium (``tests/browser.py``), installed with apt when missing."""

import pytest

from browser import ensure_chromium, start_browser


@pytest.fixture(scope="session")
def chromium():
    """``/usr/bin/chromium`` and ``/usr/bin/chromedriver``, installed with apt if missing."""
    return ensure_chromium()


@pytest.fixture(scope="module")
def browser(chromium, tmp_path_factory):
    """A headless Chromium for the module's tests."""
    driver = start_browser(*chromium, tmp_path_factory.mktemp("chromium-profile"))
    try:
        yield driver
    finally:
        driver.quit()
