from micro_worker.dem.relax.driver import *  # noqa: F401,F403
from micro_worker.dem.relax.driver import _frame_arrays  # noqa: F401
