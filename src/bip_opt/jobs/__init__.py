"""Where solves run: the one execution layer of bip_opt.

Two backends share one set of guarantees.

* :func:`run_jobs` runs jobs in forked processes of this machine. The walk, the step and
  the transition optimization use it, through :func:`bip_opt.gait.sequence.solve_jobs`.
  Starting a worker costs milliseconds. A Dask cluster costs seconds
  (``benchmarks/results/executor_startup.json``), against a cyclic step of about 10 s.
* :class:`bip_opt.jobs.cluster.DaskCluster` is a client of a new local cluster or of any Dask scheduler. The sweep
  uses it: its points are independent tasks, its workers may sit on other machines, and Dask
  re-runs the task of a worker that dies.

The guarantees, both backends:

* **One BLAS thread per solve.** :func:`blas_threads` is held around every phase solve
  (:func:`bip_opt.gait.phase.solve_phase`), and a local Dask worker runs one task at a time.
  The solver's linear algebra is many small matrices: more threads only slow it down, and
  several processes would oversubscribe the cores.
* **Ctrl-C.** A Ctrl-C in the terminal reaches the whole process group, so the workers ignore
  SIGINT (:func:`ignore_sigint`) and the parent decides. It stops every worker at once and
  raises :class:`KeyboardInterrupt`; SIGTERM does the same (:func:`bip_opt.io.signals_deferred`
  guards the clean-up).
* **Worker death.** A forked worker dies with its parent (Linux ``PR_SET_PDEATHSIG``). A
  worker that dies in a job makes :func:`run_jobs` raise, naming the job and the exit code.
  A Dask worker that dies loses only its task, which the scheduler runs again elsewhere.
"""

from __future__ import annotations

import contextlib


# --------------------------------------------------------------------------------------
# the guarantees
# --------------------------------------------------------------------------------------


def blas_threads(n: int | None):
    """A context in which BLAS uses at most ``n`` threads (threadpoolctl); ``None`` leaves
    them as they are."""
    if n is None:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n)


def ignore_sigint() -> None:
    """In a worker process: ignore SIGINT.  A Ctrl-C in the terminal reaches the whole
    process group, and the parent (or the sweep's client) decides what it stops.  Only the
    main thread may set a handler: elsewhere this does nothing."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def die_with_parent(parent_pid: int) -> None:
    """Ask Linux to send this process SIGTERM when its parent dies (prctl PR_SET_PDEATHSIG);
    exit at once if the parent died before the request."""
    import ctypes
    import os
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's clean-up still stops us
        return
    if os.getppid() != parent_pid:
        os._exit(1)


from .fork import SpareJobs, run_jobs  # noqa: E402  (after the guarantees it uses)

__all__ = ["SpareJobs", "blas_threads", "die_with_parent", "ignore_sigint", "run_jobs"]
