"""What a worker does with a point: the model built once per process, both phases solved
(from a solved neighbour when one is given) and analysed (:func:`solve_point`).
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from dataclasses import dataclass, replace

from ..config import GaitConfig
from ..phase import PhaseResult, solve_phase
from ..report import analyse


# --------------------------------------------------------------------------------------
# worker side
# --------------------------------------------------------------------------------------
_MODELS: dict = {}
_MODELS_LOCK = threading.Lock()
#: how many times this process built the model (one per worker thread: 1 in a sweep's workers)
MODEL_LOADS = 0


def worker_model(slope_rad: float = 0.0, urdf: str = "bip_planar"):
    """(BipModel, PlanarChain) of this process and thread: the robot ``urdf`` (the
    configuration's ``robot.urdf``: a shipped robot's name, resolved here, on the worker,
    or a path) on a ground of ``slope_rad``, built on first use and kept."""
    global MODEL_LOADS
    from ...model import BipModel
    from ...planar import PlanarChain
    from ...urdf import robot_urdf_path

    key = (os.getpid(), threading.get_ident(), slope_rad, str(urdf))
    with _MODELS_LOCK:
        m = _MODELS.get(key)
        if m is None:
            bip = BipModel(robot_urdf_path(urdf), slope_rad=slope_rad)
            m = _MODELS[key] = (bip, PlanarChain(bip))
            MODEL_LOADS += 1
    return m


def continuation_configs(cfg: GaitConfig, kind: str) -> list:
    """The configurations of the steps of a start from a neighbour: for a double support
    with the penalty closure, the paper's level and then each closure level in turn
    (``solver.closure_levels`` truncated); otherwise (single support, exact closure,
    which has no closure levels) the configuration itself."""
    if kind != "dsp" or cfg.solver.closure != "penalty":
        return [cfg]
    levels = [r for r in cfg.solver.closure_levels if r > cfg.solver.paper_level]
    return [replace(cfg, solver=replace(cfg.solver, closure_levels=tuple(levels[:j]))) for j in range(len(levels) + 1)]


@dataclass
class PhaseSolve:
    """One phase of a point: the result, how it was started, its stages and time."""

    result: PhaseResult
    start: str  # "scratch", "neighbour", "fallback"
    stages: list
    newton_iterations: int
    seconds: float


def started_from_neighbour(res: PhaseResult) -> bool:
    """Whether ``solve_phase(initial=...)`` converged from the neighbour's solution (its
    first stage, "neighbour", converged; the error control's stages follow it) rather
    than falling back to the direct stage.  With ``solver.direct = "nlp"``: its NLP started
    from the neighbour's and either the final stage from it converged or the feasibility
    verdict followed."""
    if (res.direct_nlp or {}).get("start") == "neighbour" and (res.success or res.infeasible is not None):
        return True
    return bool(res.stages) and res.stages[0].label == "neighbour" and res.stages[0].success


def solve_from_neighbour(bip, cfg: GaitConfig, spec, seed: PhaseResult | None, chain=None) -> PhaseSolve:
    """Solve a phase, from the solved phase ``seed`` of a neighbouring gait if given.

    ``solve_phase(initial=seed)`` starts the final stage of the plan directly from the
    neighbour's solution.  For a double support that final stage is the highest closure
    level (r_h = 1e6 by default), too far from a neighbour one grid step away (measured:
    docs/sweep.md), so the level is raised as in the plan: the paper's level from the
    neighbour, then each closure level from the previous level's solution
    (:func:`continuation_configs`).  A step that does not converge from its start is
    solved from the direct stage by ``solve_phase`` itself (``start`` is then
    "fallback"), and the chain goes on from that solution.

    Returns
    -------
    PhaseSolve
        ``seconds`` (s, wall) and ``newton_iterations`` over the whole chain; a failed
        start from the neighbour counts in the seconds (``solve_phase`` does not report
        its stage).
    """
    t0 = time.perf_counter()
    if seed is None:
        res = solve_phase(bip, cfg, spec, chain=chain)
        return PhaseSolve(res, "scratch", list(res.stages), sum(s.niter for s in res.stages),
                          time.perf_counter() - t0)
    start, stages, res = "neighbour", [], seed
    for c in continuation_configs(cfg, spec.kind):
        res = solve_phase(bip, c, spec, chain=chain, initial=res)
        stages += res.stages
        if not started_from_neighbour(res):
            start = "fallback"
        if not res.success:
            break
    return PhaseSolve(res, start, stages, sum(s.niter for s in stages), time.perf_counter() - t0)


def seed_of(res: PhaseResult) -> PhaseResult:
    """What a neighbour's start needs of a solved phase: the result without its pieces
    (which hold the Pinocchio models) and stages, small enough to send and store."""
    return replace(res, pieces=[], stages=[])


@dataclass
class PointTask:
    """What a worker is sent for one point."""

    id: str
    cfg: GaitConfig
    specs: tuple
    seeds: tuple  # per phase: PhaseResult of a neighbour, or None
    neighbours: tuple  # per phase: the neighbour's id, or ""
    #: ``--optimize-transitions``: optimize the point's transitions after its fixed-transition solve
    optimize: bool = False
    #: the optimized transition values (name -> value) of a solved neighbour to start the search
    #: at, and its id; None: the configured values
    start_values: dict | None = None
    start_neighbour: str = ""
    #: only the optimization, from ``start_values`` (a point whose fixed-transition step did not
    #: converge, started again once a neighbour's optimum is known; its phases are the client's)
    optimize_only: bool = False


def no_start(task: PointTask, why: str = "", status: int = 3) -> dict:
    """The ``optimized`` block of a point whose search did not run: by default (status 3) its
    fixed-transition step did not converge and no solved neighbour's optimized values were
    given; otherwise ``why`` (a configured value outside its range: status 1, not converged)."""
    block = {"success": False, "status": status, "total_cost": None, "initial_total_cost": None,
             "message": why or ("no walkable start: the configured transitions' step did not converge, and no "
                                "neighbour's optimized transitions were known"),
             "parameters": [], "posture_conditions": [], "max_scaled_projected_gradient": None,
             "iterations": 0, "evaluations": 0}
    return {"summary": block, "start": "", "neighbour": "", "specs": (), "entries": [], "arrays": [],
            "cfg": task.cfg, "toml": "", "values": None, "seconds": 0.0}


def optimize_point(bip, task: PointTask, configured_walks: bool = True) -> dict:
    """The transition optimization of a point's cyclic step (:func:`bip_opt.gait.optimize.optimize_transitions`,
    in this process): from the neighbour's optimized values (clipped to the bounds) when the
    task has them, else, or when no phase can be solved there, from the configured values
    (only where ``configured_walks``: the fixed-transition step converged at this point; a
    search from values whose step cannot be solved stops at once, status 3).

    Returns
    -------
    dict
        ``summary`` (the search's summary.json block), ``start`` ("configured", "neighbour"
        or "fallback": the neighbour's values could not be solved), ``neighbour``, ``specs``,
        ``entries`` and ``arrays`` of the optimized phases (empty when none was solved),
        ``cfg`` (the optimized configuration), ``toml`` (its optimized_gait.toml), ``seconds``.
    """
    from ...errors import ConfigError

    try:
        return _optimize_point(bip, task, configured_walks)
    except ConfigError as exc:  # a configured value outside its range at this point: no search
        return no_start(task, f"the search cannot start: {exc}", status=1)


def _optimize_point(bip, task: PointTask, configured_walks: bool) -> dict:
    from ..optimize import CYCLIC_SECTIONS, optimize_transitions, optimized_toml, start_config
    from ..sequence import cyclic_step_specs

    t0 = time.perf_counter()
    start, res = "configured", None
    if task.start_values is not None:
        res = optimize_transitions(bip, start_config(task.cfg, CYCLIC_SECTIONS, task.start_values), CYCLIC_SECTIONS,
                                   cyclic_step_specs)
        start = "neighbour"
        if res.status == 3 and configured_walks and not task.optimize_only:  # the neighbour's values fail here
            res, start = None, "fallback"  # from the configured ones (which the fixed-transition step walked)
    if res is None:
        res = optimize_transitions(bip, task.cfg, CYCLIC_SECTIONS, cyclic_step_specs)
    res.label = "cyclic step"
    cfg = res.cfg or task.cfg
    results = (res.point.results or []) if res.status != 3 else []  # status 3: no point of the search was solved
    return {"summary": res.summary(), "start": start, "neighbour": task.start_neighbour if start in ("neighbour", "fallback") else "",
            "specs": tuple(res.point.specs) if results else (), "entries": [r.entry for r in results],
            "arrays": [r.arrays for r in results], "cfg": cfg, "toml": optimized_toml(cfg, "sweep point", [res]),
            "values": {q.name: float(v) for q, v in zip(res.params, res.values)} if res.success else None,
            "seconds": time.perf_counter() - t0}


def solve_point(task: PointTask) -> dict:
    """Solve both phases of a point (runs on a worker) and analyse them.

    Returns
    -------
    dict
        ``id``, ``worker`` (the Dask worker's address), ``pid``, ``model_loads``,
        ``malloc_trim_threshold`` (the worker's MALLOC_TRIM_THRESHOLD_, docs/sweep.md),
        ``seconds`` (wall, s), and either ``phases`` (per phase: ``entry`` and
        ``arrays`` of :func:`bip_opt.gait.report.analyse`, ``seed`` if it converged,
        ``start``) or ``error`` and ``traceback`` (an exception, recorded, not raised).
    """
    t0 = time.perf_counter()
    out = {"id": task.id, "worker": _worker_name(), "pid": os.getpid(),
           "malloc_trim_threshold": os.environ.get("MALLOC_TRIM_THRESHOLD_")}
    try:
        bip, chain = worker_model(task.cfg.gait.slope_rad, task.cfg.robot.urdf)
        phases = []
        for spec, seed in zip(() if task.optimize_only else task.specs, task.seeds):
            ph = solve_from_neighbour(bip, task.cfg, spec, seed, chain)
            outcome = analyse(bip, task.cfg, ph.result)
            entry, arrays = outcome.entry, outcome.arrays
            entry.update(stages=[s.__dict__ for s in ph.stages], newton_iterations=ph.newton_iterations,
                         solve_seconds=ph.seconds, start=ph.start)
            phases.append({"entry": entry, "arrays": arrays, "start": ph.start,
                           "seed": seed_of(ph.result) if entry["converged"] else None})  # a cut obstacle too
        out["phases"] = phases
        configured_walks = all(ph["entry"]["converged"] for ph in phases)
        if task.optimize_only or (task.optimize and (configured_walks or task.start_values is not None)):
            out["optimized"] = optimize_point(bip, task, configured_walks)
        elif task.optimize:  # the configured transitions cannot be walked, and no neighbour's optimum is known
            out["optimized"] = no_start(task)
    except Exception as exc:  # recorded in the point's row; the sweep goes on
        out["error"] = f"{type(exc).__name__}: {exc}"
        out["traceback"] = traceback.format_exc()
    out["model_loads"] = MODEL_LOADS
    out["seconds"] = time.perf_counter() - t0
    return out


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"
