"""Responsiveness of the dashboard's field map (issue 16) on a 512-element job.

Starts ``fe2dem api`` (no workers: a neo-Hookean job needs none; ``--connect`` names a
port where no router listens) with a store in a temporary folder, runs a neo-Hookean job
of 16 × 32 quad4 elements (2 048 Gauss points) and 100 load steps (simple shear of the
top), waits for it, then opens the dashboard in Debian's headless Chromium
(``tests/browser.py``), selects the job and measures:

* first draw: from the click on the job's row to the map drawn (the page's
  ``data-first-ms``: mesh, index and the last step's fields fetched, parsed and drawn);
* slider → map drawn, per step not yet fetched (``--scrub`` steps spread over the run,
  each one moved to and waited for: the page's ``data-drawn-ms``, from the input event to
  the end of the draw), and per step already fetched (a redraw from the cache);
* a drag: every step from 0 to the one before the last as fast as input events come (one
  script, before anything else is fetched), the time until that step is drawn and how many
  ``/fields/{step}`` requests it made (the page asks for one step at a time, the newest
  wish next, so a drag does not queue one per step);
* JS long tasks (``PerformanceObserver('longtask')``, > 50 ms) during the scrubbing;
* the JS heap after the scrubbing (after a garbage collection: CDP ``Runtime.getHeapUsage``,
  and ``performance.memory``), with the steps the page's cache holds and their numbers
  (bounded by count of numbers, ``LIMITS.cacheValues`` in app.js);
* the ``GET /jobs/{id}/fields/{step}`` response sizes and times (urllib, outside the page).

Prints one JSON object and writes docs/bench_dashboard.json::

    python bench/bench_dashboard.py            # 512 elements, 100 steps, 30 scrubbed
    python bench/bench_dashboard.py --quick    # 4 × 8 elements, 10 steps (a smoke run)
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import _common as C

sys.path.insert(0, str(C.ROOT / "tests"))

from browser import ensure_chromium, start_browser  # noqa: E402

OUT = C.ROOT / "docs" / "bench_dashboard.json"


def job_toml(nx: int, ny: int, steps: int) -> str:
    """A neo-Hookean rectangle nx × ny (width 1, height ny / nx), the top sheared by 0.3."""
    return f"""
name = "bench-dashboard"
[mesh]
nx = {nx}
ny = {ny}
width = 1.0
height = {ny / nx}
[material]
type = "neo_hooke"
mu = 1.0
lam = 2.0
[[bc.displacement]]
set = "bottom"
component = "x"
[[bc.displacement]]
set = "bottom"
component = "y"
[[bc.displacement]]
set = "top"
component = "x"
value = 0.3
[solver]
steps = {steps}
[output]
figures = false
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(port: int, method: str, path: str, body: bytes | None = None, kind=None):
    """(status, body bytes, seconds) of one request to the service."""
    headers = {"Content-Type": kind} if kind else {}
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", body, headers, method=method)
    t = time.perf_counter()
    with urllib.request.urlopen(req, timeout=120) as answer:
        data = answer.read()
        return answer.status, data, time.perf_counter() - t


def start_api(store: Path, log) -> tuple[int, subprocess.Popen]:
    port = free_port()
    argv = [sys.executable, "-m", "services.cli", "api", "--store", str(store)]
    argv += ["--listen", f"tcp/127.0.0.1:{free_port()}", "--port", str(port)]
    argv += ["--namespace", f"bench-dash-{os.getpid()}", "--log-level", "WARNING"]
    env = {k: v for k, v in os.environ.items() if k != "FE2DEM_API_TOKEN"}
    proc = subprocess.Popen(argv, cwd=C.ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 120
    while True:
        if proc.poll() is not None:
            log.flush()
            raise SystemExit(
                f"fe2dem api exited ({proc.returncode}):\n{Path(log.name).read_text()}"
            )
        try:
            if request(port, "GET", "/health")[0] == 200:
                return port, proc
        except OSError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            raise SystemExit("fe2dem api did not come up within 120 s")
        time.sleep(0.2)


def run_job(port: int, text: str) -> tuple[str, float]:
    status, body, _ = request(port, "POST", "/jobs/toml", text.encode(), "application/toml")
    job_id = json.loads(body)["id"]
    t = time.perf_counter()
    while (job := json.loads(request(port, "GET", f"/jobs/{job_id}")[1]))["state"] in (
        "queued",
        "running",
    ):
        time.sleep(0.5)
    if job["state"] != "done":
        raise SystemExit(f"the job ended {job['state']}: {job['message']}")
    return job_id, time.perf_counter() - t


def field_sizes(port: int, job_id: str, n_steps: int) -> dict:
    sizes, times = [], []
    for k in range(n_steps):
        _, body, seconds = request(port, "GET", f"/jobs/{job_id}/fields/{k}")
        sizes.append(len(body))
        times.append(seconds)
    return {
        "bytes_median": statistics.median(sizes),
        "bytes_max": max(sizes),
        "server_ms_median": round(1e3 * statistics.median(times), 1),
        "server_ms_max": round(1e3 * max(times), 1),
    }


OBSERVE = """
window.benchLong = [];
new PerformanceObserver((list) => {
  for (const e of list.getEntries()) window.benchLong.push(e.duration);
}).observe({ entryTypes: ["longtask"] });
"""
SLIDE = """
const s = document.getElementById('step-slider');
s.value = arguments[0];
s.dispatchEvent(new Event('input'));
"""
DRAG = """
const s = document.getElementById('step-slider');
for (let k = 0; k <= arguments[0]; k++) {
  s.value = k;
  s.dispatchEvent(new Event('input'));
}
"""
FIELD_REQUESTS = """
return performance.getEntriesByType('resource')
  .filter((e) => /\\/fields\\/\\d+$/.test(e.name)).length;
"""


def wait_for(driver, condition, what, timeout=120.0):
    deadline = time.monotonic() + timeout
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise SystemExit(f"{what}: not within {timeout} s")
        time.sleep(0.005)
    return value


def map_data(driver, name):
    return driver.execute_script(f"return document.getElementById('map').dataset.{name}")


def slide_and_wait(driver, step: int) -> float:
    """The page's own time from the input event to the map of ``step`` drawn (ms)."""
    draws = int(map_data(driver, "draws"))
    driver.execute_script(SLIDE, step)
    wait_for(
        driver,
        lambda: map_data(driver, "step") == str(step) and int(map_data(driver, "draws")) > draws,
        f"step {step} drawn",
    )
    return float(map_data(driver, "drawnMs"))


HEAP = """
const v = window.fe2demDashboard.state.views;
const m = performance.memory || {};
return [v.cache.size, v.cacheValues, window.fe2demDashboard.limits.cacheValues,
        m.usedJSHeapSize || null];
"""


def js_heap(driver) -> dict:
    """The page's JS heap once the scrubbed steps are cached (garbage collected first:
    what the page holds, not what it has yet to free), and its step cache."""
    driver.execute_cdp_cmd("HeapProfiler.collectGarbage", {})
    usage = driver.execute_cdp_cmd("Runtime.getHeapUsage", {})
    steps, values, bound, used = driver.execute_script(HEAP)
    return {
        "used_mb": round(usage["usedSize"] / 2**20, 1),
        "total_mb": round(usage["totalSize"] / 2**20, 1),
        "performance_memory_used_mb": None if used is None else round(used / 2**20, 1),
        "cached_steps": steps,
        "cached_values": values,
        "cache_bound_values": bound,
    }


def in_browser(
    port: int, job_id: str, n_steps: int, scrub: int, profile: Path, screenshot: Path | None
) -> dict:
    driver = start_browser(*ensure_chromium(), profile)
    try:
        driver.get(f"http://127.0.0.1:{port}/")
        wait_for(
            driver,
            lambda: driver.execute_script(
                f"return !!document.querySelector(\"#jobs tr[data-id='{job_id}']\")"
            ),
            "the job in the list",
        )
        driver.execute_script(OBSERVE)
        driver.execute_script(f"document.querySelector(\"#jobs tr[data-id='{job_id}']\").click()")
        wait_for(driver, lambda: map_data(driver, "firstMs"), "the first draw")
        first = float(map_data(driver, "firstMs"))
        driver.execute_script("document.getElementById('map-section').scrollIntoView()")
        # a drag first: every step from 0 to the one before the last (none fetched yet)
        # in one script, faster than any hand; then the steps fetched, once all is quiet
        driver.execute_script("window.benchLong.length = 0")
        last = n_steps - 2
        before = driver.execute_script(FIELD_REQUESTS)  # the first draw's
        t = time.perf_counter()
        driver.execute_script(DRAG, last)
        wait_for(driver, lambda: map_data(driver, "step") == str(last), "the drag's last step")
        drag_s = time.perf_counter() - t
        time.sleep(1.0)
        requests = driver.execute_script(FIELD_REQUESTS) - before
        long_drag = driver.execute_script("return window.benchLong.slice()")
        # steps not fetched yet, spread over the run, one by one; then ten of them again
        driver.execute_script("window.benchLong.length = 0")
        wanted = sorted({1 + round(i * (n_steps - 4) / max(1, scrub - 1)) for i in range(scrub)})
        fresh = [slide_and_wait(driver, k) for k in wanted]
        cached = [slide_and_wait(driver, k) for k in wanted[:10]]
        long_scrub = driver.execute_script("return window.benchLong.slice()")
        heap = js_heap(driver)
        if screenshot is not None:  # the map of the last step, as the docs show it
            slide_and_wait(driver, n_steps - 1)
            picture = driver.find_element("id", "map-section").screenshot_as_png
            (screenshot / "dashboard_fields_512.png").write_bytes(picture)
        console = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    finally:
        driver.quit()

    def stats(ms):
        return {"median_ms": round(statistics.median(ms), 1), "max_ms": round(max(ms), 1)}

    def longs(ds):
        return {
            "count": len(ds),
            "max_ms": round(max(ds, default=0), 1),
            "total_ms": round(sum(ds), 1),
        }

    return {
        "first_draw_ms": round(first, 1),
        "slider_fresh_step": {"steps": len(fresh), **stats(fresh)},
        "slider_cached_step": {"steps": len(cached), **stats(cached)},
        "drag_all_steps": {
            "input_events": n_steps - 1,
            "seconds_to_last_drawn": round(drag_s, 2),
            "fields_requests": requests,
        },
        "long_tasks_scrubbing": longs(long_scrub),
        "long_tasks_drag": longs(long_drag),
        "js_heap_after_scrubbing": heap,
        "console_errors": len(console),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 × 8 elements, 10 steps")
    parser.add_argument("--scrub", type=int, default=30, help="steps scrubbed to")
    parser.add_argument(
        "--screenshot",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the map of the last step as DIR/dashboard_fields_512.png",
    )
    args = parser.parse_args(argv)
    nx, ny, steps = (4, 8, 10) if args.quick else (16, 32, 100)
    with tempfile.TemporaryDirectory(prefix="bench-dashboard-") as tmp:
        tmp = Path(tmp)
        with open(tmp / "api.log", "w") as log:
            port, proc = start_api(tmp / "store", log)
            try:
                job_id, job_s = run_job(port, job_toml(nx, ny, steps))
                n_steps = steps + 1  # step 0 is the unloaded state
                sizes = field_sizes(port, job_id, n_steps)
                page = in_browser(
                    port,
                    job_id,
                    n_steps,
                    min(args.scrub, n_steps - 1),
                    tmp / "p",
                    args.screenshot,
                )
            finally:
                proc.terminate()
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()
    result = {
        "benchmark": "dashboard field map",
        "job": {
            "elements": nx * ny,
            "gauss_points": 4 * nx * ny,
            "field_steps": n_steps,
            "job_wall_s": round(job_s, 1),
        },
        "fields_step_response": sizes,
        "page": page,
        "machine": C.machine(),
    }
    C.emit(result)
    if not args.quick:
        OUT.write_text(json.dumps(C._clean(result), indent=1) + "\n")


if __name__ == "__main__":
    main()
