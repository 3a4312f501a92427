"""``POST /jobs/toml`` (issue 16, for the dashboard): the TOML job file itself, with the
schema, the limits and the 422 answers of ``POST /jobs``; a TOML syntax error or a body
that is not UTF-8 is a 422 at the top level, another Content-Type a 415."""

import json
import tomllib

from test_api import _neo_hooke
from test_api_hardening import LocalApi

TOML = "application/toml"


def neo_hooke_toml(name="nh-toml", steps=3):
    """The neo-Hooke job of test_api._neo_hooke as TOML text (2 × 2 elements)."""
    return f"""
name = "{name}"
[mesh]
nx = 2
ny = 2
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


GOOD = neo_hooke_toml()


def _post(client, text, kind=TOML, headers=None, **kw):
    data = text.encode() if isinstance(text, str) else text
    status, _, content = client.request(
        "POST", "/jobs/toml", raw=data, headers={"Content-Type": kind, **(headers or {})}, **kw
    )
    return status, json.loads(content)


def test_a_toml_job_runs_like_the_same_job_as_json(tmp_path):
    assert tomllib.loads(GOOD) == {**_neo_hooke(), "name": "nh-toml"}
    with LocalApi(tmp_path / "store") as api:
        c = api.client
        status, answer = _post(c, GOOD, kind="application/toml; charset=utf-8")
        assert status == 201 and answer["state"] == "queued", answer
        by_json = c.json("POST", "/jobs", tomllib.loads(GOOD), expect=201)["id"]
        results = []
        for job_id in (answer["id"], by_json):
            assert c.wait(job_id)["state"] == "done"
            results.append(c.json("GET", f"/jobs/{job_id}/result")["result"]["steps"])
        strip = [[{k: v for k, v in s.items() if k != "wall_s"} for s in r] for r in results]
        assert strip[0] == strip[1] and len(strip[0]) == 4
        assert [j["name"] for j in c.json("GET", "/jobs")["jobs"]] == ["nh-toml", "nh-toml"]


def test_a_wrong_field_is_the_422_of_post_jobs(tmp_path):
    bad = GOOD.replace("steps = 3", 'steps = 3\nmethod = "newtn"\nbogus = 1')
    with LocalApi(tmp_path / "store") as api:
        c = api.client
        status, by_toml = _post(c, bad)
        by_json = c.json("POST", "/jobs", tomllib.loads(bad), expect=422)
        assert status == 422 and by_toml == by_json
        assert [d["loc"] for d in by_toml["detail"]] == [["solver", "method"], ["solver", "bogus"]]
        assert (
            "solver.method = 'newtn': Input should be 'newton', 'modified_newton' or "
            in (by_toml["message"])
        )
        gmsh = GOOD.replace("[mesh]\n", '[mesh]\ntype = "gmsh"\nfile = "/etc/passwd"\n')
        gmsh = gmsh.replace("nx = 2\nny = 2\n", "")
        status, answer = _post(c, gmsh)
        assert status == 422 and answer["detail"][0]["loc"] == ["mesh", "type"], answer
        assert c.json("GET", "/jobs") == {"jobs": []}


def test_not_toml_not_utf8_and_other_content_types_are_refused(tmp_path):
    with LocalApi(tmp_path / "store", token="t0ken-toml") as api:
        c = api.client
        status, answer = _post(c, 'name = "x"\n[mesh\nnx = 2\n')
        assert status == 422 and answer["detail"][0]["loc"] == [], answer
        assert answer["message"].startswith("(top level): not a TOML file: ")
        assert "line 2" in answer["message"]
        status, answer = _post(c, b'name = "\xff"\n')
        assert status == 422 and "not UTF-8" in answer["message"], answer
        for kind in ("text/plain", "application/json", "application/x-www-form-urlencoded"):
            status, answer = _post(c, GOOD, kind=kind)
            assert status == 415 and "application/toml" in answer["detail"], (kind, answer)
        status, answer = _post(c, GOOD, token="wrong")
        assert status == 401, answer
        status, answer = _post(c, GOOD, headers={"Origin": "http://evil.example"})
        assert status == 403 and "Origin header" in answer["detail"], answer
        status, answer = _post(c, "# " + "x" * (2 << 20))
        assert status == 413, answer
        assert c.json("GET", "/jobs") == {"jobs": []}
