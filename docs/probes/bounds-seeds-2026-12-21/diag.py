import sys, json
sys.path.insert(0, "bench"); sys.path.insert(0, ".")  # run from the repository root
import _common as C
C.single_thread()
from bench_bounds_seeds import cli_args
from services.cli.rve import _setup
from services.studies import run_constraint
seed = int(sys.argv[1]); pc = sys.argv[2] if len(sys.argv) > 2 else "stiffness"
args = cli_args(seed, 0.05, 100, pc)
params, path, state, origin = _setup(args)
data, res = run_constraint(state, path, params, "S", 100.0, 4)
out = {k: data[k] for k in ("gamma", "contacts", "iterations", "unbalanced", "constraint_violation", "substeps", "status", "message")}
out["sigma12"] = [s[0][1] for s in data["sigma"]]
out["p"] = [-(s[0][0] + s[1][1]) / 2 for s in data["sigma"]]
json.dump(out, open(f"/tmp/hseeds_diag/S_{seed}_{pc}.json", "w"))
print(seed, data["status"], data["message"])
