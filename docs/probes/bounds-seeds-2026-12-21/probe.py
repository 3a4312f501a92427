import sys, json, time
sys.path.insert(0, "bench"); sys.path.insert(0, ".")  # run from the repository root
import _common as C
C.single_thread()
from bench_bounds_seeds import cli_args
from services.cli.rve import _setup
from services.studies import frame_for
from micro_worker.dem.loading import run_path
from micro_worker.dem.relax import relax
seed, k = int(sys.argv[1]), int(sys.argv[2])  # k: the failing increment
args = cli_args(seed, 0.05, 100, "stiffness")
params, path, state, origin = _setup(args)
st, frame, p, _ = frame_for(state, params, "S", 100.0)
r = run_path(st, path[:k], p, frame=frame, max_cutbacks=4)
print("path to", k - 1, r.status, r.sigma[-1][0][1], flush=True)
s0 = r.final_state
tries = [("stiffness 1e6", p.with_(max_iter=1_000_000)), ("penalty 1e6", p.with_(preconditioner="penalty", max_iter=1_000_000))]
if len(sys.argv) > 3: tries = [t for t in tries if t[0].startswith(sys.argv[3])]
for name, q in tries:
    t = time.perf_counter()
    res = relax(s0, path[k], q, frame=frame)
    print(name, res.converged, res.flags, res.iterations, "%.3g" % res.unbalanced, res.sigma[0, 1], "%.1f s" % (time.perf_counter() - t), flush=True)
