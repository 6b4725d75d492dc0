"""A Dask cluster (:class:`DaskCluster`): a new local one or any scheduler's workers; the sweep's
backend."""

from __future__ import annotations

import contextlib
from collections.abc import Callable

from distributed.diagnostics.plugin import WorkerPlugin

from ..errors import BipOptError, ParameterError
from . import ignore_sigint

# --------------------------------------------------------------------------------------
#: address schemes of a Dask scheduler whose location is host:port
_HOST_PORT_SCHEMES = ("tcp", "tls", "ws", "wss")


def check_scheduler_address(address: str) -> None:
    """Refuse at once a scheduler address that no scheduler can have.

    Dask's form is ``scheme://host:port`` (``tcp://`` when no scheme is given). A malformed
    address would otherwise be found out only after the connect timeout.

    Raises
    ------
    ParameterError
        ``scheduler``: the address and what is wrong with it.
    """
    from distributed.comm import registry
    from distributed.comm.addressing import parse_address

    form = "expected tcp://HOST:PORT (or tls://, ws://, wss://; a port in 1-65535)"
    try:
        scheme, loc = parse_address(address, strict=False)
        registry.get_backend(scheme)
    except ValueError as exc:
        raise ParameterError("scheduler", address, f"not a Dask scheduler address ({exc}); {form}") from None
    if scheme not in _HOST_PORT_SCHEMES:
        return  # inproc://, ucx://: their own location formats
    host, sep, port = loc.rpartition(":")
    if not sep or not host.strip("[]") or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ParameterError("scheduler", address, f"not a Dask scheduler address (location {loc!r}); {form}")


class WorkerSetup(WorkerPlugin):
    """The worker plugin of a :class:`DaskCluster`: runs ``setup`` on the thread that runs the
    tasks, before the first one; in the workers of our own LocalCluster (``ignore``) also
    ignores SIGINT (:func:`bip_opt.jobs.ignore_sigint`)."""

    name = "bip-opt-worker"

    def __init__(self, setup: Callable | None = None, ignore: bool = False):
        self.work_setup = setup
        self.ignore = ignore

    def setup(self, worker):
        if self.ignore:
            ignore_sigint()
        if self.work_setup is None:
            return
        executor = getattr(worker, "executors", {}).get("default")
        if executor is not None:
            executor.submit(self.work_setup)
        else:
            self.work_setup()



class DaskCluster:
    """A Dask client of a new LocalCluster (one single-threaded process per worker) or of
    the scheduler at ``scheduler``; a context manager that closes what it opened.

    Parameters
    ----------
    workers : int or None
        The local cluster's workers (None: one per usable core); not with ``scheduler``.
    scheduler : str, optional
        The address of a running Dask scheduler (``tcp://host:port``): its workers are used,
        and the cluster is left running at the end.
    timeout_s : float
        Seconds to wait for the scheduler.
    setup : callable(), optional
        Run once in each worker before its first task (building the model). Pickled by
        reference: a module-level function.

    Attributes
    ----------
    client : distributed.Client
    local : bool
        Whether the cluster is ours (and closed by :meth:`close`).
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, timeout_s: float = 10.0,
                 setup: Callable | None = None):
        import logging

        from distributed import Client, LocalCluster

        self._cluster = None
        self.scheduler = scheduler
        if scheduler is not None:
            try:
                self.client = Client(scheduler, timeout=timeout_s, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise BipOptError(f"cannot connect to the Dask scheduler {scheduler}: "
                                  f"{exc or type(exc).__name__} (waited {timeout_s:g} s)") from None
            self.client.register_plugin(WorkerSetup(setup, ignore=False))
            self.local = False
            return
        import dask

        from ..resources import usable_cores

        # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which makes glibc
        # give memory back at nearly every free: the solver's many small arrays then run 1.6x
        # slower (docs/sweep.md); the workers get the allocator's defaults instead.  Their
        # logs are kept to CRITICAL: a worker stopped in the middle of a heartbeat (Ctrl-C)
        # logs an ERROR with a traceback, and what goes wrong in a task is reported anyway
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
            self._cluster = LocalCluster(n_workers=workers or usable_cores(), threads_per_worker=1,
                                         processes=True, dashboard_address=None, silence_logs=logging.CRITICAL)
        self.local = True
        try:
            self.client = Client(self._cluster, set_as_default=False)
            self.client.register_plugin(WorkerSetup(setup, ignore=True))
        except BaseException:
            self._cluster.close()
            raise

    @property
    def nworkers(self) -> int:
        return len(self.client.nthreads())

    def describe(self) -> str:
        """The scheduler's address, or "LocalCluster(N workers)"."""
        return self.scheduler if not self.local else f"LocalCluster({self.nworkers} workers)"

    def close(self) -> None:
        """Close the client; stop a local cluster's workers at once (a worker busy with a task
        would otherwise be given seconds to finish it), then the cluster.  On an external
        cluster, unregister the worker plugin (its workers keep what ``setup`` built)."""
        if not self.local:
            with contextlib.suppress(Exception):
                self.client.unregister_worker_plugin(WorkerSetup.name)
        with contextlib.suppress(Exception):
            self.client.close(timeout=5)
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.sync(_stop_nannies, self._cluster, 0.5)
            with contextlib.suppress(Exception):
                self._cluster.close(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


async def _stop_nannies(cluster, timeout: float) -> None:
    import asyncio

    await asyncio.gather(*(w.close(timeout=timeout) for w in list(cluster.workers.values())),
                         return_exceptions=True)
