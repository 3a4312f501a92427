"""The DEM physics of an RVE: states, packings, contact laws, relaxation, frames, tangents.

Never imports :mod:`micro_worker.service`. Importing this package points numba's on-disk
cache at a folder named after a hash of this package's sources: numba checks only the
timestamp of a cached function's own file, so a kernel that inlines a changed function of
another file (the relaxation loop inlines the contact kernel) would otherwise be loaded
stale, with the old code's numbers.
"""

import hashlib
import os
from pathlib import Path

import numba


def source_salted_cache_dir(here: Path, base: str | None = None, also=()) -> str:
    """``<base>/numba-<sha1 of every .py file under here and the files also>``; base:
    ``$NUMBA_CACHE_DIR`` or ``here/__pycache__``."""
    digest = hashlib.sha1()
    for path in sorted(here.rglob("*.py")):
        digest.update(path.relative_to(here).as_posix().encode())
        digest.update(path.read_bytes())
    for path in map(Path, also):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    base = base or os.environ.get("NUMBA_CACHE_DIR") or str(here / "__pycache__")
    return os.path.join(base, f"numba-{digest.hexdigest()[:16]}")


_HERE = Path(__file__).resolve().parent
# the kernels also freeze the status codes of micro_worker/status.py as constants
numba.config.CACHE_DIR = source_salted_cache_dir(_HERE, also=[_HERE.parent / "status.py"])
