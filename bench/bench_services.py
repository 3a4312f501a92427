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
Throughput: tasks per second of a whole call with 1 and 2 workers.  Model:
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


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--points", type=int, default=128, help="RVEs per call")
    ap.add_argument("--batches", default="1,8,32", help="points per task, comma-separated")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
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
