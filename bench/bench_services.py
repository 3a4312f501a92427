"""Overhead of the distributed path against RVE compute, throughput with 1 and 2 workers, and a
model of throughput with 10–1000 workers.

Tasks: one 256-disk RVE each (k_n = 1e5, k_t = k_n/2, μ = 0.5, a jammed packing relaxed at
F12 = 2e-4), relaxed from its committed state to F12 = 4e-4 (one macro iteration's work),
``--tasks`` of them per call, one Gauss point per task (batch size 1: the worst case for
overhead).  Real zenoh on loopback: a router in this process, ``fe2dem worker`` processes,
the store in a temporary folder.

Measured per task:
* compute — ``relax_s`` reported by the worker (the relaxation alone);
* worker I/O — restore (HDF5 read, checksum; the first call reads every state, later ones
  hit the cache) + trial write; the workers hold trial states in memory (the normal path),
  so the write is measured by one more call with ``persist`` set (what every iteration
  cost before) and, as the server's commit does it once per accepted step, by a
  ``persist`` of the last call's held states;
* the rest — wall time per RVE of a whole call with one worker (two batches in flight, so
  the worker never idles) minus compute and worker I/O: encode/decode, zenoh, scheduling;
* in-process baseline — the same tasks by ``evaluate_points`` in this process.
Throughput: tasks per second of a whole call with 1 and 2 workers.

Whole macro steps (``--steps``, ``--iterations`` per step, ``--step-points`` RVEs in
``--step-batch`` per task: by default 8 tasks, more than the 2 × 2 slots of two workers):
the remote RVE material (:class:`macro_server.rve.remote.RemoteRVEMaterial`) evaluates
``--iterations`` times per step from the committed states and commits the last iteration's
trial states (the workers' ``persist`` and the store's commit), with dispatcher affinity on
and off, 1 and 2 workers; one untimed step first (its first iteration reads the initial
states no worker computed).  Overhead over the step = workers × step wall time / the
relaxations' compute − 1, split into the first iteration, the others and the commit.
Model:
throughput(n) = min(n / t_worker, 1 / t_server), t_worker the per-task time of one worker
(compute + I/O + transport), t_server the server's serial per-task cost, measured with
tiny (16-disk) tasks that keep 2 workers waiting on the server.

    python bench/bench_services.py            # 64 tasks, 1 and 2 workers
    python bench/bench_services.py --quick    # 8 tasks (a smoke run; figure to the temp dir)
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import _common as C

C.single_thread()

import numpy as np  # noqa: E402

from macro_server.distributed.dispatch import DispatchSettings  # noqa: E402
from macro_server.rve.remote import RemoteRVEMaterial  # noqa: E402
from micro_worker.dem.relax import relax  # noqa: E402
from micro_worker.service import wire  # noqa: E402
from micro_worker.service.batch import TangentSettings, evaluate_points  # noqa: E402
from micro_worker.service.store import RVEStore  # noqa: E402
from services.cluster import LocalDeployment  # noqa: E402


def _store(root: Path, n_particles: int, tasks: int) -> tuple[RVEStore, list]:
    """The job "bench" and an identical job "warm" (for warming workers up without filling
    their state caches with the measured job's states)."""
    state, _ = C.packing(n_particles)
    params = C.params()
    start = relax(state, C.shear_F(1), params)
    assert start.converged, start.flags
    other = relax(state, C.shear_F(3), params)  # different content: the cache is by checksum
    for job, initial in (("warm", other.state), ("bench", start.state)):
        store = RVEStore(root / job / "rve")
        store.create([params] * tasks, None, TangentSettings(), [initial] * tasks)
    return store, [params] * tasks


def _call(
    deployment, points: int, batch: int, F, job: str = "bench", persist: bool = False
) -> tuple[float, list, float]:
    """One dispatcher call over ``points`` RVEs in batches of ``batch``; (wall, replies,
    mean server round trip per batch)."""
    disp = deployment.dispatcher
    builders = []
    for a in range(0, points, batch):
        gps = np.arange(a, min(a + batch, points), dtype=np.int64)

        def build(request, gps=gps):
            return wire.encode(
                "solve",
                job=job,
                request=request,
                step=0,
                points=gps,
                F=np.broadcast_to(F, (gps.size, 2, 2)).copy(),
                tangent=False,
                persist=persist,
            )

        builders.append(build)
    before = {w: i.busy_s for w, i in disp.workers.items()}
    t0 = time.perf_counter()
    replies = disp.run(builders)
    wall = time.perf_counter() - t0
    busy = sum(i.busy_s - before.get(w, 0.0) for w, i in disp.workers.items())
    return wall, replies, busy / len(builders)


def _measure(root: Path, workers: int, points: int, batch: int, F, repeats: int) -> dict:
    """Per-point times (batch totals divided by the batch size) and throughput in RVEs/s.
    The first call reads every state from HDF5 (cache misses); later ones hit the workers'
    caches, as the iterations after the first of a macro step do."""
    settings = DispatchSettings(timeout_s=600, max_in_flight=2)
    with LocalDeployment(workers, root, dispatch_settings=settings) as deployment:
        _call(deployment, points, batch, F, job="warm")  # imports, kernels from numba's cache
        rows = []
        for _ in range(repeats + 1):
            wall, replies, round_trip = _call(deployment, points, batch, F)
            assert all(np.all(r["status"] == 0) for r in replies)
            timing = [r["timing"] for r in replies]
            n = [len(r["points"]) for r in replies]
            per = {
                k: sum(t[k] for t in timing) / points
                for k in ("relax_s", "restore_s", "write_s", "wall_s")
            }
            rows.append(
                {
                    "wall_s": wall,
                    "throughput": points / wall,
                    **per,
                    "round_trip_per_point_s": round_trip * len(n) / points,
                    "cache_misses": sum(r["cache_misses"] for r in replies),
                }
            )
        # the commit's write: the held trial states of the last call, one persist per worker
        held = {}
        for r in replies:
            held.setdefault(r["worker"], []).append(r["request"])
        t0 = time.perf_counter()
        answers = deployment.dispatcher.ask(
            [(w, wire.encode("persist", job="bench", requests=reqs)) for w, reqs in held.items()]
        )
        persist_s = time.perf_counter() - t0
        assert all(o == "ok" and not m["missing"] for o, m in answers), answers
        wall, replies, _ = _call(deployment, points, batch, F, persist=True)
        write_each = {
            "throughput": points / wall,
            "write_s": sum(r["timing"]["write_s"] for r in replies) / points,
            "relax_s": sum(r["timing"]["relax_s"] for r in replies) / points,
        }
        write_each["overhead_fraction"] = workers * wall / points / write_each["relax_s"] - 1.0
        cold, warm = rows[0], rows[1:]  # cold: every state read from HDF5 (cache misses)
        assert (
            cold["cache_misses"] == points
        )  # (later calls: hits, unless another worker gets the point)
        best = max(warm, key=lambda r: r["throughput"])
        for row in (cold, best):
            # end to end: wall time per RVE of the whole call against the relaxation alone
            # (with one worker and two batches in flight the worker is never idle, so the
            # difference is what encoding, transport, scheduling and HDF5 add)
            row["per_point_s"] = 1.0 / row["throughput"]
            row["overhead_fraction"] = workers * row["per_point_s"] / row["relax_s"] - 1.0
        return {
            "workers": workers,
            "points": points,
            "batch": batch,
            "cold": cold,
            "best": best,
            "runs": rows,
            "write_each_iteration": write_each,
            "commit_persist_per_point_s": persist_s / points,
        }


def _step_F(step: int, iteration: int, iterations: int, points: int) -> np.ndarray:
    """F of one macro iteration: step ``step`` ends at F12 = (2 + step) Δγ; the iterations
    before the last approach it (an iteration's correction of 1 % of the increment each)."""
    F = C.shear_F(2 + step)
    F[0, 1] -= 0.01 * C.DGAMMA * (iterations - 1 - iteration)
    return np.broadcast_to(F, (points, 2, 2)).copy()


def _measure_steps(
    root: Path, workers: int, points: int, batch: int, affinity: bool, steps: int, iterations: int
) -> dict:
    """Whole macro steps through the remote RVE material (see the module docstring)."""
    job = f"steps-{workers}-{'aff' if affinity else 'any'}"
    state, _ = C.packing(256)
    params = C.params()
    start = relax(state, C.shear_F(1), params)
    store = RVEStore(root / job / "rve")
    store.create([params] * points, None, TangentSettings(), [start.state] * points)
    settings = DispatchSettings(timeout_s=600, max_in_flight=2, affinity=affinity)
    with LocalDeployment(workers, root, dispatch_settings=settings) as deployment:
        disp = deployment.dispatcher
        _call(deployment, 8, 1, C.shear_F(2), job="warm")  # imports, numba's cache, all workers
        calls = []
        run = disp.run

        def recorded(builders, *args, **kw):  # keep every call's replies (their timings)
            replies = run(builders, *args, **kw)
            calls.append(replies)
            return replies

        disp.run = recorded
        material = RemoteRVEMaterial(store, job, disp, points, [params] * points, batch)
        states = material.initial_states(points)
        rows = []
        for step in range(steps + 1):  # step 0: untimed (cold reads of the initial states)
            first_call = len(calls)
            stats_before = {k: v for k, v in vars(disp.stats).items() if isinstance(v, int)}
            t0 = time.perf_counter()
            walls = []
            for it in range(iterations):
                t = time.perf_counter()
                response = material.evaluate(
                    _step_F(step, it, iterations, points), states, need_tangent=False
                )
                walls.append(time.perf_counter() - t)
                assert np.all(response.status == 0), response.status
            t = time.perf_counter()
            states = material.commit(response.trial_states)
            commit_s = time.perf_counter() - t
            step_s = time.perf_counter() - t0
            replies = [r for c in calls[first_call:] for r in c]  # (a recompute included)
            per_iteration = [sum(r["timing"]["relax_s"] for r in c) for c in calls[first_call:]]
            relax_s = sum(per_iteration)
            first = calls[first_call]
            rows.append(
                {
                    "step": step,
                    "wall_s": step_s,
                    "relax_s": relax_s,
                    "iteration_wall_s": walls,
                    "commit_s": commit_s,
                    "overhead_fraction": workers * step_s / relax_s - 1.0,
                    # the parts add up to overhead_fraction: (workers × wall − compute)
                    # of each part over the step's compute
                    "first_iteration_overhead": (workers * walls[0] - per_iteration[0]) / relax_s,
                    "other_iterations_overhead": (
                        workers * sum(walls[1:]) - sum(per_iteration[1:iterations])
                    )
                    / relax_s,
                    "commit_overhead": workers * commit_s / relax_s,
                    "first_iteration_cache_misses": sum(r["cache_misses"] for r in first),
                    "cache_misses": sum(r["cache_misses"] for r in replies),
                    "first_iteration_restore_s": sum(r["timing"]["restore_s"] for r in first),
                    "sends": {k: getattr(disp.stats, k) - stats_before[k] for k in stats_before},
                }
            )
    timed = rows[1:]
    median = float(np.median([r["overhead_fraction"] for r in timed]))
    return {
        "workers": workers,
        "affinity": affinity,
        "points": points,
        "batch": batch,
        "iterations_per_step": iterations,
        "steps": rows,
        "median_overhead_fraction": median,
        "median_step_wall_s": float(np.median([r["wall_s"] for r in timed])),
        "best_step_wall_s": min(r["wall_s"] for r in timed),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--points", type=int, default=128, help="RVEs per call")
    ap.add_argument("--batches", default="1,8,32", help="points per task, comma-separated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=4, help="timed macro steps (whole-step part)")
    ap.add_argument("--iterations", type=int, default=4, help="macro iterations per step")
    ap.add_argument("--step-batch", type=int, default=32, help="RVEs per task in the steps")
    ap.add_argument("--step-points", type=int, default=256, help="RVEs (Gauss points) in the steps")
    ap.add_argument("--only-steps", action="store_true", help="skip the per-call measurements")
    args = ap.parse_args()
    for name in ("points", "steps", "iterations", "step_batch", "step_points", "repeats"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} = {getattr(args, name)}: must be >= 1")
    tasks = 8 if args.quick else args.points
    batches = [1, 8] if args.quick else [int(b) for b in args.batches.split(",")]
    repeats = 1 if args.quick else args.repeats
    F = C.shear_F(2)
    out = {"machine": C.machine(), "tasks": tasks, "particles": 256}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        store, params = _store(root, 256, tasks)
        # in-process baseline: the same relaxations, serial, no transport and no files
        states = store.read_committed(0, range(tasks))
        t0 = time.perf_counter()
        evaluate_points(
            states, np.broadcast_to(F, (tasks, 2, 2)), params, None, False, TangentSettings()
        )
        out["in_process_per_task_s"] = (time.perf_counter() - t0) / tasks
        steps, iterations = (1, 2) if args.quick else (args.steps, args.iterations)
        step_points = 8 if args.quick else args.step_points
        step_batch = min(args.step_batch, step_points)
        out["whole_steps"] = {
            f"{w} workers, affinity {'on' if a else 'off'}": _measure_steps(
                root, w, step_points, step_batch, a, steps, iterations
            )
            for w in (1, 2)
            for a in (True, False)
        }
        out["whole_steps_summary"] = _steps_summary(out["whole_steps"])
        if args.only_steps:
            C.emit(out)
            return
        out["batches"] = {}
        for batch in batches:
            out["batches"][batch] = {w: _measure(root, w, tasks, batch, F, repeats) for w in (1, 2)}
        # the server's serial cost per task: tiny (16-disk) RVEs, one per task, two workers
        tiny_root = root / "tiny"
        _store(tiny_root, 16, 4 * tasks)
        out["tiny_tasks_two_workers"] = _measure(tiny_root, 2, 4 * tasks, 1, F, repeats)
    t_server = 1.0 / out["tiny_tasks_two_workers"]["best"]["throughput"]
    out["summary"] = {}
    for batch, by_workers in out["batches"].items():
        one, two = by_workers[1]["best"], by_workers[2]["best"]
        t_worker = one["per_point_s"]
        out["summary"][batch] = {
            "compute_per_point_s": one["relax_s"],
            "overhead_fraction_warm": one["overhead_fraction"],
            "overhead_fraction_cold": by_workers[1]["cold"]["overhead_fraction"],
            "overhead_fraction_writing_each_iteration": by_workers[1]["write_each_iteration"][
                "overhead_fraction"
            ],
            "write_per_point_s": by_workers[1]["write_each_iteration"]["write_s"],
            "commit_persist_per_point_s": by_workers[1]["commit_persist_per_point_s"],
            "speedup_two_workers": two["throughput"] / one["throughput"],
            "model_throughput": {
                n: min(n / t_worker, batch / t_server) for n in (1, 2, 10, 100, 1000)
            },
            "workers_at_server_limit": batch * t_worker / t_server,
        }
    out["t_server_per_task_s"] = t_server
    _figure(out, C.figure_path("bench_services.png", args.quick))
    C.emit(out)


def _steps_summary(whole: dict) -> dict:
    """Per configuration: median overhead over a step and its parts; speed-ups of 2 workers."""
    summary = {}
    for name, m in whole.items():
        timed = m["steps"][1:]
        summary[name] = {
            k: float(np.median([r[k] for r in timed]))
            for k in (
                "overhead_fraction",
                "first_iteration_overhead",
                "other_iterations_overhead",
                "commit_overhead",
                "first_iteration_cache_misses",
            )
        }
        summary[name]["median_step_wall_s"] = m["median_step_wall_s"]
    for a in ("on", "off"):
        one = whole[f"1 workers, affinity {a}"]["median_step_wall_s"]
        two = whole[f"2 workers, affinity {a}"]["median_step_wall_s"]
        summary[f"speedup_two_workers_affinity_{a}"] = one / two
    return summary


def _figure(out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    batches = list(out["batches"])
    labels = ["relax (compute)", "HDF5 read", "HDF5 write", "encode, transport, scheduling"]
    bottom = np.zeros(len(batches))
    for k, label in enumerate(labels):
        values = []
        for b in batches:
            row = out["batches"][b][1]["cold"]
            rest = row["per_point_s"] - row["relax_s"] - row["restore_s"] - row["write_s"]
            values.append(1e3 * [row["relax_s"], row["restore_s"], row["write_s"], rest][k])
        ax1.bar(range(len(batches)), values, bottom=bottom, label=label)
        bottom += np.array(values)
    ax1.set_xticks(range(len(batches)), [f"{b} per task" for b in batches])
    ax1.set_ylabel("ms per RVE (256 disks, 1 worker, cold cache)")
    ax1.legend(fontsize=8)
    for b in batches:
        model = out["summary"][b]["model_throughput"]
        ns = np.array(sorted(model))
        (line,) = ax2.loglog(ns, [model[n] for n in ns], "--", label=f"model, {b} per task")
        ax2.loglog(
            [1, 2],
            [out["batches"][b][w]["best"]["throughput"] for w in (1, 2)],
            "o",
            color=line.get_color(),
            label=f"measured, {b} per task",
        )
    ax2.set_xlabel("workers")
    ax2.set_ylabel("RVEs per second")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
