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

import dataclasses
import json
import os
import shutil
import tomllib

import h5py
import numpy as np
import pytest
from test_api import Client, _neo_hooke, api_with_local_workers
from test_api_hardening import LocalApi

from macro_server.job import run_job
from macro_server.job.schema import parse_job
from micro_worker.service.store import RVEStore
from services.api.fields import JobFiles, NotFound, Unreadable, ViewCache

from helpers import job_toml

TOKEN = "fields-t0ken"


def _cut_back_job(name="cut"):
    """Neo-Hooke shear of 2 × 2 elements in one nominal step with 3 Newton iterations at
    most: the first attempts are rejected and the step cut back (8 steps, 9 rejected)."""
    job = _neo_hooke(steps=1, name=name)  # 2 × 2 elements, the top sheared
    job["bc"]["displacement"][2]["value"] = 0.6
    job["solver"]["max_iter"] = 3
    return job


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
    with api_with_local_workers(tmp_path_factory.mktemp("api_with_a_worker")) as (port, store):
        yield port, store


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


# ------------------------------------------------------------------ races, caches, errors
@pytest.fixture(scope="module")
def in_process_rve_job(tmp_path_factory):
    """(folder, job) of an in-process RVE run of 2 nominal steps (the tests copy it)."""
    data = _rve_job(steps=2, name="views")
    folder = tmp_path_factory.mktemp("views") / "job"
    result = run_job(parse_job(data), folder)
    assert result["status"] == "done" and len(result["steps"]) >= 3, result["message"]
    return folder, data


@pytest.fixture
def rve_job(in_process_rve_job, tmp_path):
    source, data = in_process_rve_job
    folder = tmp_path / "job"
    shutil.copytree(source, folder)
    return folder, data


def _checkpoint(folder):
    from macro_server.job.checkpoint import Checkpoint

    path = folder / "checkpoint.h5"
    with h5py.File(path, "r") as fh:
        digest, n_points = str(fh.attrs["job_digest"]), len(fh["rve"]) if "rve" in fh else 0
    return Checkpoint.read(path, digest, n_points, stateful=n_points > 0)


def _count_reads(monkeypatch, after_read=None):
    """Count the reads of verified files by name (micro_worker.files' one reader);
    ``after_read(path, n)`` runs after the n-th read of ``path`` (to commit a step then)."""
    from micro_worker import files

    original = files.read_sealed_identified
    reads = {}

    def counted(path):
        out = original(path)
        name = os.path.basename(path)
        reads[name] = reads.get(name, 0) + 1
        if after_read is not None:
            after_read(path, reads[name])
        return out

    monkeypatch.setattr(files, "read_sealed_identified", counted)
    return reads


def test_the_rve_view_of_a_running_job_takes_steps_and_state_from_one_checkpoint(
    rve_job, monkeypatch
):
    """A step committed between the view's reads of the checkpoint (the runner's rename)
    must not pair the older step's fields with the newer step's state: the step list and
    the state come from one read (the state's F is the field file's F of the step shown)."""
    folder, data = rve_job
    before = _checkpoint(folder)
    last = len(before.steps) - 1
    sheared = [
        dataclasses.replace(s, F=np.asarray(s.F) @ [[1.0, 0.01], [0.0, 1.0]])
        for s in before.rve_states
    ]
    newer = dataclasses.replace(
        before, steps=[*before.steps, dict(before.steps[-1])], rve_states=sheared
    )

    def commit_a_step(path, n):  # the runner's next checkpoint, just after the first read
        if os.path.basename(path) == "checkpoint.h5" and n == 1:
            newer.write(folder / "checkpoint.h5")

    reads = _count_reads(monkeypatch, commit_a_step)
    files = JobFiles(folder, "j", data, cache=ViewCache())
    snap = files.rve(5)
    assert snap["step"] == last and snap["source"] == "checkpoint"
    np.testing.assert_allclose(snap["F"], _field_F(folder, last)[5], rtol=1e-12, atol=1e-15)
    assert reads["checkpoint.h5"] == 1
    assert snap["sigma"] == _gauss_sigma(folder, last)[5].tolist()
    assert len(files.steps()) == last + 2  # the new version is seen at once (a rename)


def _gauss_sigma(folder, step):
    with h5py.File(folder / "fields" / f"step_{step:05d}.h5", "r") as fh:
        return np.array(fh["gauss"]["sigma"])


def _fake_store(folder, monkeypatch, committed):
    """``folder`` as a remote run's: its checkpoint names the store step of its latest
    step (the store's steps ``committed``, one per converged step), no states of its own;
    the store's reads are recorded (the state read raises LookupError: its step is what
    is checked)."""
    from macro_server.job.checkpoint import Checkpoint
    from macro_server.rve.remote import StoredState

    before = _checkpoint(folder)
    n_points = len(before.rve_states)

    def write(steps, store_step, committed):
        Checkpoint(
            before.job_digest,
            before.lam,
            before.next_step,
            before.u,
            steps=steps,
            rve_states=[StoredState(store_step, k) for k in range(n_points)],
        ).write(folder / "checkpoint.h5")
        (folder / "rve").mkdir(exist_ok=True)
        (folder / "rve" / "steps.json").write_text(
            json.dumps({"format": 1, "committed": committed})
        )

    write(before.steps, committed[-1], committed)
    asked = []

    def read_committed(store, step, points, manifest=None):
        asked.append(step)
        raise LookupError(step)

    monkeypatch.setattr(RVEStore, "read_committed", read_committed)
    return before.steps, write, asked


def test_the_store_step_of_a_view_is_of_the_same_checkpoint_as_its_step_list(rve_job, monkeypatch):
    """The reviewer's race on a mocked store: steps 0..2 at store steps 0..2; a step is
    committed (4 steps, store step 3) between the view's reads: field steps 2 and 0 are
    still store steps 2 and 0 (not 3 and 1)."""
    folder, data = rve_job
    steps, write, asked = _fake_store(folder, monkeypatch, [0, 1, 2])
    assert len(steps) == 3

    def commit_a_step(path, n):
        if os.path.basename(path) == "checkpoint.h5" and n % 2 == 1:
            write([*steps, dict(steps[-1])], 3, [0, 1, 2, 3])
        elif os.path.basename(path) == "checkpoint.h5":
            write(steps, 2, [0, 1, 2])

    _count_reads(monkeypatch, commit_a_step)
    for step in (2, 0):
        files = JobFiles(folder, "j", data, cache=ViewCache())
        with pytest.raises(LookupError):
            files.rve(3, step=step)
        write(steps, 2, [0, 1, 2])
    assert asked == [2, 0]


def test_a_store_step_pruned_meanwhile_is_404_naming_the_kept_steps(rve_job, monkeypatch):
    """keep_steps prunes a step between the store's step list and the state's read: 404
    naming the kept steps (retryable: it is not there), not 409 "altered"; a corrupt
    state file stays 409 naming it."""
    from micro_worker.service.store import StoreError

    folder, data = rve_job
    steps, write, _ = _fake_store(folder, monkeypatch, [0, 1, 2])

    def pruned(store, step, points, manifest=None):
        (folder / "rve" / "steps.json").write_text(json.dumps({"format": 1, "committed": [2]}))
        raise StoreError(f"{store.folder}/committed/step_{step}/manifest.json: missing", True)

    monkeypatch.setattr(RVEStore, "read_committed", pruned)
    files = JobFiles(folder, "j", data, cache=ViewCache())
    with pytest.raises(NotFound, match=r"step 1: .* keeps the states of steps \[2\] only"):
        files.rve(3, step=1)

    def corrupt(store, step, points, manifest=None):
        raise StoreError(f"{store.folder}/committed/step_{step}/s.h5: checksum mismatch")

    monkeypatch.setattr(RVEStore, "read_committed", corrupt)
    with pytest.raises(Unreadable, match="s.h5: checksum mismatch") as err:
        files.rve(3, step=2)
    assert err.value.status == 409


@pytest.mark.parametrize("lost", ["manifest.json", "states"])
def test_a_kept_step_whose_file_is_lost_is_409_naming_it(rve_job, monkeypatch, lost):
    """A step the store still lists as committed whose manifest or state file is gone
    (data loss): the 409 naming the missing file, not the 404 "keeps the states of steps
    [.., 1, ..] only" that contradicts itself."""
    folder, data = rve_job
    read_committed = RVEStore.read_committed  # the real read (the fake store mocks it)
    _fake_store(folder, monkeypatch, [0, 1, 2])
    monkeypatch.setattr(RVEStore, "read_committed", read_committed)
    store = RVEStore(folder / "rve")
    step_folder = store.step_folder(1)
    step_folder.mkdir(parents=True)
    if lost == "states":  # a manifest naming a state file that is not there
        monkeypatch.setattr(RVEStore, "committed_manifest", lambda s, k: {3: ("s.h5", "0" * 64)})
    files = JobFiles(folder, "j", data, cache=ViewCache())
    name = "manifest.json" if lost == "manifest.json" else "s.h5"
    with pytest.raises(Unreadable, match=rf"step 1: .*{name}: missing .*kept") as err:
        files.rve(3, step=1)
    assert err.value.status == 409


def test_an_altered_checkpoint_is_409_naming_it_in_the_rve_view(rve_job, monkeypatch):
    """A checkpoint altered after the step list was read: the "unreadable file" 409
    naming checkpoint.h5 (it was an uncaught CheckpointError, a 500)."""
    folder, data = rve_job
    path = folder / "checkpoint.h5"

    def alter(p, n):
        if os.path.basename(p) == "checkpoint.h5" and n == 1:
            raw = bytearray(path.read_bytes())
            raw[len(raw) // 2] ^= 0xFF
            path.write_bytes(bytes(raw))

    _count_reads(monkeypatch, alter)
    files = JobFiles(folder, "j", data, cache=ViewCache())
    files.rve(5)  # read before the alteration: shown
    with pytest.raises(Unreadable, match="checkpoint.h5: checksum mismatch") as err:
        files.rve(5)
    assert err.value.status == 409


def test_views_read_the_checkpoint_once_until_a_step_is_committed(rve_job, monkeypatch):
    """The step list is memoised on the checkpoint's identity: requests (each a new
    JobFiles) read and hash it once; a committed step (a new file) is seen at once."""
    folder, data = rve_job
    before = _checkpoint(folder)
    cache = ViewCache()
    reads = _count_reads(monkeypatch)
    index = JobFiles(folder, "j", data, cache=cache).fields()
    q = next(f for f in index["fields"] if f["name"] == "q")
    assert q["label"] == "deviatoric stress q = √(3/2) |dev σ|"
    JobFiles(folder, "j", data, cache=cache).messages()
    n = len(JobFiles(folder, "j", data, cache=cache).steps())
    assert reads["checkpoint.h5"] == 1
    dataclasses.replace(before, steps=[*before.steps, dict(before.steps[-1])]).write(
        folder / "checkpoint.h5"
    )
    assert len(JobFiles(folder, "j", data, cache=cache).steps()) == n + 1
    assert len(JobFiles(folder, "j", data, cache=cache).fields()["steps"]) == n + 1
    assert reads["checkpoint.h5"] == 2


def test_a_repeated_gauss_path_reads_no_step_file_again(rve_job, monkeypatch):
    """/gauss/{point}'s per-step quantities are memoised on the step files' identities:
    the second request (another point) reads no step file, with the same numbers as an
    uncached view; /fields/{step} takes its points per element from the step file (it
    does not read the mesh)."""
    folder, data = rve_job
    cache = ViewCache()
    reads = _count_reads(monkeypatch)
    first = JobFiles(folder, "j", data, cache=cache).gauss_path(5)
    n = len(first["steps"])
    step_reads = {k: v for k, v in reads.items() if k.startswith("step_")}
    assert step_reads == {f"step_{k:05d}.h5": 1 for k in range(n)}
    again = JobFiles(folder, "j", data, cache=cache).gauss_path(5)
    other = JobFiles(folder, "j", data, cache=cache).gauss_path(2)
    assert {k: v for k, v in reads.items() if k.startswith("step_")} == step_reads
    assert again == first
    assert other == JobFiles(folder, "j", data, cache=ViewCache()).gauss_path(2)
    sigma = _gauss_sigma(folder, n - 1)
    assert other["sigma_xy"][-1] == sigma[2, 0, 1] and len(other["rve_iterations"]) == n
    mesh_reads = reads.get("mesh.h5", 0)
    view = JobFiles(folder, "j", data, cache=cache).step_fields(n - 1)
    assert reads.get("mesh.h5", 0) == mesh_reads  # not read for the points per element
    assert view["element"]["q"] == np.reshape(view["gauss"]["q"], (-1, 4)).mean(1).tolist()


def test_the_view_cache_is_bounded():
    memo = ViewCache(max_bytes=3000).arrays
    for k in range(10):
        memo.put(("step", k), "v1", k, nbytes=1000)
    assert len(memo) == 2 and memo.get(("step", 9), "v1") == 9
    assert memo.get(("step", 0), "v1") is None
    assert memo.get(("step", 9), "v2") is None  # another version of the file: a miss
    memo.put(("big",), "v1", "x", nbytes=10_000)  # the newest always stays
    assert len(memo) == 1 and memo.get(("big",), "v1") == "x"


def _commit_steps(folder, n):
    """Write ``n`` more versions of the checkpoint, one step longer each (the runner's)."""
    before = _checkpoint(folder)
    steps = list(before.steps)
    for _ in range(n):
        steps.append(dict(steps[-1]))
        dataclasses.replace(before, steps=list(steps)).write(folder / "checkpoint.h5")
        yield len(steps)


def test_the_checkpoint_memo_keeps_one_entry_per_file_sized_as_parsed(rve_job):
    """Every committed step is a new version of checkpoint.h5: it replaces the entry of
    the one before (no dead entry per step), counted at 4 times its JSON's length (the
    parsed list is ~3.3 times larger)."""
    folder, data = rve_job
    cache = ViewCache()
    for n in _commit_steps(folder, 4):
        assert len(JobFiles(folder, "j", data, cache=cache).steps()) == n
    assert len(cache.checkpoints) == 1 and len(cache.arrays) == 0
    with h5py.File(folder / "checkpoint.h5", "r") as fh:
        text = fh.attrs["steps"]
    assert cache.checkpoints.nbytes >= 4 * len(text)


def test_a_gauss_path_that_cannot_fit_is_read_uncached_and_evicts_nothing(rve_job, monkeypatch):
    """A job whose path (steps × n_gp) exceeds half the bound: /gauss reads its step files
    without keeping them (kept, each would evict the one before and everything else), and
    the checkpoint index, in its own memo, stays (the checkpoint is read once)."""
    folder, data = rve_job
    n_gp = len(JobFiles(folder, "j", data, cache=ViewCache()).mesh()["gauss"])
    cache = ViewCache(max_bytes=3 * 8 * 8 * n_gp)  # ~1.5 steps of 8 arrays of n_gp
    cache.arrays.put(("other", "job"), "v1", "kept", nbytes=0)
    reads = _count_reads(monkeypatch)
    first = JobFiles(folder, "j", data, cache=cache).gauss_path(5)
    again = JobFiles(folder, "j", data, cache=cache).gauss_path(5)
    n = len(first["steps"])
    assert n >= 3 and again == first
    assert reads["checkpoint.h5"] == 1 and reads["step_00000.h5"] == 2
    assert len(cache.arrays) == 1 and cache.arrays.get(("other", "job"), "v1") == "kept"
    assert len(cache.checkpoints) == 1
    assert first == JobFiles(folder, "j", data, cache=ViewCache()).gauss_path(5)


def test_requests_at_once_read_a_new_checkpoint_once(rve_job, monkeypatch):
    """/fields, /messages and /gauss asked at once (the page does after every accepted
    step) on a new checkpoint: one request reads and hashes it, the others wait for it."""
    import threading
    import time

    folder, data = rve_job
    cache = ViewCache()

    def slow(path, n):  # a large checkpoint: the reads would overlap
        if os.path.basename(path) == "checkpoint.h5":
            time.sleep(0.2)

    reads = _count_reads(monkeypatch, slow)
    start = threading.Barrier(6)
    out, errors = [], []

    def ask():
        start.wait()
        try:
            out.append(len(JobFiles(folder, "j", data, cache=cache).steps()))
        except Exception as exc:  # noqa: BLE001 (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=ask) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(out)) == 1 and len(out) == 6
    assert reads["checkpoint.h5"] == 1


def test_the_step_list_is_read_only(rve_job):
    """The memoised step list is shared by every request's thread: no caller can change
    it (a mapping per step, tuples for lists, all the way down)."""
    folder, data = rve_job
    before = _checkpoint(folder)
    rejected = {"lam_from": 0.0, "lam_to": 0.5, "iterations": 3, "message": "diverged"}
    last = {**before.steps[-1], "rejected": [rejected]}
    dataclasses.replace(before, steps=[*before.steps[:-1], last]).write(folder / "checkpoint.h5")
    cache = ViewCache()
    steps = JobFiles(folder, "j", data, cache=cache).steps()
    with pytest.raises(TypeError):
        steps[0]["load"] = 99.0
    with pytest.raises(AttributeError):
        steps.append({})
    with pytest.raises(AttributeError):
        steps[-1]["rejected"].append({})
    with pytest.raises(TypeError):
        steps[-1]["rejected"][0]["lam_to"] = 1.0
    again = JobFiles(folder, "j", data, cache=cache)
    assert again.steps() == steps and again.messages()["messages"][-2]["kind"] == "rejected"
