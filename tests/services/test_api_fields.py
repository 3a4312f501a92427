"""The dashboard's views of a job (``GET /jobs/{id}/mesh``, ``/fields``, ``/fields/{step}``,
``/gauss/{point}``, ``/rve/{point}``, ``/messages``; services/api/fields.py).

Over HTTP on ``fe2dem api``'s application (``LocalApi``, with a token) and a neo-Hookean job
whose first step is too large for its few Newton iterations (cut back, attempts rejected):
the fields equal result.json's at the last step and are what they say they are against
independent computations (the Hencky deviatoric strain of the step's ΔF = F_k F_{k−1}⁻¹
in closed form, element means, p = −tr σ / 2); the Gauss point's path ends on result.json's
stress; the rejected attempts are on the step records, in /messages and in the progress
message; bad parameters are 422 naming the parameter and its range; the token guards the
new routes; an altered field file is an error naming it, and the service goes on.

The RVE snapshot (``JobFiles.rve`` on job folders of ``run_job``, in-process: the
checkpoint's states; on ``fe2dem api --workers 1``: the RVE store's): its F is the field
file's F of that point and step (which pins the store-step mapping), its particles those of
the packing, every contact's segment |d| = a_i + a_j − δ and fn = k_n δ ≥ 0 from the state
independently, the frame particles of a P job listed.
"""

import functools
import json
import os
import signal
import subprocess
import sys
import time
import tomllib

import h5py
import numpy as np
import pytest
from test_api import REPO, Client, _healthy, _ns, _stop
from test_api_hardening import LocalApi

from macro_server.job import run_job
from macro_server.job.schema import parse_job
from micro_worker.service.store import RVEStore
from services.api.fields import JobFiles, NotFound

from helpers import job_toml

TOKEN = "fields-t0ken"


def _cut_back_job(name="cut"):
    """Neo-Hooke shear of 2 × 2 elements in one nominal step with 3 Newton iterations at
    most: the first attempts are rejected and the step cut back (8 steps, 9 rejected)."""
    return {
        "name": name,
        "mesh": {"nx": 2, "ny": 2},
        "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
        "bc": {
            "displacement": [
                {"set": "bottom", "component": "x"},
                {"set": "bottom", "component": "y"},
                {"set": "top", "component": "x", "value": 0.6},
            ]
        },
        "solver": {"steps": 1, "max_iter": 3},
        "output": {"figures": False},
    }


def _deviatoric_hencky(F):
    """ε_d = √2 |dev ½ ln C| in closed form: ½ |ln c₁ − ln c₂| of C = FᵀF's eigenvalues."""
    C = np.einsum("nki,nkj->nij", F, F)
    tr, det = np.trace(C, axis1=1, axis2=2), np.linalg.det(C)
    root = np.sqrt(np.maximum(0.25 * tr**2 - det, 0.0))
    c1, c2 = 0.5 * tr + root, 0.5 * tr - root
    return 0.5 * np.abs(np.log(c1) - np.log(c2))


def _field_F(folder, step):
    with h5py.File(folder / "fields" / f"step_{step:05d}.h5", "r") as fh:
        return np.array(fh["gauss"]["F"])


def test_fields_gauss_path_and_messages_of_a_cut_back_job(tmp_path):
    with LocalApi(tmp_path / "store", token=TOKEN) as api:
        client = api.client
        job_id = client.json("POST", "/jobs", _cut_back_job(), expect=201)["id"]
        events = client.events(f"/jobs/{job_id}/events")  # the SSE progress carries the message
        said = [e["progress"]["message"] for _, e in events if e["progress"]["message"]]
        assert said and all(m.startswith("step ") for m in said), said
        status = client.wait(job_id)
        assert status["state"] == "done", status
        result = client.json("GET", f"/jobs/{job_id}/result")["result"]
        steps = result["steps"]
        n = len(steps)
        last = n - 1
        folder = tmp_path / "store" / "jobs" / job_id
        # rejected attempts: on the records that followed them, and the progress' message
        rejected = [r for s in steps for r in s.get("rejected", [])]
        assert len(rejected) >= 2 and "rejected" not in steps[0] and "rejected" not in steps[-1]
        assert all(s["attempts"] == 1 + len(s.get("rejected", [])) for s in steps)
        first = steps[1]["rejected"][0]
        assert (first["lam_from"], first["lam_to"]) == (0.0, 1.0) and first["iterations"] == 3
        assert "not converged" in first["message"]
        assert status["progress"]["message"].startswith(f"step {last} accepted at λ 1")

        mesh = client.json("GET", f"/jobs/{job_id}/mesh")
        assert mesh["kind"] == "quad4" and mesh["gauss_per_element"] == 4
        assert len(mesh["nodes"]) == 9 and len(mesh["elements"]) == 4
        np.testing.assert_allclose(
            mesh["gauss"], np.column_stack([result["gauss"]["x"], result["gauss"]["y"]])
        )

        index = client.json("GET", f"/jobs/{job_id}/fields")
        assert [s["step"] for s in index["steps"]] == list(range(n))
        assert [s["load"] for s in index["steps"]] == [s["load"] for s in steps]
        assert [s["rejected"] for s in index["steps"]] == [
            len(s.get("rejected", [])) for s in steps
        ]
        names = [f["name"] for f in index["fields"]]
        assert names == [
            "dev_strain",
            "dev_strain_increment",
            "vol_strain",
            "pressure",
            "q",
            "sigma_xx",
            "sigma_yy",
            "sigma_xy",
        ]  # fmt: skip  (no RVE fields for neo-Hooke)

        view = client.json("GET", f"/jobs/{job_id}/fields/{last}")
        assert view["step"] == last and view["load"] == 1.0
        g = view["gauss"]
        np.testing.assert_allclose(g["dev_strain"], result["gauss"]["dev_strain"], rtol=1e-12)
        np.testing.assert_allclose(g["vol_strain"], result["gauss"]["vol_strain"], rtol=1e-12)
        sigma = np.array(result["gauss"]["sigma"])
        np.testing.assert_allclose(g["pressure"], -0.5 * (sigma[:, 0, 0] + sigma[:, 1, 1]))
        np.testing.assert_allclose(g["sigma_xy"], sigma[:, 0, 1])
        for name, values in g.items():  # element values: the means of their 4 points
            np.testing.assert_allclose(
                view["element"][name], np.reshape(values, (-1, 4)).mean(1), err_msg=name
            )
        # the increment: of ΔF = F_k F_{k-1}⁻¹ (the files' F), of F_0 at step 0 (zero)
        F_k, F_prev = _field_F(folder, last), _field_F(folder, last - 1)
        np.testing.assert_allclose(F_k, result["gauss"]["F"], rtol=1e-12)
        dF = F_k @ np.linalg.inv(F_prev)
        expected = _deviatoric_hencky(dF)
        assert expected.min() > 1e-3  # a real increment, smaller than the total strain
        np.testing.assert_allclose(g["dev_strain_increment"], expected, rtol=1e-9, atol=1e-12)
        assert np.all(np.array(g["dev_strain_increment"]) < np.array(g["dev_strain"]))
        assert all(isinstance(v, float) for v in g["dev_strain"])
        zero = client.json("GET", f"/jobs/{job_id}/fields/0")
        assert zero["load"] == 0.0 and np.allclose(zero["gauss"]["dev_strain_increment"], 0.0)
        assert np.allclose(zero["u"], 0.0)

        path = client.json("GET", f"/jobs/{job_id}/gauss/5")
        assert path["element"] == 1 and path["steps"] == list(range(n))
        assert path["load"] == [s["load"] for s in steps]
        assert [path["sigma_xx"][-1], path["sigma_xy"][-1]] == [sigma[5, 0, 0], sigma[5, 0, 1]]
        assert path["dev_strain"][-1] == result["gauss"]["dev_strain"][5]
        assert "rve_iterations" not in path
        assert np.all(np.diff(path["dev_strain"]) > 0)  # monotonic shear

        messages = client.json("GET", f"/jobs/{job_id}/messages")["messages"]
        kinds = [m["kind"] for m in messages]
        assert kinds.count("accepted") == n and kinds.count("rejected") == len(rejected)
        assert messages[-1]["kind"] == "accepted" and messages[-1]["step"] == last
        shown = [m for m in messages if m["kind"] == "rejected"]
        assert shown[0]["step"] == 1 and "rejected at λ 0 → 1" in shown[0]["text"]
        assert first["message"] in shown[0]["text"]

        # bad parameters: 422 naming the parameter and the range; no RVEs: 404
        for url, words in (
            (f"/jobs/{job_id}/fields/{n}", f"step {n} is not a converged step"),
            (f"/jobs/{job_id}/fields/-1", f"its steps are 0..{last}"),
            (f"/jobs/{job_id}/gauss/16", "point 16 is not a Gauss point"),
            (f"/jobs/{job_id}/gauss/-3", "its points are 0..15"),
        ):
            status_code, _, body = client.request("GET", url)
            assert status_code == 422 and words in json.loads(body)["detail"], (url, body)
        status_code, _, body = client.request("GET", f"/jobs/{job_id}/gauss/x")
        assert status_code == 422 and "point" in json.dumps(json.loads(body))
        status_code, _, body = client.request("GET", f"/jobs/{job_id}/rve/0")
        assert status_code == 404
        assert json.loads(body)["detail"] == f"job {job_id} has no RVEs (material neo_hooke)"
        assert client.request("GET", "/jobs/nosuchjob/mesh")[0] == 404

        # the token guards every new route
        routes = ("mesh", "fields", "fields/0", "gauss/0", "rve/0", "messages")
        for k, route in enumerate(routes):  # each from its own address: no failed-token back-off
            anon = Client(api.port, source=f"127.0.3.{1 + k}")
            assert anon.request("GET", f"/jobs/{job_id}/{route}")[0] == 401, route

        # an altered field file: an error naming it; the service and the other steps go on
        target = folder / "fields" / "step_00003.h5"
        raw = bytearray(target.read_bytes())
        raw[-100] ^= 0xFF
        target.write_bytes(bytes(raw))
        for url in (f"/jobs/{job_id}/fields/3", f"/jobs/{job_id}/gauss/0"):
            status_code, _, body = client.request("GET", url)
            assert status_code == 409 and "step_00003.h5" in json.loads(body)["detail"], body
        assert client.json("GET", "/jobs")["jobs"][0]["id"] == job_id
        assert client.json("GET", f"/jobs/{job_id}/fields/2")["step"] == 2


def _rve_job(material="", steps=1, name="rve"):
    return tomllib.loads(job_toml(steps=steps, name=name, material=material))


def _check_snapshot(snap, folder, step, point, n_particles, kn, mu):
    """The snapshot against the field file and the state's geometry, independently."""
    F_field = _field_F(folder, step)[point]
    np.testing.assert_allclose(snap["F"], F_field, rtol=1e-12, atol=1e-15)
    parts, contacts = snap["particles"], snap["contacts"]
    assert len(parts["x"]) == n_particles
    assert snap["shape"] == "disk" and parts["a"] == parts["b"]
    x = np.column_stack([parts["x"], parts["y"]])
    a = np.array(parts["a"])
    seg = np.column_stack(
        [np.subtract(contacts["x1"], contacts["x0"]), np.subtract(contacts["y1"], contacts["y0"])]
    )
    length = np.linalg.norm(seg, axis=1)
    assert len(length) > n_particles  # a jammed packing: more contacts than particles
    # every segment starts on a particle centre; its end is a centre or its periodic image
    start = np.column_stack([contacts["x0"], contacts["y0"]])
    i = np.argmin(np.linalg.norm(start[:, None] - x[None], axis=2), axis=1)
    np.testing.assert_allclose(start, x[i], atol=1e-12)
    cell = np.array(snap["cell"])
    ends = np.column_stack([contacts["x1"], contacts["y1"]])
    s = np.linalg.solve(cell, (ends[:, None] - x[None]).reshape(-1, 2).T).T.reshape(
        len(ends), len(x), 2
    )
    j = np.argmin(np.linalg.norm(s - np.round(s), axis=2), axis=1)
    overlap = a[i] + a[j] - length
    assert np.all(overlap > -1e-9 * a.max())  # touching pairs: the segment ≤ a_i + a_j
    np.testing.assert_allclose(contacts["fn"], kn * np.maximum(overlap, 0.0), rtol=1e-9)
    assert min(contacts["fn"]) >= 0.0 and max(contacts["fn"]) > 0.0
    # the committed tangential forces obey Coulomb's bound; once sheared some carry load
    # (the frictionless generation leaves the unloaded step's springs at zero)
    ft, fn = np.abs(contacts["ft"]), np.array(contacts["fn"])
    assert len(ft) == len(fn) and np.all(ft <= mu * fn * (1 + 1e-9) + 1e-9 * fn.max())
    assert (ft.max() > 1e-3 * fn.max()) == (step > 0), (step, ft.max(), fn.max())


def test_rve_snapshot_of_an_in_process_job_from_its_checkpoint(tmp_path):
    data = _rve_job()
    folder = tmp_path / "job"
    result = run_job(parse_job(data), folder)
    assert result["status"] == "done", result["message"]
    files = JobFiles(folder, "j", data)
    last = len(result["steps"]) - 1
    index = files.fields()
    assert [f["name"] for f in index["fields"]][-3:] == ["rve_iterations", "coordination", "status"]
    assert index["fields"][-1]["categories"]["0"] == "relaxed"
    view = files.step_fields(last)
    assert set(view["gauss"]["status"]) <= {0, 1, 2}  # accepted: no flagged RVE
    assert (
        view["element"]["rve_iterations"]
        == np.reshape(view["gauss"]["rve_iterations"], (-1, 4)).max(1).tolist()
    )
    snap = files.rve(5)
    assert snap["source"] == "checkpoint" and snap["step"] == last and snap["frame"] is None
    assert snap["sigma"] == result["gauss"]["sigma"][5]
    assert snap["load"] == 1.0
    material = parse_job(data).material
    _check_snapshot(snap, folder, last, 5, 64, kn=material.kn, mu=material.mu)
    with pytest.raises(NotFound, match=f"of its latest step {last} only"):
        files.rve(5, step=0)
    path = files.gauss_path(5)
    assert path["sigma_xy"][-1] == result["gauss"]["sigma"][5][0][1]
    assert len(path["rve_iterations"]) == last + 1


@pytest.fixture(scope="module")
def api_with_a_worker(tmp_path_factory):
    """``fe2dem api --workers 1`` (no token), a worker alive: (port, store)."""
    store = tmp_path_factory.mktemp("fields-store")
    log = open(store / "api.log", "w")  # noqa: SIM115 (closed at the end)
    env = {k: v for k, v in os.environ.items() if k != "FE2DEM_API_TOKEN"}
    argv = [sys.executable, "-m", "services.cli", "api", "--workers", "1", "--store"]
    argv += [str(store / "s"), "--namespace", _ns(), "--log-level", "WARNING"]
    popen = functools.partial(
        subprocess.Popen,
        cwd=REPO,
        env=dict(env, NUMBA_NUM_THREADS="1"),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    port, proc = _healthy(lambda port: popen([*argv, "--port", str(port)]), 120)
    try:
        deadline = time.monotonic() + 120
        while Client(port).json("GET", "/workers")["alive"] < 1:
            assert proc.poll() is None and time.monotonic() < deadline, "no worker came up"
            time.sleep(0.2)
        yield port, store / "s"
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        _stop(proc)
        log.close()


@pytest.mark.zenoh
@pytest.mark.parametrize("bc", ["periodic", "P"])
def test_rve_snapshot_from_the_store_of_a_served_job(api_with_a_worker, bc):
    """Every converged step's snapshot from the job's RVE store: F is the field file's (the
    store step of field step k is found right); a P job lists its frame particles."""
    port, store = api_with_a_worker
    client = Client(port)
    material = "" if bc == "periodic" else f'bc = "{bc}"'
    data = _rve_job(material=material, steps=2, name=f"store-{bc}")
    job_id = client.json("POST", "/jobs", data, expect=201)["id"]
    status = client.wait(job_id, timeout=900)
    assert status["state"] == "done", status
    result = client.json("GET", f"/jobs/{job_id}/result")["result"]
    folder = store / "jobs" / job_id
    n = len(result["steps"])
    rve = RVEStore(folder / "rve")
    params, frames, _ = rve.read_setup()
    for step in range(n):
        snap = client.json("GET", f"/jobs/{job_id}/rve/3?step={step}")
        assert snap["source"] == "store" and snap["step"] == step
        state = rve.read_committed(step, [3])[0]
        _check_snapshot(
            snap, folder, step, 3, len(state.positions), params[3].contact.kn, params[3].contact.mu
        )
        if bc == "periodic":
            assert snap["frame"] is None and len(state.positions) == 64
            if step > 0:  # the coordination of the step's fields counts its contacts
                fields = client.json("GET", f"/jobs/{job_id}/fields/{step}")["gauss"]
                assert fields["coordination"][3] * 64 / 2 == pytest.approx(
                    len(snap["contacts"]["fn"])
                )
        else:
            assert snap["frame"]["constraint"] == bc
            assert snap["frame"]["particles"] == frames[3].frame.tolist()
            assert 0 < len(snap["frame"]["particles"]) < len(state.positions)
    view = client.json("GET", f"/jobs/{job_id}/fields/{n - 1}")
    assert set(view["gauss"]["status"]) <= {0, 1, 2}  # codes, as JSON integers
    assert all(type(c) is int for c in view["gauss"]["status"] + view["element"]["status"])
    latest = client.json("GET", f"/jobs/{job_id}/rve/3")
    assert latest["step"] == n - 1 and latest["sigma"] == result["gauss"]["sigma"][3]
    status_code, _, body = client.request("GET", f"/jobs/{job_id}/rve/3?step={n}")
    assert status_code == 422 and f"its steps are 0..{n - 1}" in json.loads(body)["detail"]
    status_code, _, body = client.request("GET", f"/jobs/{job_id}/rve/8")
    assert status_code == 422 and "its points are 0..7" in json.loads(body)["detail"]
    # an altered store state file: an error naming it, the service goes on
    manifest = rve.manifest(n - 1)
    name = manifest[3][0]
    target = rve.step_folder(n - 1) / name
    raw = bytearray(target.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    target.write_bytes(bytes(raw))
    status_code, _, body = client.request("GET", f"/jobs/{job_id}/rve/3")
    assert status_code == 409 and name in json.loads(body)["detail"], body
    assert client.json("GET", f"/jobs/{job_id}")["state"] == "done"


def test_the_progress_message_says_when_the_floor_stops_the_run(tmp_path):
    """A rejection at the cut-back floor is not followed by a smaller step: the message says
    the run stops; the failed job's steps so far are still shown with their messages."""
    job = _cut_back_job()
    job["solver"] = {"steps": 1, "max_iter": 1, "min_step": 0.5}
    said = []
    result = run_job(parse_job(job), tmp_path / "job", on_progress=lambda p: said.append(p.message))
    assert result["status"] == "failed" and "floor" in result["message"]
    rejections = [m for m in dict.fromkeys(said) if "rejected" in m]
    assert rejections[0].startswith("step 1 rejected at λ 0 → 1 after 1 iteration(s): ")
    assert rejections[0].endswith("; cut back to Δλ 0.5")
    assert rejections[-1].startswith("step 1 rejected at λ 0 → 0.5 after 1 iteration(s): ")
    assert rejections[-1].endswith("at the smallest step (solver.min_step): the run stops")
    messages = JobFiles(tmp_path / "job", "j", job).messages()["messages"]
    assert [m["kind"] for m in messages] == ["accepted"]  # the unloaded step only


def test_messages_name_fallbacks_and_rejections_from_the_step_list(tmp_path):
    """/messages is the step list's: per step its rejected attempts, its RVE fallbacks,
    its acceptance, in that order (a checkpoint written here, as a restart reads it)."""
    from macro_server.job.checkpoint import Checkpoint

    steps = [
        {"load": 0.0, "iterations": 0, "attempts": 1},
        {
            "load": 0.25,
            "iterations": 4,
            "attempts": 2,
            "rve_fallbacks": 3,
            "rejected": [
                {"lam_from": 0.0, "lam_to": 0.5, "iterations": 9, "message": "RVE 4 flagged"}
            ],
        },
    ]
    Checkpoint("d", 0.25, np.nan, np.zeros(4), steps=steps).write(tmp_path / "checkpoint.h5")
    files = JobFiles(tmp_path, "j", {"material": {"type": "rve"}})
    messages = files.messages()["messages"]
    assert [(m["step"], m["kind"], m["load"]) for m in messages] == [
        (0, "accepted", 0.0),
        (1, "rejected", 0.5),
        (1, "fallback", 0.25),
        (1, "accepted", 0.25),
    ]
    assert messages[1]["text"] == (
        "step 1 rejected at λ 0 → 0.5 after 9 iteration(s): RVE 4 flagged"
    )
    assert "3 RVE relaxation(s)" in messages[2]["text"]
