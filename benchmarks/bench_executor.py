"""What the execution layer costs before any solving: the forked pool of bip_opt.jobs.run_jobs
against a local Dask cluster (bip_opt.jobs.cluster.DaskCluster), on two workers (JSON, several
runs, medians).

    python benchmarks/bench_executor.py [--runs 5] [--workers 2] [--out FILE]

Each run times, from the call to the last result, two trivial jobs (each returns its process
id) through each backend:

* ``fork``: ``run_jobs`` forks its workers and collects the results through pipes;
* ``dask``: a new LocalCluster and its client (the sweep's ``DaskCluster``, with the worker
  set-up that builds the model in each worker, as the sweep does), the two tasks, then
  ``close``.

The cost that decides whether the walk's phases should go through Dask is the start-up
against the solve: a cyclic step takes about 10 s in one process (benchmarks/results/
walk_cyclic_interleaved.json).  The two backends run interleaved in each run.
"""

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path


def _pid(job, say):
    return os.getpid()


def _task(_):
    return os.getpid()


def time_fork(workers: int) -> float:
    from bip_opt.jobs import run_jobs

    t0 = time.perf_counter()
    pids = run_jobs(_pid, range(workers), workers)
    dt = time.perf_counter() - t0
    assert len(set(pids)) == workers and os.getpid() not in pids, pids
    return dt


def time_dask(workers: int) -> float:
    from bip_opt.gait.sweep import worker_model
    from bip_opt.jobs.cluster import DaskCluster

    t0 = time.perf_counter()
    with DaskCluster(workers, setup=worker_model) as cluster:
        futs = [cluster.client.submit(_task, k, pure=False) for k in range(workers)]
        pids = [f.result() for f in futs]
    dt = time.perf_counter() - t0
    assert os.getpid() not in pids, pids
    return dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/executor_startup.json")
    a = ap.parse_args()
    runs = []
    for k in range(a.runs):
        fork = time_fork(a.workers)
        dask = time_dask(a.workers)
        runs.append({"fork_seconds": fork, "dask_seconds": dask})
        print(f"run {k + 1}: fork {fork:.3f} s, dask {dask:.3f} s", flush=True)
    import dask as dask_mod
    import distributed

    out = {
        "what": "seconds from the call to the last result of two trivial jobs, forked pool (bip_opt.jobs.run_jobs) "
                "against a new local Dask cluster (bip_opt.jobs.cluster.DaskCluster with the sweep's worker set-up, "
                "close included); interleaved runs, medians",
        "command": f"python benchmarks/bench_executor.py --runs {a.runs} --workers {a.workers}",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                    "dask": dask_mod.__version__, "distributed": distributed.__version__},
        "workers": a.workers,
        "runs": runs,
        "median_fork_seconds": statistics.median(r["fork_seconds"] for r in runs),
        "median_dask_seconds": statistics.median(r["dask_seconds"] for r in runs),
    }
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"medians: fork {out['median_fork_seconds']:.3f} s, dask {out['median_dask_seconds']:.3f} s -> {a.out}")


if __name__ == "__main__":
    main()
