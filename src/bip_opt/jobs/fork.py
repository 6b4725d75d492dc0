"""Jobs in forked processes of this machine (:func:`run_jobs`): the walk, the step and the
transition optimization."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from ..errors import BipOptError


# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SpareJobs:
    """Jobs for workers that a batch would leave idle (:func:`run_jobs`).

    ``make()`` gives the jobs. It is called once, in this process, when a worker is first
    idle with the batch's own queue empty (after ``meanwhile``). The spare jobs then start,
    shortest first, whenever a worker is idle and none of the batch's own jobs is waiting.
    Each one that finishes before the batch's own jobs is passed to ``done(k, result)``,
    ``k`` its index in ``make()``'s list. An error in a spare job is dropped: whoever needs
    that result later meets the error in its own batch. The spare jobs still running when the
    batch's own jobs are done are stopped, so they never delay the batch by more than the time
    a worker takes to be stopped.
    """

    make: Callable[[], list]
    done: Callable[[int, object], None]


def run_jobs(fn: Callable, jobs, workers: int = 1, *, progress=None, name: Callable = str,
             order: Callable | None = None, meanwhile: Callable | None = None,
             spare: SpareJobs | None = None) -> list:
    """``[fn(job, say) for job in jobs]``, in at most ``workers`` forked processes.

    Parameters
    ----------
    fn : callable(job, say) -> object
        The work. ``say(text)`` reports progress. In a worker it prints to stderr unless
        ``progress`` is None. The result must be picklable: it crosses a pipe.
    jobs : iterable
    workers : int
        With 1, or a single job and no ``spare``, everything runs in this process.
    progress : callable(str), optional
        Where this process's ``say`` goes.
    name : callable(job) -> str
        The job's name in error messages.
    order : callable(job) -> sort key, optional
        Start order: the smallest key first. The longest jobs should start first, so that the
        workers finish closer together. Results are in ``jobs`` order whatever the start order.
    meanwhile : callable(), optional
        Run once in this process, as soon as a worker is idle with nothing left to start (or
        at the end): the caller's own work that does not need the results. In one process it
        runs before the jobs.
    spare : SpareJobs, optional
        Work for the workers the batch leaves idle; not in one process.

    Returns
    -------
    list
        The results, in ``jobs`` order.

    Raises
    ------
    BipOptError
        A job raised a BipOptError (bad input): its name, then its message.
    RuntimeError
        A job raised anything else or its worker died: its name, the error and the traceback.
    KeyboardInterrupt
        Ctrl-C (or SIGTERM, through :func:`bip_opt.io.signals_deferred`). The queued jobs are
        dropped and the running workers terminated before the exception goes on.
    """
    jobs = list(jobs)
    if workers > 1 and (len(jobs) > 1 or spare is not None):
        return _run_forked(fn, jobs, workers, progress is None, name, order, meanwhile, spare)
    say = progress or (lambda msg: None)
    if meanwhile is not None:
        meanwhile()
    return [fn(job, say) for job in jobs]


def _child(conn, parent_pid: int, fn, job, quiet: bool) -> None:
    """Body of a forked worker: run one job and send its outcome through ``conn``."""
    import sys
    import traceback

    import signal

    from . import die_with_parent, ignore_sigint

    ignore_sigint()
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent stops a worker with SIGTERM
    die_with_parent(parent_pid)
    t0 = time.perf_counter()

    def say(msg):
        if not quiet:
            print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    try:
        conn.send(("ok", fn(job, say)))
    except BaseException as exc:  # sent to the parent, which stops the run
        conn.send(("error", isinstance(exc, BipOptError), type(exc).__name__, str(exc), traceback.format_exc()))
    finally:
        conn.close()


def _run_forked(fn, jobs, workers, quiet, name, order, meanwhile, spare) -> list:
    import multiprocessing as mp
    import os
    from multiprocessing.connection import wait

    from ..io import signals_deferred

    ctx = mp.get_context("fork")
    key = (lambda item: order(item[1])) if order is not None else (lambda item: 0)
    queue = sorted(enumerate(jobs), key=key)
    spare_queue = None if spare is not None else []
    running = {}  # connection -> (process, index, spare)
    results = [None] * len(jobs)

    def start(i, job, is_spare):
        recv, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_child, args=(send, os.getpid(), fn, job, quiet), daemon=True,
                           name=f"bip-opt {name(job)}")
        proc.start()
        send.close()
        running[recv] = (proc, i, is_spare)

    try:
        while queue or any(not is_spare for *_, is_spare in running.values()):
            if not queue and len(running) < workers:
                if meanwhile is not None:
                    meanwhile()
                    meanwhile = None
                if spare_queue is None:  # shortest first: the most of them done in an unknown time
                    spare_queue = sorted(enumerate(spare.make()), key=key, reverse=True)
            while queue and len(running) < workers:
                start(*queue.pop(0), False)
            while not queue and spare_queue and len(running) < workers:
                start(*spare_queue.pop(0), True)
            for conn in wait(list(running)):
                proc, i, is_spare = running.pop(conn)
                try:
                    msg = conn.recv()
                except EOFError:
                    proc.join()
                    msg = ("error", False, "died", f"exit code {proc.exitcode}", "")
                conn.close()
                proc.join()
                if is_spare:
                    if msg[0] == "ok":
                        spare.done(i, msg[1])
                    continue
                if msg[0] == "error":
                    _, user_error, kind, text, tb = msg
                    if user_error:
                        raise BipOptError(f"{name(jobs[i])}: {text}")
                    raise RuntimeError(f"{name(jobs[i])} failed in its worker process: {kind}: {text}\n{tb}")
                results[i] = msg[1]
        if meanwhile is not None:
            meanwhile()
    finally:
        with signals_deferred():
            for proc, *_ in running.values():
                proc.terminate()
            for conn, (proc, *_) in running.items():
                proc.join()
                conn.close()
    return results
