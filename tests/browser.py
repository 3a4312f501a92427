"""Headless Chromium for the browser tests of the API's pages (``/docs``, ``/redoc``, ``/``).

Debian's ``chromium``, driven by selenium through Debian's ``chromium-driver``
(``Service("/usr/bin/chromedriver")`` and the browser's path given: selenium-manager is
never asked to download anything). :func:`ensure_chromium` installs both with apt when
they are missing (as ``.ci/run`` does) and fails naming the command when that fails; the
fixtures ``chromium`` and ``browser`` are in ``tests/services/conftest.py``.
"""

import io
import json
import os
import shutil
import subprocess
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
from PIL import Image

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
APT_PACKAGES = ("chromium", "chromium-driver")
# as root, headless, and nothing of Chromium's own traffic (updates, sync, QUIC probes)
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
)
WIDTH, HEIGHT = 1200, 800
WAIT_S = 60


def ensure_chromium():
    """``/usr/bin/chromium`` and ``/usr/bin/chromedriver``, installed with apt if missing."""
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        if shutil.which("apt-get") is None or os.geteuid() != 0:
            pytest.fail(
                f"{CHROMIUM} or {CHROMEDRIVER} is missing and cannot be installed here "
                f"(needs root and apt-get): apt-get install {' '.join(APT_PACKAGES)}"
            )
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        for command in (
            ["apt-get", "update", "-qq"],
            ["apt-get", "install", "-y", "-qq", *APT_PACKAGES],
        ):
            done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=1800)
            if done.returncode != 0:
                pytest.fail(
                    f"`{' '.join(command)}` failed ({done.returncode}), the browser test "
                    f"needs {' and '.join(APT_PACKAGES)}:\n{done.stdout[-2000:]}"
                    f"{done.stderr[-2000:]}"
                )
        for path in (CHROMIUM, CHROMEDRIVER):
            if not path.exists():
                pytest.fail(f"apt-get installed {' '.join(APT_PACKAGES)} but {path} is missing")
    return CHROMIUM, CHROMEDRIVER


def start_browser(binary, driver_path, profile, height=HEIGHT):
    """A headless Chromium (console and network logs kept) of ``WIDTH`` × ``height``."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(binary)
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={profile}")
    options.add_argument(f"--window-size={WIDTH},{height}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    driver = webdriver.Chrome(service=Service(str(driver_path)), options=options)
    try:
        driver.execute_cdp_cmd(
            "Emulation.setDeviceMetricsOverride",
            {"width": WIDTH, "height": height, "deviceScaleFactor": 1, "mobile": False},
        )
        driver.set_page_load_timeout(WAIT_S)
    except BaseException:
        driver.quit()
        raise
    return driver


def drain(driver):
    """The console entries and the URLs requested since the last call."""
    console = driver.get_log("browser")
    urls = []
    for entry in driver.get_log("performance"):
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.requestWillBeSent":
            urls.append(message["params"]["request"]["url"])
    return console, urls


def only_the_service(urls, port):
    """Every request went to the service (``data:``/``blob:`` made by the page itself;
    ``chrome:`` and ``about:`` are the browser's own blank tab)."""
    origin = f"127.0.0.1:{port}"
    away = [
        url
        for url in urls
        if not (
            urlsplit(url).scheme in ("data", "blob", "chrome", "about")
            or (urlsplit(url).scheme == "http" and urlsplit(url).netloc == origin)
        )
    ]
    assert not away, f"requests to other hosts: {away}"
    assert any(urlsplit(url).netloc == origin for url in urls)


def picture(driver, height=HEIGHT):
    """The screenshot (PNG bytes) and its grey levels' standard deviation."""
    png = driver.get_screenshot_as_png()
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
    assert pixels.shape == (height, WIDTH), pixels.shape
    return png, float(pixels.std())
