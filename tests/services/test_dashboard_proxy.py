"""The dashboard where deployments put it: behind a reverse proxy that publishes the service
under a path prefix, and across a restart of the service (issue 16).

A proxy that strips the prefix ``/fe2dem`` (as ``location /fe2dem/ { proxy_pass
http://127.0.0.1:8000/; }`` does) in front of ``fe2dem api --root-path /fe2dem``: the page,
its scripts, a job submitted from it, its live panel and curve, and the docs page with its
operations all work through the proxy, and no request of the browser leaves the prefix.

A restart: the page follows a running job; the service stops (the job goes back to the
queue) and comes back on the same address; without a reload the page follows the resumed
job again, its step advances past the one shown before the stop, and it ends "done".
"""

import http.client
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

import pytest
from selenium.webdriver.common.by import By
from test_api import Client
from test_api_hardening import LocalApi
from test_api_toml import neo_hooke_toml
from test_dashboard import _row_state, _text, _wait

from services.api.config import ApiSettings, SettingsError

from browser import drain

PREFIX = "/fe2dem"


class PrefixProxy:
    """A reverse proxy on a loopback port that forwards ``PREFIX/...`` to ``upstream``'s
    ``/...`` (the client's Host header kept, as ``proxy_set_header Host $http_host``) and
    streams the answers (the event stream included); anything outside the prefix is 404
    and counted in ``outside``."""

    def __init__(self, upstream_port: int):
        self.outside: list[str] = []
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"  # the answer ends with the connection: no re-chunking

            def log_message(self, *args):
                pass

            def forward(self):
                path = self.path
                if not (path == PREFIX or path.startswith(PREFIX + "/")):
                    proxy.outside.append(path)
                    self.send_error(404, "outside the proxy's prefix")
                    return
                body = None
                if "Content-Length" in self.headers:
                    body = self.rfile.read(int(self.headers["Content-Length"]))
                upstream = http.client.HTTPConnection("127.0.0.1", upstream_port, timeout=60)
                headers = {k: v for k, v in self.headers.items() if k.lower() != "connection"}
                upstream.request(
                    self.command, path[len(PREFIX) :] or "/", body=body, headers=headers
                )
                answer = upstream.getresponse()
                self.send_response(answer.status, answer.reason)
                for key, value in answer.getheaders():
                    if key.lower() not in ("transfer-encoding", "connection", "keep-alive"):
                        self.send_header(key, value)
                self.end_headers()
                try:
                    while chunk := answer.read1(65536):
                        self.wfile.write(chunk)
                        self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError, http.client.HTTPException):
                    pass  # the browser left, or the service stopped mid-stream
                finally:
                    upstream.close()

            do_GET = do_POST = do_DELETE = forward

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]

    def __enter__(self):
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()
        return False


def _job_toml(name, steps, n=2):
    return neo_hooke_toml(name=name, steps=steps).replace("nx = 2\nny = 2", f"nx = {n}\nny = {n}")


# ------------------------------------------------------------------ the setting
@pytest.mark.parametrize("bad", ["fe2dem", "/fe2dem/", "/", "/a/../b", "/a?b", "/a b", "/é"])
def test_a_bad_root_path_is_refused_naming_the_option(tmp_path, bad):
    with pytest.raises(SettingsError, match=r"--root-path .*starting with /"):
        ApiSettings.build(store=tmp_path, connect=("tcp/127.0.0.1:7447",), root_path=bad)


def test_the_root_path_option_reaches_the_settings_and_uvicorn(tmp_path):
    from services.api.serve import uvicorn_config
    from services.cli import build_parser

    args = build_parser().parse_args(
        ["api", "--store", str(tmp_path), "--workers", "1", "--root-path", "/lab/fe2dem"]
    )
    settings = ApiSettings.from_args(args, environ={})
    assert settings.root_path == "/lab/fe2dem"
    assert uvicorn_config(object(), settings).root_path == "/lab/fe2dem"
    default = build_parser().parse_args(["api", "--store", str(tmp_path), "--workers", "1"])
    assert ApiSettings.from_args(default, environ={}).root_path == ""


# ------------------------------------------------------------------ behind the proxy
def test_the_dashboard_and_the_docs_work_behind_a_prefix_stripping_proxy(browser, tmp_path):
    with LocalApi(tmp_path / "store", root_path=PREFIX) as api, PrefixProxy(api.port) as proxy:
        base = f"http://127.0.0.1:{proxy.port}{PREFIX}"
        drain(browser)
        browser.get(base + "/")
        _wait(browser, lambda: browser.find_element(By.ID, "no-jobs").is_displayed(), "the page")
        text = _job_toml("behind-proxy", steps=4)
        browser.execute_script("document.getElementById('toml').value = arguments[0]", text)
        browser.find_element(By.ID, "submit").click()
        answer = _wait(
            browser,
            lambda: (
                _text(browser, "submit-message").startswith("queued as ")
                and _text(browser, "submit-message")
            ),
            "the job queued",
        )
        job_id = answer.removeprefix("queued as ")
        _wait(browser, lambda: _row_state(browser, job_id) == "done", "the job done", 120)
        _wait(
            browser,
            lambda: browser.find_element(By.ID, "curve").get_attribute("data-points") == "5",
            "the curve of its 4 steps and the start",
        )
        assert Client(api.port).json("GET", f"/jobs/{job_id}")["state"] == "done"
        console, urls = drain(browser)
        assert console == [], console
        browser.get(base + "/docs")
        _wait(
            browser,
            lambda: len(browser.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")) >= 5,
            "the docs page's operations",
        )
        paths = {
            e.get_attribute("data-path")
            for e in browser.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")
        }
        assert "/jobs/{job_id}" in paths, paths
        console2, urls2 = drain(browser)
        assert console2 == [], console2
    assert proxy.outside == [], proxy.outside  # nothing the page or the docs asked left the prefix
    for url in urls + urls2:
        parts = urlsplit(url)
        if parts.scheme in ("data", "blob", "chrome", "about"):
            continue
        assert parts.netloc == f"127.0.0.1:{proxy.port}", url
        assert parts.path.startswith(PREFIX + "/") or parts.path == PREFIX, url


# ------------------------------------------------------------------ across a restart
def _bound_socket(port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", port))
    sock.listen(128)
    return sock


class ApiOnPort(LocalApi):
    """:class:`LocalApi` on a port chosen before (the restarted service's address)."""

    def __init__(self, store, port, **settings):
        super().__init__(store, **settings)
        self.socket.close()
        self.socket = _bound_socket(port)
        self.port = port
        self.settings = self.settings.model_copy(update={"port": port})


def _shown_step(driver):
    text = driver.execute_script(
        "const e = document.getElementById('live-step'); return e && e.textContent"
    )
    return int(text) if text and text.strip().isdigit() else None


def test_the_live_panel_follows_the_job_again_after_a_service_restart(browser, tmp_path):
    store = tmp_path / "store"
    steps = 400
    with LocalApi(store) as first:
        port = first.port
        job_id = first.client.json(
            "POST",
            "/jobs/toml",
            raw=_job_toml("restart", steps, 6).encode(),
            headers={"Content-Type": "application/toml"},
            expect=201,
        )["id"]
        drain(browser)
        browser.get(f"http://127.0.0.1:{port}/")
        _wait(browser, lambda: _row_state(browser, job_id) == "running", "the job running")
        browser.execute_script(
            "document.querySelector(`#jobs tbody tr[data-id='${arguments[0]}']`).click()", job_id
        )
        _wait(browser, lambda: (_shown_step(browser) or 0) >= 3, "a few steps followed live")
    record = (store / "jobs" / job_id / "record.json").read_text()
    assert '"queued"' in record, record  # it stopped mid-run and waits for the next start
    stopped_at = _shown_step(browser)
    assert stopped_at is not None and stopped_at < steps - 1
    time.sleep(3)  # the page's stream broke off and it retries
    drain(browser)  # what the page asks from now on
    with ApiOnPort(store, port) as second:
        _wait(
            browser,
            lambda: (_shown_step(browser) or 0) > stopped_at + 2,
            "the resumed job's steps followed without a reload",
            120,
        )
        _wait(browser, lambda: _row_state(browser, job_id) == "done", "the job done", 300)
        assert second.client.json("GET", f"/jobs/{job_id}")["state"] == "done"
    console, urls = drain(browser)
    # its event stream was opened again on the new service (not only the list's polling)
    assert any(urlsplit(u).path == f"/jobs/{job_id}/events" for u in urls), urls
    # the stream's fetch fails while the service is down: the only console entries allowed
    assert all(
        "Failed to load resource" in e["message"] or "ERR_CONNECTION_REFUSED" in e["message"]
        for e in console
    ), console
