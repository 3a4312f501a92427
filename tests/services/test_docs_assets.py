"""The docs pages' and the dashboard's vendored assets (issue 16): what is shipped,
installed and served.

``services/api/static/vendor/`` holds Swagger UI, ReDoc and uPlot as copied from npm
(``versions.json``: versions, licences, checksums); a wheel built from the source ships
them and ``importlib.resources`` finds them in the installed package; over real HTTP the
pages name no other host, the static files are confined to their folder, typed, cached
and revalidated, and the token and Host rules are those of the docs before (open docs,
token on the job routes, Host checked everywhere).
"""

import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_api import Client
from test_api_hardening import LocalApi

from services.api.docs_pages import CONTENT_SECURITY_POLICY, asset_url, static_dir, vendored

REPO = Path(__file__).resolve().parents[2]
VENDOR = REPO / "services" / "api" / "static" / "vendor"
ASSETS = (
    ("swagger-ui", "swagger-ui-bundle.js", "javascript"),
    ("swagger-ui", "swagger-ui.css", "text/css"),
    ("swagger-ui", "favicon-32x32.png", "image/png"),
    ("redoc", "redoc.standalone.js", "javascript"),
    ("uplot", "uPlot.iife.min.js", "javascript"),
    ("uplot", "uPlot.min.css", "text/css"),
)


def _sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_every_vendored_file_is_listed_with_its_checksum_and_licence():
    versions = json.loads((VENDOR / "versions.json").read_text())
    assert set(versions) == {"swagger-ui", "redoc", "uplot"}
    assert versions["swagger-ui"]["package"] == "swagger-ui-dist"
    assert versions["swagger-ui"]["version"].startswith("5.")
    assert versions["redoc"]["package"] == "redoc"
    assert versions["redoc"]["version"].startswith("2.")
    assert versions["uplot"]["package"] == "uplot"
    assert versions["uplot"]["version"].startswith("1.")
    for name, entry in versions.items():
        on_disk = {p.name for p in (VENDOR / name).iterdir()}
        assert on_disk == set(entry["files"]), name
        for file, digest in entry["files"].items():
            assert _sha256(VENDOR / name / file) == digest, f"{name}/{file}"
        assert "LICENSE" in on_disk and entry["license"] in ("Apache-2.0", "MIT")
        readme = (VENDOR / "README.md").read_text()
        assert f"`{entry['package']}` | {entry['version']} | {entry['license']}" in readme
    assert static_dir() == VENDOR.parent
    # the one local change: ReDoc's logo from its CDN (README.md)
    bundle = (VENDOR / "redoc" / "redoc.standalone.js").read_text()
    assert "cdn.redoc.ly" not in bundle and "redoc.standalone.js" in versions["redoc"]["patched"]


def test_an_installed_wheel_ships_the_assets(tmp_path):
    """``pip install`` of a wheel (not the editable checkout): the files are in the
    installed package, where ``importlib.resources`` and ``static_dir`` find them."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package in ("micro_worker", "macro_server", "services"):
        shutil.copytree(REPO / package, src / package, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "w"), "."],
        cwd=src,
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp_path / "w").glob("fe2dem-*.whl")
    target = tmp_path / "site"
    subprocess.run(
        [*pip, "install", "--no-deps", "--no-index", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
    )
    probe = (
        "import json, hashlib\n"
        "from importlib import resources\n"
        "from services.api.docs_pages import static_dir\n"
        "root = resources.files('services.api') / 'static' / 'vendor'\n"
        "out = {'dir': str(static_dir())}\n"
        "for pkg in ('swagger-ui', 'redoc', 'uplot'):\n"
        "    for f in json.loads((root / 'versions.json').read_text())[pkg]['files']:\n"
        "        out[pkg + '/' + f] = hashlib.sha256((root / pkg / f).read_bytes()).hexdigest()\n"
        "dash = resources.files('services.api') / 'static' / 'dashboard'\n"
        "for f in ('index.html', 'app.js', 'app.css'):\n"
        "    out['dashboard/' + f] = hashlib.sha256((dash / f).read_bytes()).hexdigest()\n"
        "print(json.dumps(out))\n"
    )
    found = subprocess.run(
        [sys.executable, "-c", probe],
        cwd=tmp_path,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
        check=True,
        capture_output=True,
        text=True,
    )
    found = json.loads(found.stdout)
    assert Path(found.pop("dir")) == target / "services" / "api" / "static"
    expected = {
        f"{pkg}/{f}": digest
        for pkg, entry in vendored().items()
        for f, digest in entry["files"].items()
    }
    for f in ("index.html", "app.js", "app.css"):
        expected[f"dashboard/{f}"] = _sha256(VENDOR.parent / "dashboard" / f)
    assert found == expected


def test_the_pages_name_no_other_host_and_the_assets_are_served(tmp_path):
    with LocalApi(tmp_path / "store") as api:
        for page, script in (
            ("/docs", asset_url("swagger-ui", "swagger-ui-bundle.js")),
            ("/redoc", asset_url("redoc", "redoc.standalone.js")),
        ):
            status, headers, body = api.client.request("GET", page)
            html = body.decode()
            assert status == 200 and headers["content-type"].startswith("text/html"), page
            assert headers["content-security-policy"] == CONTENT_SECURITY_POLICY
            assert "default-src 'none'" in CONTENT_SECURITY_POLICY
            # no absolute URL at all: every asset from this origin (relative to it)
            assert not re.search(r"(https?:)?//[A-Za-z0-9]", html), (page, html)
            assert f'src="{script}"' in html and "/openapi.json" in html
            assert "fonts.googleapis" not in html
        assert "/jobs/{job_id}" in api.client.json("GET", "/openapi.json")["paths"]
        for package, name, kind in ASSETS:
            url = asset_url(package, name)
            status, headers, body = api.client.request("GET", url)
            assert status == 200, url
            assert kind in headers["content-type"], (url, headers["content-type"])
            assert headers["cache-control"] == "public, max-age=86400"
            assert headers["x-content-type-options"] == "nosniff"
            assert hashlib.sha256(body).hexdigest() == vendored()[package]["files"][name]
            assert f"?v={vendored()[package]['version']}" in url
            status, _, body = api.client.request(
                "GET", url, headers={"If-None-Match": headers["etag"]}
            )
            assert status == 304 and body == b""
        # the route only serves what is under static/ (no docs route for OAuth: no OAuth)
        for path in ("/docs/oauth2-redirect", "/static/vendor/", "/static/vendor/nothing.js"):
            assert api.client.request("GET", path)[0] == 404, path


HOSTILE = (
    "/static/../app.py",
    "/static/vendor/../../app.py",
    "/static/%2e%2e/app.py",
    "/static/vendor/..%2f..%2fapp.py",
    "/static/vendor/%2e%2e%2f%2e%2e%2fapp.py",
    "/static/vendor/swagger-ui/../../../config.py",
    "/static//etc/passwd",
    "/static/%2fetc%2fpasswd",
    "/static/vendor/..\\..\\app.py",
    "/static/vendor/swagger-ui/%00.js",
)


def test_static_paths_stay_inside_the_static_folder(tmp_path):
    secrets = [(REPO / "services" / "api" / "app.py").read_bytes()[:200], b"root:"]
    with LocalApi(tmp_path / "store") as api:
        for path in HOSTILE:
            status, _, body = api.client.request("GET", path)
            assert status in (400, 404), (path, status)
            assert not any(s in body for s in secrets), path


def test_docs_stay_open_with_a_token_and_the_host_check_holds(tmp_path):
    """As before the assets moved: /docs, /redoc, /openapi.json (and now the static files)
    need no token, the job routes do; a Host not served is refused on all of them."""
    with LocalApi(tmp_path / "store", token="s3cret-token") as api:
        anon = Client(api.port)
        assert anon.request("GET", "/jobs")[0] == 401
        for path in ("/docs", "/redoc", "/openapi.json", asset_url("redoc", "redoc.standalone.js")):
            assert anon.request("GET", path)[0] == 200, path
            status, _, body = anon.request("GET", path, headers={"Host": "evil.example"})
            assert status == 403 and b"Host header" in body, path
            status, _, body = anon.request("GET", path, headers={"Origin": "http://evil.example"})
            assert status == 403 and b"Origin header" in body, path
        assert api.client.json("GET", "/jobs") == {"jobs": []}


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_the_pages_follow_a_root_path(tmp_path, page):
    """Behind a proxy prefix (uvicorn's --root-path) every URL of the page carries it."""
    import asyncio

    from services.api.app import create_app
    from services.api.config import ApiSettings
    from services.api.manager import JobManager

    settings = ApiSettings.build(store=tmp_path, connect=("tcp/127.0.0.1:7447",))
    app = create_app(settings, JobManager(tmp_path))
    sent = []

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http",
        "method": "GET",
        "path": "/fe2dem" + page,
        "raw_path": ("/fe2dem" + page).encode(),
        "root_path": "/fe2dem",
        "query_string": b"",
        "headers": [(b"host", b"127.0.0.1")],
        "scheme": "http",
        "server": ("127.0.0.1", 80),
        "client": ("127.0.0.1", 1),
    }
    asyncio.run(app.router(scope, receive, send))
    html = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    urls = re.findall(r'(?:src|href|url|spec-url)[=:]\s*["\']([^"\']+)', html.decode())
    assert urls and all(u.startswith("/fe2dem/") for u in urls), urls
