"""Trajectory sweep on the demo phantom: in one process, on a local process pool, on Dask.

Issue 18 target: 1,000 candidate trajectories on the demo phantom (``PhantomSpec()``, the
scan the app creates at start-up, 0.05 mm voxels, ~2.6 M points) in <= 2 s on 2 cores, and
the Dask run identical to the local one. The pool and the cluster are started, and the index
opened in every worker, before the timed run (a server keeps its pool); the cold start is
printed apart. Each run's candidates are compared field by field with the in-process run.

For the pool and the cluster, every chunk is timed inside its worker (``_traced_call``): per
worker, the CPU time of its chunks, the wall time they took (CPU / wall below 1: the worker
waited for a core that another process held), the idle time between them, the start latency
(first chunk's start after the first submit), minor page faults and the size of the pickled
results. ``--repeat R`` interleaves R rounds of the three runs.

Run: ``python bench/bench_sweep.py [--n 1000] [--workers 2] [--repeat 1] [--no-dask]
[--no-serial]``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import pickle
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from pathlib import Path
from typing import Any

from app.compute import ComputePool
from app.sweeps import DASK_WORKER_ENVIRON, chunk_size_for
from services.geometry import ScrewPath
from services.path import CloudIndex
from services.phantom import PhantomSpec, make_phantom
from services.scan import volume_to_cloud
from services.sweep import SweepResult, evaluate_path, load_index_files, sweep, write_index_files

_ENV_KEY = "distributed.nanny.pre-spawn-environ"
DASK_WORKER_ENV = {f"{_ENV_KEY}.{k}": v for k, v in DASK_WORKER_ENVIRON.items()}
"""Dask's nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536``; setting it also
fixes glibc's mmap threshold at 128 kB, so every array above that (a candidate's per-point
buffers, ~2 MB each) is a fresh ``mmap`` whose pages fault in again and a ``munmap`` on
free: ~1,100 page faults and ~2 ms of CPU per candidate. ``app.sweeps.DASK_WORKER_ENVIRON``
trims only above 128 MB and maps only above 32 MB (glibc's largest threshold)."""


def _warm(directory: str, entry: tuple[float, ...], target: tuple[float, ...]) -> int:
    """Load the compiled kernels (what a server's pool initializer does), open the index
    (what the first chunk would do) and simulate the plan on it a few times (what the
    server's first sweep or simulation does: the kernels' variants for the memory-mapped
    arrays, the worker's malloc settling on its buffers' sizes); return the pid."""
    from services import force
    from services.sweep import IndexFiles, SimulationOptions

    if hasattr(force, "warm_up"):  # absent before issue 18's numba round
        force.warm_up()
    index = load_index_files(IndexFiles(directory))
    path = ScrewPath((entry[0], entry[1], entry[2]), (target[0], target[1], target[2]))
    for _ in range(3):
        evaluate_path(index, path, SimulationOptions())
    return os.getpid()


def _traced_call(fn: Callable[..., Any], *args: Any) -> tuple[Any, dict[str, Any]]:
    """Run ``fn(*args)`` in a worker and say what it cost there (monotonic clock: one machine)."""
    t0, c0 = time.perf_counter(), time.process_time()
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    out = fn(*args)
    t1, c1 = time.perf_counter(), time.process_time()
    ru = resource.getrusage(resource.RUSAGE_SELF)
    info = {
        "pid": os.getpid(),
        "nice": os.nice(0),
        "t0": t0,
        "t1": t1,
        "cpu": c1 - c0,
        "minflt": ru.ru_minflt - f0,
        "n": len(out) if isinstance(out, list) else 0,
        "bytes": len(pickle.dumps(out)),
    }
    return out, info


class _Traced(Executor):
    """Submits each task through :func:`_traced_call` and keeps the workers' records."""

    def __init__(self, inner: Executor) -> None:
        self.inner = inner
        self.records: list[dict[str, Any]] = []
        self.first_submit: float | None = None

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        assert not kwargs
        if self.first_submit is None:
            self.first_submit = time.perf_counter()
        inner = self.inner.submit(_traced_call, fn, *args)
        out: Future[Any] = Future()

        def done(f: Any) -> None:
            try:
                result, info = f.result()
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting caller
                out.set_exception(exc)
                return
            self.records.append(info)
            out.set_result(result)

        inner.add_done_callback(done)
        return out

    def report(self, end: float) -> None:
        by_pid: dict[int, list[dict[str, Any]]] = {}
        for r in self.records:
            if not r["n"]:  # the plan's own simulation (sweep's first task), not a chunk
                print(
                    f"  the plan's simulation (before the chunks): {1e3 * (r['t1'] - r['t0']):.1f}"
                    f" ms in worker {r['pid']}"
                )
                continue
            by_pid.setdefault(r["pid"], []).append(r)
        t_sub = self.first_submit or 0.0
        for pid, rs in sorted(by_pid.items()):
            n = sum(r["n"] for r in rs)
            busy = sum(r["t1"] - r["t0"] for r in rs)
            cpu = sum(r["cpu"] for r in rs)
            first, last = min(r["t0"] for r in rs), max(r["t1"] for r in rs)
            faults, kb = sum(r["minflt"] for r in rs), sum(r["bytes"] for r in rs) / 1e3
            print(
                f"  worker {pid} (nice {rs[0]['nice']}): {len(rs)} chunks, {n} candidates, "
                f"CPU {cpu:.2f} s ({1e3 * cpu / max(n, 1):.2f} ms/candidate), busy {busy:.2f} s "
                f"(CPU/wall {cpu / busy if busy else 0:.2f}), idle between chunks "
                f"{last - first - busy:.3f} s, start latency {1e3 * (first - t_sub):.0f} ms, "
                f"done {end - last:.3f} s before the end, minor faults "
                f"{faults}, results {kb:.0f} kB"
            )
        ranked = sorted((r for r in self.records if r["n"]), key=lambda r: r["t0"])
        firsts: dict[int, dict[str, Any]] = {}
        for r in ranked:
            firsts.setdefault(r["pid"], r)
        print(
            "  first chunk of each worker: "
            + ", ".join(
                f"{1e3 * r['cpu'] / max(r['n'], 1):.2f} ms/candidate, {r['minflt']} faults"
                for r in firsts.values()
            )
        )


def _timed(label: str, run, n: int) -> SweepResult:  # type: ignore[no-untyped-def]
    t, c = time.perf_counter(), time.process_time()
    res = run()
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    print(
        f"{label:<34} {dt:7.2f} s  {1e3 * dt / n:6.2f} ms/candidate  "
        f"load {os.getloadavg()[0]:.2f}  "
        f"(this process's CPU {1e3 * cpu / n:6.2f} ms/candidate)  "
        f"feasible {res.n_feasible}/{len(res.candidates)}"
    )
    return res


def _warm_pool(pool: Executor, workers: int, *args: Any) -> None:
    pids: set[int] = set()
    while len(pids) < workers:
        pids |= {f.result() for f in [pool.submit(_warm, *args) for _ in range(4 * workers)]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000, help="candidates (default 1000)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=0, help="chunk size (default: as app.sweeps)")
    ap.add_argument("--repeat", type=int, default=1, help="interleaved rounds")
    ap.add_argument("--nice", type=int, default=0, help="the pool workers' niceness")
    ap.add_argument(
        "--dask-default-malloc",
        action="store_true",
        help="keep Dask's MALLOC_TRIM_THRESHOLD_=65536 in its workers (see DASK_WORKER_ENV)",
    )
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--no-serial", action="store_true", help="skip the one-process run")
    args = ap.parse_args()
    print(f"cores: {os.cpu_count()}; load average {os.getloadavg()}")
    from services import force

    if hasattr(force, "warm_up"):
        t = time.perf_counter()
        force.warm_up()
        print(f"warm_up {time.perf_counter() - t:.2f} s")
    ph = make_phantom(PhantomSpec())
    index = CloudIndex(volume_to_cloud(ph.volume))
    path = ph.default_path()
    print(f"demo phantom: {index.n_points / 1e6:.2f} M points; plan {path.length_mm:.1f} mm")

    # one candidate's cost, split
    sims, preds = [], []
    from services.prediction import predict_switch_positions
    from services.sweep import SimulationOptions

    opts = SimulationOptions()
    for _ in range(15):
        t = time.perf_counter()
        r = force.simulate(index, path)
        t1 = time.perf_counter()
        predict_switch_positions(r, settings=opts.recognizer)
        t2 = time.perf_counter()
        sims.append(t1 - t)
        preds.append(t2 - t1)
    evaluate_path(index, path, opts)
    print(
        f"one candidate: simulate {1e3 * statistics.median(sims):.2f} ms, "
        f"predict {1e3 * statistics.median(preds):.2f} ms (p50)"
    )
    chunk = args.chunk or chunk_size_for(args.n, args.workers)  # as a server's sweep
    kw = {"radius_mm": 2.0, "cone_deg": 10.0, "n_candidates": args.n, "chunk_size": chunk}
    print(f"chunk size {chunk}; pool niceness {args.nice}")
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        files = write_index_files(index, Path(tmp) / "index")
        t = time.perf_counter()
        # the server's pool (app.compute.ComputePool): forkserver workers on pipes of their own,
        # one BLAS thread, the server's niceness with --nice 10
        compute = ComputePool(workers=args.workers, nice=args.nice)
        compute.start()
        stack.callback(compute.close)
        pool = compute.executor()
        _warm_pool(pool, args.workers, files.directory, path.entry_mm, path.target_mm)
        print(f"process pool cold start ({args.workers} workers): {time.perf_counter() - t:.2f} s")
        if not args.no_dask:
            import dask  # the optional extra "cluster"
            import distributed

            if not args.dask_default_malloc:
                stack.enter_context(dask.config.set(DASK_WORKER_ENV))
        ref: SweepResult | None = None
        for round_ in range(args.repeat):
            print(f"-- round {round_ + 1}/{args.repeat}")
            if not args.no_serial:
                serial = _timed("in one process", lambda: sweep(index, path, **kw), args.n)
                if ref is not None:
                    print(f"  identical to the first run: {serial == ref}")
                ref = ref or serial
            traced = _Traced(pool)
            pooled = _timed(
                f"process pool, {args.workers} workers",
                lambda: sweep(files, path, executor=traced, **kw),  # noqa: B023
                args.n,
            )
            traced.report(time.perf_counter())
            if ref is not None:
                print(f"  identical to the first run: {pooled == ref}")
            ref = ref or pooled
            if not args.no_dask:
                # started for this run only: an idle cluster's scheduler (in this process)
                # and workers would take CPU from the runs before it
                print(f"Dask workers' environment: {dask.config.get(_ENV_KEY)}")
                t = time.perf_counter()
                with (
                    distributed.LocalCluster(
                        n_workers=args.workers,
                        threads_per_worker=1,
                        processes=True,
                        dashboard_address=None,
                    ) as cluster,
                    distributed.Client(cluster) as client,
                ):
                    client.run(_warm, files.directory, path.entry_mm, path.target_mm)
                    print(f"Dask LocalCluster cold start: {time.perf_counter() - t:.2f} s")
                    traced = _Traced(client.get_executor())
                    on_dask = _timed(
                        f"Dask LocalCluster, {args.workers} workers",
                        lambda: sweep(files, path, executor=traced, **kw),  # noqa: B023
                        args.n,
                    )
                    traced.report(time.perf_counter())
                print(f"  identical to the first run: {on_dask == ref}")
        assert ref is not None
        best = ref.best
        if best is not None:
            print(
                f"best: #{best.number} offset {best.offset_norm_mm:.2f} mm tilt "
                f"{best.tilt_deg:.1f} deg purchase {best.cortical_purchase_mm:.2f} mm "
                f"margin {best.margin_to_far_surface_mm:.2f} mm; plan purchase "
                f"{ref.candidates[0].cortical_purchase_mm:.2f} mm"
            )
            # the best, simulated as a plan of its own, has the same figures
            alone = sweep(
                index,
                ScrewPath(best.entry_mm, best.target_mm),
                radius_mm=0.0,
                cone_deg=0.0,
                n_candidates=1,
            ).candidates[0]
            same = dataclasses.replace(alone, number=best.number) == dataclasses.replace(
                best,
                offset_mm=alone.offset_mm,
                tilt_deg=alone.tilt_deg,
                tilt_azimuth_deg=alone.tilt_azimuth_deg,
            )
            print(f"  the best simulated alone as a plan gives the same figures: {same}")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
