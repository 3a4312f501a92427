"""The FE core and in-process RVE jobs need no zenoh: a run in a process where ``import zenoh``
fails gives the same numbers as a run in this process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from macro_server.job import run_job
from macro_server.job.schema import load_job, parse_job

ROOT = Path(__file__).resolve().parents[2]

NEO_HOOKE = {
    "name": "neo_hooke_tension",
    "mesh": {"type": "rectangle", "nx": 2, "ny": 2, "element": "quad4"},
    "bc": {
        "displacement": [
            {"set": "bottom", "component": "y"},
            {"set": "bottom_left", "component": "x"},
            {"set": "top", "component": "y", "value": 0.05},
        ]
    },
    "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
    "solver": {"steps": 2, "rtol": 1e-10, "utol": 1e-10},
    "output": {"figures": False},
}

# zenoh is made unimportable before anything else is imported, then both jobs run
SCRIPT = """
import importlib.abc, json, sys

class NoZenoh(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "zenoh" or name.startswith("zenoh."):
            raise ImportError("zenoh is blocked in this test")
        return None

sys.meta_path.insert(0, NoZenoh())
try:
    import zenoh  # noqa: F401
except ImportError:
    pass
else:
    raise SystemExit("the zenoh blocker did not work")

from macro_server.job import run_job
from macro_server.job.schema import load_job, parse_job

neo, shear, out = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3]
results = {
    "neo_hooke": run_job(parse_job(neo), out=out + "/neo", workers=0),
    "rve": run_job(load_job(shear), out=out + "/rve", workers=0, stop_after=2),
}
assert "zenoh" not in sys.modules
print(json.dumps(results))
"""


def _numbers(result: dict) -> dict:
    """The result without its wall times."""
    steps = [{k: v for k, v in s.items() if "wall" not in k} for s in result["steps"]]
    return {**result, "steps": steps}


def test_jobs_run_and_agree_without_zenoh(tmp_path):
    shear = ROOT / "examples" / "one_element_shear.toml"
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path}
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, json.dumps(NEO_HOOKE), str(shear), str(tmp_path / "nz")],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    blocked = json.loads(proc.stdout.strip().splitlines()[-1])

    reference = {
        "neo_hooke": run_job(parse_job(NEO_HOOKE), out=tmp_path / "neo", workers=0),
        "rve": run_job(load_job(shear), out=tmp_path / "rve", workers=0, stop_after=2),
    }
    assert blocked["neo_hooke"]["status"] == "done"
    assert len(blocked["neo_hooke"]["steps"]) == 3  # λ = 0, ½, 1
    assert blocked["rve"]["status"] == "interrupted"
    assert blocked["rve"]["steps"][-1]["rve_solves"] > 0
    for kind in ("neo_hooke", "rve"):
        assert _numbers(blocked[kind]) == _numbers(json.loads(json.dumps(reference[kind])))
