"""Beyond loopback (issue 13): the router, the macro server and two workers each in its own
network namespace — five "hosts" on one bridge, 10.213.0.0/24 — sharing the store folder
as NFS would (``ip netns exec`` remounts /sys only: the filesystem stays the same).

The router listens on its namespace's address, so it authenticates (``--users-file``; every
process has FE2DEM_ZENOH_USER / FE2DEM_ZENOH_PASSWORD): the documented multi-host set-up.
Two workers in a fifth namespace, one without credentials and one with a guessed password,
reach the router's port but get no batch. A job run over this network equals the in-process
run bit for bit; so does the same job with one worker's link cut mid-step for longer than the
zenoh lease (and, where the kernel has netem, delay and loss on the other worker's link). The
time lost is reported.

Needs root (network namespaces); skipped with the reason where they cannot be created.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
import uuid
import warnings
from pathlib import Path

import pytest

from macro_server.job import run_job
from macro_server.job.schema import parse_job
from micro_worker.service.transport import DEFAULT_LEASE_MS, PASSWORD_ENV, USER_ENV

from helpers import job_toml

SUBNET = "10.213.0"
ADDRESSES = {"router": 1, "server": 2, "w0": 3, "w1": 4, "rogue": 5}
PORT = 7447
CREDENTIALS = ("fe2dem-mh", "veth-" + uuid.uuid4().hex[:12])
LEASE_S = DEFAULT_LEASE_MS / 1000
CUT_S = LEASE_S + 1.5  # the cut link stays down at least this long, and until the lease expired
HOLD_MAX_S = 30.0  # ... but comes back after this long even if the lease never expired
NETEM = "delay 20ms 5ms loss 2%"
JOB_STEPS = 8
RUN_TIMEOUT_S = 90


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def _netns_unavailable() -> str | None:
    """Why network namespaces cannot be made here, or None (probed by making one)."""
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "network namespaces need root (ip netns add)"
    probe = f"fe2dem-probe-{os.getpid()}"
    try:
        made = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        return f"cannot run ip netns ({exc})"
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


def _die_with_parent():
    """In a child before exec: SIGKILL it when the test process dies (PR_SET_PDEATHSIG)."""
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)


class NetLab:
    """A router namespace holding a bridge, and one namespace per other host on a veth pair
    whose switch end (``link(role)``) is on that bridge. Names carry the test process's pid
    and a counter, so a leftover of a killed run never clashes with the next one; ``close``
    kills every process started and deletes every namespace (their links go with them), and
    a process started here is killed by the kernel if the test process dies first."""

    _count = 0

    def __init__(self):
        NetLab._count += 1
        self.tag = f"{os.getpid()}x{NetLab._count}"
        self.namespaces: list[str] = []
        self.procs: list[subprocess.Popen] = []

    def ns(self, role):
        return f"fe2dem-mh-{self.tag}-{role}"

    def link(self, role):
        """The switch end of a host's link, in the router's namespace (at most 15 characters)."""
        return f"fm{self.tag}{role[:2]}"

    @staticmethod
    def address(role):
        return f"{SUBNET}.{ADDRESSES[role]}"

    def _add_ns(self, role):
        name = self.ns(role)
        _ip("netns", "del", name, check=False)
        _ip("netns", "add", name)
        self.namespaces.append(name)
        _ip("-n", name, "link", "set", "lo", "up")
        return name

    def build(self, roles):
        router = self._add_ns("router")
        _ip("-n", router, "link", "add", "br0", "type", "bridge")
        _ip("-n", router, "addr", "add", f"{self.address('router')}/24", "dev", "br0")
        _ip("-n", router, "link", "set", "br0", "up")
        for role in roles:
            host = self._add_ns(role)
            veth = self.link(role)
            _ip("-n", router, "link", "add", veth, "type", "veth", "peer", "name", "eth0",
                "netns", host)  # fmt: skip
            _ip("-n", router, "link", "set", veth, "master", "br0", "up")
            _ip("-n", host, "addr", "add", f"{self.address(role)}/24", "dev", "eth0")
            _ip("-n", host, "link", "set", "eth0", "up")

    def set_link(self, role, up: bool):
        _ip("-n", self.ns("router"), "link", "set", self.link(role), "up" if up else "down")

    def netem(self, role, spec) -> str | None:
        """Add ``tc netem`` to both ends of a host's link; None when done, else the reason."""
        for ns, dev in ((self.ns("router"), self.link(role)), (self.ns(role), "eth0")):
            done = subprocess.run(
                ["tc", "-n", ns, "qdisc", "add", "dev", dev, "root", "netem", *spec.split()],
                capture_output=True,
                text=True,
            )
            if done.returncode != 0:
                return f"tc qdisc add … netem: {done.stderr.strip() or done.returncode}"
        return None

    def popen(self, role, args, env, **kw):
        # ip netns exec execs the command: the death signal set here reaches it
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns(role), *args],
            env=env,
            text=True,
            preexec_fn=_die_with_parent,
            **kw,
        )
        self.procs.append(proc)
        return proc

    def close(self):
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs:
            try:
                proc.communicate(timeout=10)
            except (subprocess.TimeoutExpired, ValueError):
                pass
        for name in reversed(self.namespaces):
            _ip("netns", "del", name, check=False)
        self.namespaces.clear()

    def leftovers(self):
        """This lab's namespaces still listed, and its processes still running."""
        listed = _ip("netns", "list").stdout
        names = [n for n in re.findall(r"^(\S+)", listed, re.M) if n.startswith(self.ns(""))]
        return names, [p.pid for p in self.procs if p.poll() is None]


# ------------------------------------------------------------------ the processes
_PROBE = """
import json, sys, time
from micro_worker.service.keys import Keys
from micro_worker.service.transport import ZenohSettings, open_session
endpoint, ns, want, wait = sys.argv[1], sys.argv[2], set(sys.argv[3].split(",")), float(sys.argv[4])
keys = Keys(ns)
with open_session(ZenohSettings(mode="client", connect=(endpoint,))) as s:
    deadline = time.monotonic() + wait
    while True:
        seen = {keys.worker_of(str(r.ok.key_expr))
                for r in s.liveliness().get(keys.workers_alive, timeout=1.0) if r.ok}
        if want <= seen or time.monotonic() > deadline:
            break
        time.sleep(0.1)
print(json.dumps(sorted(seen)))
"""

_WATCH = """
import json, sys, time
from micro_worker.service.keys import Keys
from micro_worker.service.transport import ZenohSettings, open_session
keys = Keys(sys.argv[2])
with open_session(ZenohSettings(mode="client", connect=(sys.argv[1],))) as s:
    def seen(sample):
        event = [time.time(), keys.worker_of(str(sample.key_expr)), str(sample.kind)]
        print(json.dumps(event), flush=True)
    sub = s.liveliness().declare_subscriber(keys.workers_alive, seen, history=True)
    print("watching", flush=True)
    sys.stdin.read()
    sub.undeclare()
"""

_PORT_OPEN = """
import socket, sys
socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=3).close()
print("open")
"""

_PROGRESS = re.compile(r"(\w+) step (\d+) it (\d+) res \S+ gp (\d+)/(\d+)")


class _Output:
    """What a process writes on one pipe, collected by a thread (tqdm's \\r-separated
    updates included); ``progress``: the last (phase, step, iteration, points done, total)."""

    def __init__(self, pipe):
        self.text, self.progress = "", None
        self._thread = threading.Thread(target=self._read, args=(pipe,), daemon=True)
        self._thread.start()

    def _read(self, pipe):
        for chunk in iter(lambda: os.read(pipe.fileno(), 4096), b""):
            self.text += chunk.decode(errors="replace")
            found = _PROGRESS.findall(self.text[-400:])
            if found:
                phase, step, it, done, total = found[-1]
                self.progress = (phase, int(step), int(it), int(done), int(total))

    def join(self, timeout=5):
        self._thread.join(timeout)
        return self.text


_TMPDIR: list[Path] = []  # the module's temporary folder, once the fixture has made it


def _env(credentials=CREDENTIALS):
    """The environment of a process: the deployment's credentials, others, or none; its
    temporary files (the router's zenoh dictionary, which transport.py leaves behind) go to
    the test's temporary folder."""
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    if _TMPDIR:
        env["TMPDIR"] = str(_TMPDIR[0])
    env.pop(USER_ENV, None)
    env.pop(PASSWORD_ENV, None)
    if credentials is not None:
        env[USER_ENV], env[PASSWORD_ENV] = credentials
    return env


# worker id: (host, the credentials in its environment); "rogue" and "guess" share a host
WORKERS = {
    "w0": ("w0", CREDENTIALS),
    "w1": ("w1", CREDENTIALS),
    "rogue": ("rogue", None),
    "guess": ("rogue", (CREDENTIALS[0], "guessed-password")),
}


def _numbers(result):
    gauss = result["gauss"]
    return (
        [s["reactions"] for s in result["steps"]],
        [s["load"] for s in result["steps"]],
        gauss["F"],
        gauss["P"],
        gauss["sigma"],
    )


class Deployment:
    """The lab with its router, the workers of :data:`WORKERS` and a watcher of their tokens
    (on the server's host) running."""

    def __init__(self, lab, root, keys_ns):
        self.lab, self.root, self.ns = lab, root, keys_ns
        self.endpoint = f"tcp/{lab.address('router')}:{PORT}"
        self.outputs: dict[str, _Output] = {}
        self.workers: dict[str, subprocess.Popen] = {}

    def start(self, users_file):
        router = self.lab.popen(
            "router",
            [sys.executable, "-m", "services.cli", "router", "--listen", self.endpoint,
             "--users-file", str(users_file), "--log-level", "WARNING"],
            _env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        first = router.stdout.readline()
        if "router listening" not in first:
            raise RuntimeError(f"fe2dem router did not start: {first}{router.communicate()[0]}")
        self.outputs["router"] = _Output(router.stdout)
        for wid, (host, credentials) in WORKERS.items():
            self.workers[wid] = self.lab.popen(
                host,
                [sys.executable, "-m", "services.cli", "worker", "--connect", self.endpoint,
                 "--store", str(self.root), "--namespace", self.ns, "--id", wid,
                 "--parent-pid", str(os.getpid()), "--log-level", "INFO"],
                _env(credentials), stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
            )  # fmt: skip
            self.outputs[wid] = _Output(self.workers[wid].stdout)
        # the server's host watches the workers' tokens for the whole module
        self.watcher = self.lab.popen(
            "server",
            [sys.executable, "-c", _WATCH, self.endpoint, self.ns],
            _env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        first = self.watcher.stdout.readline()
        assert first.startswith("watching"), first + self.watcher.communicate()[0]
        self.outputs["watch"] = _Output(self.watcher.stdout)

    def tokens(self, since=0.0):
        """(time, worker, "put" | "delete") of the workers' liveliness tokens, as the server's
        host saw them (time.time())."""
        events = []
        text = self.outputs["watch"].text
        for line in text[: text.rfind("\n") + 1].splitlines():  # whole lines: read while written
            at, wid, kind = json.loads(line)
            if at >= since:
                events.append((at, wid, "put" if "PUT" in kind.upper() else "delete"))
        return events

    def python(self, role, code, *args, timeout=60):
        """``python -c code args`` in a host's namespace, with the credentials."""
        done = subprocess.run(
            ["ip", "netns", "exec", self.lab.ns(role), sys.executable, "-c", code, *args],
            env=_env(),
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        assert done.returncode == 0, done.stdout + done.stderr
        return done.stdout.strip()

    def alive(self, want=("w0", "w1"), wait=60.0):
        """The workers the router knows (seen from the server's host), waiting for ``want``."""
        seen = self.python("server", _PROBE, self.endpoint, self.ns, ",".join(want), str(wait))
        return set(json.loads(seen.splitlines()[-1]))

    def run(self, job_file, name, during=None):
        """``fe2dem run`` on the server's host; ``during(output, proc)`` is called every 20 ms
        while it runs. (result, wall time in s, output)."""
        out = self.root / "jobs" / name
        start = time.monotonic()
        proc = self.lab.popen(
            "server",
            [sys.executable, "-m", "services.cli", "run", str(job_file), "--connect",
             self.endpoint, "--store", str(self.root), "--out", str(out), "--namespace",
             self.ns],
            _env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        output = _Output(proc.stdout)
        deadline = start + RUN_TIMEOUT_S
        while proc.poll() is None and time.monotonic() < deadline:
            if during is not None:
                during(output, proc)
            time.sleep(0.02)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
            pytest.fail(f"fe2dem run {name} did not end in {RUN_TIMEOUT_S} s: {output.join()}")
        wall = time.monotonic() - start
        text = output.join()
        assert proc.returncode == 0, text
        return json.loads((out / "result.json").read_text()), wall, text

    def stop_worker(self, wid):
        """SIGTERM a worker; what it printed (it ends with the batches it served)."""
        proc = self.workers[wid]
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        return self.outputs[wid].join()


def _served(text):
    found = re.findall(r"worker served (\d+) batches", text)
    return int(found[-1]) if found else None


def _committed_writers(root, name):
    """The workers whose trial files a job's committed steps hold, per step."""
    committed = Path(root) / "jobs" / name / "rve" / "committed"
    writers = {}
    for manifest in sorted(committed.glob("step_*/manifest.json")):
        files = json.loads(manifest.read_text())
        writers[int(manifest.parent.name.split("_")[1])] = {
            m.group(1) for m in re.finditer(r"-([A-Za-z0-9_.-]+?)\.h5", json.dumps(files))
        }
    return writers


# ------------------------------------------------------------------ fixtures
def _require_netns():
    reason = _netns_unavailable()
    if reason:
        pytest.skip(f"no network namespaces here: {reason}")


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    """Five namespaces on a bridge: router (10.213.0.1, authenticated), server, w0, w1 and
    rogue (workers without the credentials); w0 and w1 known to the router before the first
    run."""
    _require_netns()
    base = tmp_path_factory.mktemp("multihost")
    root = base / "store"
    (root / "jobs").mkdir(parents=True)
    users = base / "users.txt"
    users.write_text(f"# the deployment's sessions\n{CREDENTIALS[0]}:{CREDENTIALS[1]}\n")
    users.chmod(0o600)
    (base / "tmp").mkdir()
    _TMPDIR[:] = [base / "tmp"]
    lab = NetLab()
    try:
        lab.build(["server", "w0", "w1", "rogue"])
        d = Deployment(lab, root, f"mh{uuid.uuid4().hex[:10]}")
        d.base = base
        d.job_file = base / "job.toml"
        d.job_file.write_text(job_toml(steps=JOB_STEPS, name="multihost"))
        d.start(users)
        alive = d.alive()
        assert alive == {"w0", "w1"}, f"workers seen by the router: {alive}"
        yield d
    finally:
        lab.close()
        _TMPDIR.clear()


@pytest.fixture(scope="module")
def reference(deployment):
    """The in-process run of the job (the numbers every run over the network must give)."""
    job = parse_job(tomllib.loads(deployment.job_file.read_text()))
    result = run_job(job, deployment.base / "local", workers=0)
    assert result["status"] == "done", result["message"]
    return result


@pytest.fixture(scope="module")
def undisturbed(deployment, reference):
    """The job over the network, nothing disturbed, after a one-step job has warmed the
    workers (numba's cache loaded): (result, wall time in s)."""
    warmup = deployment.base / "warmup.toml"
    warmup.write_text(job_toml(steps=1, name="warmup"))
    deployment.run(warmup, "warmup")
    result, wall, _ = deployment.run(deployment.job_file, "undisturbed")
    return result, wall


# ------------------------------------------------------------------ the tests
def test_a_failing_test_leaves_no_namespace_link_or_process_behind():
    """What the module's fixture relies on: a lab torn down after a failure mid-way (a
    process running in a namespace, a link down) leaves nothing; its names are this run's."""
    _require_netns()
    lab = NetLab()
    assert str(os.getpid()) in lab.ns("w0") and len(lab.link("rogue")) <= 15
    with pytest.raises(RuntimeError, match="mid-way"):
        try:
            lab.build(["w0"])
            lab.popen("w0", [sys.executable, "-c", "import time; time.sleep(60)"], _env())
            lab.set_link("w0", up=False)
            assert set(lab.leftovers()[0]) == {lab.ns("router"), lab.ns("w0")}
            raise RuntimeError("the test failed mid-way")
        finally:
            lab.close()
    assert lab.leftovers() == ([], [])


def test_without_root_the_reason_to_skip_is_given(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert "need root" in _netns_unavailable()


@pytest.mark.zenoh
@pytest.mark.slow
def test_an_authenticated_router_beyond_loopback_serves_a_job_equal_to_the_in_process_run(
    deployment, reference, undisturbed, record_property, capsys
):
    """Router on 10.213.0.1 with --users-file, server and workers on their own hosts with the
    credentials in their environment: the in-process numbers, bit for bit. Two workers on a
    fifth host, one without credentials and one with the user and a guessed password, reach
    the router's port but never join: no token, no batch."""
    result, wall = undisturbed
    record_property("undisturbed_wall_s", round(wall, 2))
    with capsys.disabled():  # in the output of every run, not only with -s
        print(f"\nundisturbed run over five namespaces: {wall:.2f} s")
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    # both workers served the job, the rogue nothing — though it reaches the router's port
    writers = _committed_writers(deployment.root, "undisturbed")
    assert set().union(*writers.values()) == {"w0", "w1"}, writers
    assert deployment.python("rogue", _PORT_OPEN, deployment.lab.address("router"), str(PORT))
    assert deployment.alive(wait=1.0) == {"w0", "w1"}
    assert {wid for _, wid, _ in deployment.tokens()} == {"w0", "w1"}
    for wid in ("rogue", "guess"):
        assert f"worker {wid} ready" in deployment.outputs[wid].text  # it ran all along
        out = deployment.stop_worker(wid)
        assert _served(out) == 0, out


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_worker_link_cut_mid_step_longer_than_the_lease_changes_nothing(
    deployment, reference, undisturbed, record_property, capsys
):
    """w0's link goes down (the switch end, in the router's namespace) in the middle of a
    step's iteration, while the run is running, and stays down until its lease has expired —
    the router withdrew w0's token, as the server's host sees it — and at least the lease +
    1.5 s; then it comes back, while the run still runs or, when the run ended first, after
    it. Where the kernel has netem, w1's link also delays and drops packets. The run must
    have lived through the lease's expiry (w0 had batches out, or trial states to persist,
    which only the expiry gives back), and its result is the in-process one, bit for bit; w0
    rejoins by itself, and the time lost against the undisturbed run is reported.

    The link's return waits on the lease's expiry it observes, never on the run lasting a
    given time: a run that ends while the link is down (a cut in a late step) is not a
    failure, a run that ends before the lease expired is (nothing was tested)."""
    lab = deployment.lab
    netem_missing = lab.netem("w1", NETEM)
    record_property("netem", f"unavailable: {netem_missing}" if netem_missing else NETEM)
    if netem_missing:
        warnings.warn(
            f"netem unavailable, w1's link neither delayed nor lossy ({netem_missing})",
            stacklevel=1,
        )
    events = {}

    def lease_expired():
        """w0's token withdrawn since the cut (the watcher's events, on the server's host)."""
        return any(w == "w0" and k == "delete" for _, w, k in deployment.tokens(events["down"]))

    def link_up(running):
        lab.set_link("w0", up=True)
        events["up"], events["running_at_up"] = time.time(), running

    def during(output, proc):
        if "down" not in events:
            p = output.progress
            # mid-step: an iteration of a load step after the first with some of its points back
            if p and p[0] == "solving" and p[1] >= 1 and 0 < p[3] < p[4]:
                lab.set_link("w0", up=False)
                events["down"], events["at"] = time.time(), p
                events["running_at_down"] = proc.poll() is None
        elif "up" not in events:
            held = time.time() - events["down"]
            if (held >= CUT_S and lease_expired()) or held >= HOLD_MAX_S:
                link_up(running=proc.poll() is None)

    try:
        result, wall, text = deployment.run(deployment.job_file, "disturbed", during)
        end = time.time()
        if "down" in events and "up" not in events:  # the run ended while the link was down
            while time.time() - events["down"] < CUT_S or (
                not lease_expired() and time.time() - events["down"] < HOLD_MAX_S
            ):
                time.sleep(0.05)
            link_up(running=False)
    finally:
        lab.set_link("w0", up=True)
    assert "down" in events, f"the run never reached a load step's iteration: {text}"
    assert events["running_at_down"], f"the run had ended when w0's link went down: {text}"
    assert events["up"] - events["down"] >= CUT_S
    assert result["status"] == "done", result["message"]
    assert _numbers(result) == _numbers(reference)
    # w0's lease expired while its link was down and the run was running: its token went
    # (the router's lease), after the cut, before the link came back and before the run ended
    w0 = [(at, kind) for at, wid, kind in deployment.tokens(events["down"]) if wid == "w0"]
    gone = next((at for at, kind in w0 if kind == "delete"), None)
    assert gone is not None, f"w0's token never went in {HOLD_MAX_S} s of the link down: {w0}"
    assert gone < events["up"], f"w0's token went only after its link came back: {w0}, {events}"
    assert gone < end, (
        f"w0's lease expired {gone - end:.2f} s after the run ended: the run never depended "
        f"on it (cut at {events['at']}), nothing was tested: {w0}, {events}"
    )
    # w0 came back by itself: its token came back after the link did
    assert deployment.alive(wait=30.0) == {"w0", "w1"}
    w0 = [(at, kind) for at, wid, kind in deployment.tokens(events["down"]) if wid == "w0"]
    back = next((at for at, kind in w0 if kind == "put" and at > gone), None)
    assert back is not None, f"w0's token never came back: {w0}"
    writers = _committed_writers(deployment.root, "disturbed")
    base_wall = undisturbed[1]
    # where the time went: each load step's wall time against the undisturbed run's
    excess = [d["wall_s"] - u["wall_s"] for d, u in zip(result["steps"], undisturbed[0]["steps"])]
    cut_step = events["at"][1] + 1  # progress counts the converged steps
    numbers = {
        "undisturbed_wall_s": base_wall,
        "disturbed_wall_s": wall,
        "time_lost_s": wall - base_wall,
        "cut_step": cut_step,
        "cut_step_lost_s": excess[cut_step],
        "lost_from_the_cut_on_s": sum(excess[cut_step:]),
        "w0_token_gone_after_cut_s": gone - events["down"],
        "w0_link_down_s": events["up"] - events["down"],
        "w0_link_up_while_running": events["running_at_up"],
        "w0_token_back_after_link_up_s": back - events["up"],
        "w0_back_before_run_ended_s": end - back,
    }
    for key, value in numbers.items():
        record_property(key, round(value, 2) if isinstance(value, float) else value)
    record_property("cut_at", "phase {}, step {}, iteration {}, points {}/{}".format(*events["at"]))
    record_property("writers_per_step", json.dumps({k: sorted(v) for k, v in writers.items()}))
    with capsys.disabled():
        print(
            "\nw0's link down {:.1f} s ({}) from phase {}, step {}, iteration {}, points "
            "{}/{}; netem on w1: {}".format(
                events["up"] - events["down"],
                "back while the run ran" if events["running_at_up"] else "back after the run",
                *events["at"],
                netem_missing or NETEM,
            )
        )
        print(
            f"undisturbed {base_wall:.2f} s, disturbed {wall:.2f} s: "
            f"{wall - base_wall:+.2f} s lost ({excess[cut_step]:+.2f} s in step {cut_step}, "
            f"the cut's, {sum(excess[cut_step:]):+.2f} s from it on); "
            f"w0's token gone {gone - events['down']:.2f} s after the cut, back "
            f"{back - events['up']:.2f} s after the link ({end - back:.2f} s before the run "
            f"ended); committed trial files per step by {writers}"
        )
