"""The client of a sweep (:func:`run_sweep`): the checks before any solving, the cluster
(a local one or a scheduler's), the tasks in flight, the results written as they come
back, Ctrl-C and the manifest of runs.
"""

from __future__ import annotations

import functools
import math
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from ...errors import BipOptError, ParameterError
from ...jobs.cluster import DaskCluster, check_scheduler_address
from ...io import DirectoryLock, make_dirs, new_run_id, not_ours, remove_dirs
from ...io import warn as io_warn
from ..config import GaitConfig
from .grid import SweepGrid, build_point, sweep_identity, user_settings
from .planner import Planner
from .progress import SweepProgress
from .store import CERTIFIED, FORMAT, NO_START, PHASES, SweepDirectory, infeasible_row, point_row, utc_now
from .worker import PointTask, solve_point, worker_model


#: seconds to wait for an external scheduler (``--scheduler``) before giving up
CONNECT_TIMEOUT_S = 10.0
#: seconds between two looks at the tasks in flight
POLL_S = 0.05


# --------------------------------------------------------------------------------------
# the sweep
# --------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """Outcome of :func:`run_sweep`.

    Attributes
    ----------
    directory : pathlib.Path
    rows : list of dict
        The grid's rows, in grid order (:meth:`SweepGrid.values`), as in sweep.csv.
    solved : int
        Points solved in this run.
    skipped : int
        Points of the grid already in sweep.csv.
    seconds : float
        Wall time of the run (s).
    workers : list of str
        Addresses of the workers that solved points in this run.
    run_id : str
    """

    directory: Path
    rows: list
    solved: int
    skipped: int
    seconds: float
    workers: list
    run_id: str

    def count(self, status: str) -> int:
        return sum(r["status"] == status for r in self.rows)

    @property
    def success(self) -> bool:
        """Every feasible point converged; with ``--optimize-transitions`` also every search that
        had a walkable start (``opt_status`` "converged", or empty or "no walkable start")."""
        return all(r["status"] in ("converged", "infeasible", CERTIFIED)
                   and r.get("opt_status") in (None, "", "converged", NO_START) for r in self.rows)


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during a sweep; ``result`` holds what was kept."""

    def __init__(self, result: SweepResult):
        super().__init__()
        self.result = result


class _Tally:
    def __init__(self, grid_ids, rows, skipped, t0):
        self.grid_ids = grid_ids
        self.rows = rows
        self.skipped = skipped
        self.t0 = t0
        self.solved = 0
        self.task_seconds = 0.0  # summed over the points solved in this run

    def progress(self, running: int, to_solve: int, workers: int = 1, last=None) -> SweepProgress:
        s = SweepProgress(total=len(self.grid_ids), skipped=self.skipped, running=running, last=last,
                          elapsed_s=time.perf_counter() - self.t0)
        for pid in self.grid_ids:
            r = self.rows.get(pid)
            if r is None:
                continue
            s.done += 1
            s.converged += r["status"] == "converged"
            s.failed += r["status"] in ("not converged", "error")
            s.infeasible += r["status"] in ("infeasible", CERTIFIED)
        if self.solved and self.task_seconds > 0:
            s.remaining_s = self.task_seconds / self.solved * to_solve / max(workers, 1)
        elif to_solve == 0:
            s.remaining_s = 0.0
        return s


def run_sweep(grid: SweepGrid, cfg: GaitConfig, out_dir, *, workers: int | None = None, scheduler: str | None = None,
              continuation: bool = True, retry: bool = False, progress=None,
              connect_timeout_s: float = CONNECT_TIMEOUT_S, bip=None, warn=None,
              optimize_transitions: bool = False) -> SweepResult:
    """Solve the cyclic step at every point of ``grid`` and write ``out_dir`` (module docstring).

    Everything that can be checked is checked before any solving: the grid, each
    point's configuration and postures (infeasible points recorded, not raised), the
    directory (a sweep of another configuration refused; a second run into it refused
    while one runs), the scheduler's address.

    Parameters
    ----------
    grid : SweepGrid
    cfg : GaitConfig
        The configuration of every value but V, L and k.
    out_dir : path-like
        The sweep directory; re-running into it skips the points already in sweep.csv.
    workers : int, optional
        Worker processes of the local Dask cluster (one thread each; default: the
        number of cores), capped at the usable cores and at what the memory holds
        (:func:`bip_opt.resources.cap_processes`, with a warning).  Not with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``) to use instead of a
        local cluster; it is left running.
    continuation : bool
        Start points from their solved neighbours (:func:`solve_from_neighbour`).
    retry : bool
        Solve again the points whose row says "not converged" or "error".
    progress : callable(SweepProgress), optional
        Called at every finished point and about twice a second.
    connect_timeout_s : float
        How long to wait for ``scheduler`` (s).
    warn : callable(str), optional
        Where a warning goes (the cap of ``workers``); default: a line on stderr.
    bip : BipModel, optional
    optimize_transitions : bool
        Also optimize each point's transitions (:func:`bip_opt.gait.optimize.optimize_transitions`,
        in the point's worker), from a solved neighbour's optimized values with ``continuation``;
        the ``opt_`` columns, ``points/<id>/optimized/`` and ``optimized_gait.toml``.  A sweep
        directory is of one kind: the other is refused.

    Returns
    -------
    SweepResult

    Raises
    ------
    BipOptError
        Bad arguments, a directory that cannot be written or holds another sweep, a
        scheduler that cannot be reached.  Nothing is solved then.
    SweepInterrupted
        Ctrl-C (KeyboardInterrupt): the points in flight are dropped, the finished
        ones kept, a local cluster shut down.
    """
    from ...model import BipModel

    if workers is not None and scheduler is not None:
        raise ParameterError("workers", workers, "applies to the local cluster; with {scheduler} the cluster's "
                             "workers are used", refs=("scheduler",))
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ParameterError("workers", workers, "must be an integer >= 1")
    if not (connect_timeout_s > 0):
        raise ParameterError("connect_timeout_s", connect_timeout_s, "must be > 0 s")
    if scheduler is not None:
        check_scheduler_address(scheduler)
    else:  # our own cluster: as many workers as the cores and the memory hold, each mesh within its share
        from ...resources import cap_processes, check_mesh_fits, usable_cores

        check_mesh_fits(cfg.solver.max_nodes, cfg.solver.nodes)  # one solve must fit; then as many as fit
        workers = cap_processes(workers or usable_cores(), "workers", cfg.solver.max_nodes, warn or io_warn,
                                default=workers is None)
    t0 = time.perf_counter()
    bip = bip or BipModel.for_config(cfg)
    settings = user_settings(cfg)
    identity = sweep_identity(cfg)
    if optimize_transitions:  # absent otherwise: the directories of fixed-transition sweeps stay as they were
        identity["optimize_transitions"] = True
    points = [build_point(bip, settings, *v) for v in grid.values()]
    sd = SweepDirectory(out_dir)
    manifest = sd.read_manifest()
    sd.check_configuration(manifest, identity)
    created = make_dirs(sd.path, f"sweep directory {sd.path}")
    run_id = new_run_id()
    lock = DirectoryLock(sd.path, "sweep directory", run_id)
    try:
        lock.acquire()
    except BaseException:
        remove_dirs(created)
        raise
    cluster = None
    try:
        manifest = sd.read_manifest()  # under the lock: what a run that just ended wrote
        sd.check_configuration(manifest, identity)
        rows = sd.read_rows()
        redo = ("not converged", "error", CERTIFIED) if retry else ()
        todo = [p for p in points if p.id not in rows or rows[p.id]["status"] in redo
                or (retry and optimize_transitions and rows[p.id].get("opt_status") in ("not converged", NO_START))]
        skipped = len(points) - len(todo)
        feasible = [p for p in todo if p.infeasible is None]
        for p in feasible:  # a point's folder is replaced when it is solved again: refuse now, not after the solve
            folder = sd.points / p.id
            why = not_ours(folder, "point directory") if folder.is_dir() and any(folder.iterdir()) else None
            if why:
                raise BipOptError(why)
        if feasible:
            try:
                cluster = DaskCluster(workers, scheduler, connect_timeout_s,
                                      setup=functools.partial(worker_model, cfg.gait.slope_rad, cfg.robot.urdf))
            except BaseException:  # nothing written yet: leave no trace
                lock.release()
                remove_dirs(created)
                raise
        manifest = manifest or {"format": FORMAT, "configuration": identity, "config_toml": _toml(cfg), "runs": []}
        manifest["grid"] = grid.to_dict()
        manifest["runs"].append({"run_id": run_id, "started_utc": utc_now(), "grid": grid.to_dict(),
                                 "continuation": continuation, "retry": retry,
                                 "cluster": cluster.describe() if cluster else "LocalCluster(0 workers)",
                                 "points_to_solve": len(feasible), "skipped": skipped})
        sd.write_manifest(manifest)
        for p in todo:
            if p.infeasible is not None:
                rows[p.id] = infeasible_row(p)
        sd.write_rows(rows)
        tally = _Tally([p.id for p in points], rows, skipped, t0)
        used = []
        try:
            if feasible:
                _solve_all(cluster, sd, feasible, points, rows, grid, cfg, continuation, bip, tally, progress,
                           used, optimize_transitions)
        except KeyboardInterrupt:
            result = _result(sd, points, rows, tally, used, run_id, t0)
            _finish_manifest(sd, manifest, result, "interrupted")
            raise SweepInterrupted(result) from None
        result = _result(sd, points, rows, tally, used, run_id, t0)
        _finish_manifest(sd, manifest, result, "finished")
        return result
    finally:
        if cluster is not None:
            cluster.close()
        lock.release()


def _toml(cfg) -> str:
    from ..config import to_toml

    return to_toml(cfg, "configuration of the sweep (V, L, k: the values of each point)")


def _result(sd, points, rows, tally, used, run_id, t0) -> SweepResult:
    return SweepResult(sd.path, [rows[p.id] for p in points if p.id in rows], tally.solved, tally.skipped,
                       time.perf_counter() - t0, sorted(set(used)), run_id)


def _finish_manifest(sd, manifest, result: SweepResult, state: str) -> None:
    run = manifest["runs"][-1]
    run.update(state=state, ended_utc=utc_now(), solved=result.solved, seconds=result.seconds,
               workers=result.workers)
    sd.write_manifest(manifest)


def _solve_all(cluster, sd, feasible, points, rows, grid, cfg, continuation, bip, tally, progress, used,
               optimize: bool = False):
    """The client's loop: keep every worker busy, write each point as it finishes."""
    from distributed import as_completed

    say = progress or (lambda s: None)
    planner = Planner(feasible, grid.scales(), (cfg.gait.speed_m_s, cfg.gait.step_length_m, cfg.gait.dsp_fraction),
                       continuation)
    if continuation:
        by_id = {p.id: p for p in points}
        settings = user_settings(cfg)
        solving = {p.id for p in feasible}
        for pid, r in rows.items():
            if pid in solving:
                continue
            for phase, col in zip(PHASES, ("dsp_converged", "ssp_converged")):
                if r.get(col) is True:
                    values = (r["speed_m_s"], r["step_length_m"], r["dsp_fraction"])
                    p = by_id.get(pid)
                    planner.add(pid, values, phase, _loader(sd, p, values, phase, bip, settings))
            if optimize and r.get("opt_status") == "converged" and by_id.get(pid) is not None:
                planner.add_optimized(pid, (r["speed_m_s"], r["step_length_m"], r["dsp_fraction"]),
                                      lambda p=by_id[pid]: sd.read_optimized_values(p))
    mass, g = bip.total_mass, bip.gravity
    in_flight = {}
    client = cluster.client
    done = as_completed(loop=client.loop)
    last_tick = 0.0
    say(tally.progress(0, len(feasible)))
    capacity, counted = 1, -math.inf
    retry = None  # a point whose search waits for a neighbour's optimum, ready to start
    while planner.pending or in_flight or retry is not None or (retry := planner.next_retry()) is not None:
        if time.perf_counter() - counted > 1.0:  # the cluster may grow or shrink
            capacity, counted = max(1, cluster.nworkers), time.perf_counter()
        while len(in_flight) < capacity:
            nxt = planner.next()
            first, tried = None, ()
            if nxt is not None:
                p, seeds, ids = nxt
                start_values, start_id = planner.optimized_start(p) if optimize and continuation else (None, "")
                task = PointTask(p.id, p.cfg, p.specs, seeds, ids, optimize, start_values, start_id)
                tried = (start_id,) if start_values is not None else ()  # not tried again should it fail
            else:  # the search alone, from an optimized neighbour found since the point was solved
                retry = retry or planner.next_retry()
                if retry is None:
                    break
                p, first, ids, start_values, start_id, tried = retry
                retry = None
                task = PointTask(p.id, p.cfg, p.specs, (None, None), ids, True, start_values, start_id,
                                 optimize_only=True)
            fut = client.submit(solve_point, task, key=f"bip-opt-{p.id}-{uuid.uuid4().hex[:8]}", pure=False)
            in_flight[fut] = (p, ids, first, tried)
            done.add(fut)
        finished = done.next_batch(block=False)
        for fut in finished:
            p, ids, first, tried = in_flight.pop(fut)
            try:
                out = fut.result()
            except Exception as exc:  # the task itself failed (a worker died: KilledWorker, ...)
                out = {"id": p.id, "error": f"{type(exc).__name__}: {exc}", "seconds": None, "worker": ""}
            if first is not None and "error" not in out:  # the point's phases are those of its first solve
                out = dict(first, optimized=out["optimized"], seconds=first["seconds"] + out["seconds"])
            row = point_row(p, out, ids, mass, g)
            sd.write_point(p, out, row)
            rows[p.id] = row
            sd.write_rows(rows)
            tally.solved += first is None  # a search started again is the same point
            tally.task_seconds += out.get("seconds") or 0.0
            if out.get("worker"):
                used.append(out["worker"])
            for phase, ph in zip(PHASES, out.get("phases", [])):
                if ph["seed"] is not None:
                    planner.add(p.id, p.values, phase, ph["seed"])
            if (out.get("optimized") or {}).get("values") is not None:
                planner.add_optimized(p.id, p.values, out["optimized"]["values"])
            elif optimize and continuation and row.get("opt_status") == NO_START and "error" not in out:
                planner.wait_for_optimum(p, out, ids, tried)
            say(tally.progress(len(in_flight), len(planner.pending) + len(in_flight), capacity, last=row))
        if not finished:
            time.sleep(POLL_S)
            if time.perf_counter() - last_tick >= 0.5:
                last_tick = time.perf_counter()
                say(tally.progress(len(in_flight), len(planner.pending) + len(in_flight), capacity))


def _loader(sd, p, values, phase, bip, settings):
    """A callable giving the seed of ``phase`` of a point solved in a previous run (read
    from its continuation.npz when first needed), or None."""
    def load():
        point = p if p is not None else build_point(bip, settings, *values)
        return sd.read_seeds(point).get(phase)
    return load
