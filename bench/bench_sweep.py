"""Trajectory sweep on the demo phantom: in one process, on a local process pool, on Dask.

Issue 18 target: 1,000 candidate trajectories on the demo phantom (``PhantomSpec()``, the
scan the app creates at start-up, 0.05 mm voxels, ~2.6 M points) in <= 2 s on 2 cores, and
the Dask run identical to the local one. The pool and the cluster are started, and the index
opened in every worker, before the timed run (a server keeps its pool); the cold start is
printed apart. Each run's candidates are compared field by field with the in-process run.

Run: ``python bench/bench_sweep.py [--n 1000] [--workers 2] [--no-dask] [--no-serial]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from concurrent.futures import Executor
from pathlib import Path

from app.sweeps import start_pool
from services.path import CloudIndex
from services.phantom import PhantomSpec, make_phantom
from services.scan import volume_to_cloud
from services.sweep import SweepResult, evaluate_path, load_index_files, sweep, write_index_files


def _warm(directory: str) -> int:
    """Open the index in a worker (what the first chunk would do), load the compiled kernels
    (what a server's pool initializer does) and return the pid."""
    from services import force
    from services.sweep import IndexFiles

    if hasattr(force, "warm_up"):  # absent before issue 18's numba round
        force.warm_up()
    load_index_files(IndexFiles(directory))
    return os.getpid()


def _timed(label: str, run, n: int) -> SweepResult:  # type: ignore[no-untyped-def]
    t, c = time.perf_counter(), time.process_time()
    res = run()
    dt, cpu = time.perf_counter() - t, time.process_time() - c
    print(
        f"{label:<34} {dt:7.2f} s  {1e3 * dt / n:6.2f} ms/candidate  "
        f"(this process's CPU {1e3 * cpu / n:6.2f} ms/candidate)  "
        f"feasible {res.n_feasible}/{len(res.candidates)}"
    )
    return res


def _warm_pool(pool: Executor, directory: str, workers: int) -> None:
    pids: set[int] = set()
    while len(pids) < workers:
        pids |= {f.result() for f in [pool.submit(_warm, directory) for _ in range(4 * workers)]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000, help="candidates (default 1000)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=25)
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
    kw = {"radius_mm": 2.0, "cone_deg": 10.0, "n_candidates": args.n, "chunk_size": args.chunk}
    with tempfile.TemporaryDirectory() as tmp:
        files = write_index_files(index, Path(tmp) / "index")
        ref = None
        if not args.no_serial:
            ref = _timed("in one process", lambda: sweep(index, path, **kw), args.n)

        t = time.perf_counter()
        with start_pool(args.workers) as pool:  # the server's pool: forkserver, 1 BLAS thread
            _warm_pool(pool, files.directory, args.workers)
            print(
                f"process pool cold start ({args.workers} workers): {time.perf_counter() - t:.2f} s"
            )
            pooled = _timed(
                f"process pool, {args.workers} workers",
                lambda: sweep(files, path, executor=pool, **kw),
                args.n,
            )
        if ref is not None:
            print(f"  identical to one process: {pooled == ref}")
        ref = ref or pooled

        if not args.no_dask:
            import distributed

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
                client.run(_warm, files.directory)
                print(f"Dask LocalCluster cold start: {time.perf_counter() - t:.2f} s")
                on_dask = _timed(
                    f"Dask LocalCluster, {args.workers} workers",
                    lambda: sweep(files, path, executor=client.get_executor(), **kw),
                    args.n,
                )
            print(f"  identical to the local run: {on_dask == ref}")
        best = ref.best
        if best is not None:
            print(
                f"best: #{best.number} offset {best.offset_norm_mm:.2f} mm tilt "
                f"{best.tilt_deg:.1f} deg purchase {best.cortical_purchase_mm:.2f} mm "
                f"margin {best.margin_to_far_surface_mm:.2f} mm; plan purchase "
                f"{ref.candidates[0].cortical_purchase_mm:.2f} mm"
            )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
