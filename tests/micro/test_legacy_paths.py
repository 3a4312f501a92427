"""The old import paths (README changelog) still work for one release, and warn."""

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-W", "default::DeprecationWarning", "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )


def test_old_module_paths_forward_to_the_new_modules_and_warn_at_the_importing_line():
    out = _run(
        """
        import micro_worker.relax as old_relax          # line 2
        from micro_worker.frame import BC_S, build_frame
        from micro_worker.tangent import condensed_tangent, fd_tangent
        import macro_server.schema as old_schema
        import micro_worker.dem.relax as new_relax
        import micro_worker.dem.frame as new_frame
        import micro_worker.dem.tangent as new_tangent
        from micro_worker.dem.constraints import BC_CODES
        from macro_server.job import schema
        assert old_relax.relax is new_relax.relax
        assert old_relax.RelaxParams is new_relax.RelaxParams
        assert build_frame is new_frame.build_frame and BC_S == BC_CODES["S"]
        assert fd_tangent is new_relax.fd_tangent
        assert condensed_tangent is new_tangent.condensed_tangent
        assert old_schema.Job is schema.Job
        assert new_relax.__spec__.name == "micro_worker.dem.relax"  # not renamed by the alias
        print("ok")
        """
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
    warnings = [line for line in out.stderr.splitlines() if "DeprecationWarning" in line]
    assert len(warnings) == 4, out.stderr
    assert warnings[0].startswith("<string>:2: DeprecationWarning: micro_worker.relax moved")


def test_the_public_relax_stays_callable_after_old_code_imported_the_old_module():
    out = _run(
        """
        import numpy as np
        import micro_worker.relax                     # old code, elsewhere in the process
        from micro_worker import RelaxParams, generate_packing, relax
        from micro_worker.dem.relax import relax as new_relax
        state = generate_packing(16, seed=3)[0]
        F = np.array([[1.0, 1e-3], [0.0, 1.0]])
        a = relax(state, F, RelaxParams())
        b = new_relax(state, F, RelaxParams())
        assert a.status == 0 and np.array_equal(a.P, b.P)
        print("ok")
        """
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_the_public_api_example_runs():
    """The example in micro_worker's docstring, as a user would paste it."""
    import micro_worker

    example = micro_worker.__doc__.split("::\n", 1)[1]
    code = textwrap.dedent("\n".join(line for line in example.splitlines() if line.strip()))
    out = _run(code)
    assert out.returncode == 0, out.stderr
    status, *_ = out.stdout.split()
    assert status == "0"
