"""The relaxation methods' table: name → integer code read by the kernel.

A new method is one module of this package with ``init`` and ``step`` (see fire.py,
damped.py), one entry here and one branch in :func:`micro_worker.dem.relax.loop.step`.
"""

METHOD_FIRE = 0
METHOD_DAMPED = 1

METHODS = {"fire": METHOD_FIRE, "damped": METHOD_DAMPED}
"""Method names accepted by ``RelaxParams.method`` and their kernel codes."""
