"""Gait maps: the cyclic step over a grid of speed V, step length L and, optionally, the
double-support fraction k, solved on a Dask cluster (docs/sweep.md).

Each grid point is a cyclic step (:func:`bip_opt.gait.sequence.cyclic_step_specs`) of the
configuration with ``gait.speed_m_s``, ``gait.step_length_m`` and ``gait.dsp_fraction``
set to the point's values; the transition values written ``"auto"`` follow them
(docs/gait.md).  A point whose configuration or transition postures are out of reach
(:class:`bip_opt.errors.ConfigError` while the specs are built) is recorded as
infeasible with the reason, before any solving.

The client (:func:`run_sweep`) chooses the points to solve, hands them to the workers
one task per point and writes the results as they come back:

* ``DIR/sweep.csv``: one row per point (:data:`CSV_COLUMNS`), rewritten atomically
  (and durably: fsync) after every point, so a killed sweep loses at most the points
  in flight and never leaves a half-written file;
* ``DIR/points/<id>/``: the point's phase files and ``summary.json`` in the format of
  ``bip-opt step`` (``bip-opt plot`` and ``bip-opt view`` read them), and
  ``continuation.npz``, the solution that starts its neighbours;
* ``DIR/sweep.json``: the configuration of the sweep (every value but V, L and k, with
  ``"auto"`` kept), checked on every re-run: a re-run with another configuration is
  refused; with the same one, the points already in ``sweep.csv`` are skipped.

Continuation: a point is started from the solution of the nearest solved point in
(V, L, k), measured in grid steps, within :data:`NEIGHBOUR_RADIUS` steps
(:func:`solve_from_neighbour`); points with no solved neighbour are solved from the
direct stage, nearest to the configuration's own gait first.
"""

from __future__ import annotations

import copy
import csv
import datetime
import io as _io
import json
import math
import os
import sys
import threading
import time
import tomllib
import traceback
import uuid
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from distributed.diagnostics.plugin import WorkerPlugin

from ..errors import BipOptError, ConfigError
from ..io import (DirectoryLock, StagedDirectory, atomic_write, make_dirs, new_run_id, not_ours, remove_dirs,
                  write_summary)
from ..io import warn as io_warn
from .config import GaitConfig, load_config
from .nlp import motion_arrays, motion_from_arrays
from .phase import PhaseResult, solve_phase
from .report import analyse, write_phase_file
from .sequence import _summary, cyclic_step_specs

#: the grid's keys in the ``[sweep]`` table and in the configuration's ``[gait]`` table
AXES = ("speed_m_s", "step_length_m", "dsp_fraction")
#: a point is started from a solved neighbour at most this far, in grid steps
NEIGHBOUR_RADIUS = 1.5
PHASES = ("cyclic_dsp", "cyclic_ssp")
FORMAT = "bip-opt sweep 1"
#: seconds to wait for an external scheduler (``--scheduler``) before giving up
CONNECT_TIMEOUT_S = 10.0
#: seconds between two looks at the tasks in flight
POLL_S = 0.05
#: the status of a point whose phase no path solved and whose feasibility NLP certified it
#: locally infeasible (docs/ocp.md): a verdict on the gait, with the rows named
CERTIFIED = "certified infeasible"

#: One row per point; units in the names.  ``status`` is "converged", "not converged",
#: "certified infeasible" (:data:`CERTIFIED`: solved, a phase that no path solved, and whose
#: feasibility NLP certified locally that no motion meets its contact rows and torque box,
#: ``solver.direct = "nlp"``: ``message`` names the rows), "infeasible" (before any solving,
#: the point's configuration or transition postures are out of reach, and nothing was
#: solved: ``message`` says why) or "error" (an exception in the worker).
#: ``<phase>_start`` is "scratch" (direct stage and homotopy), "neighbour" (from the
#: solution of ``<phase>_neighbour``) or "fallback" (the neighbour's solution did not
#: converge at some level; solved from the direct stage there).
CSV_COLUMNS = (
    "id", "speed_m_s", "step_length_m", "dsp_fraction", "status", "converged", "message",
    "dsp_converged", "ssp_converged", "dsp_cost", "dsp_energy_J", "ssp_cost", "ssp_energy_J",
    "step_energy_J", "period_s", "steady_power_W", "cost_of_transport",
    "max_abs_torque_Nm", "max_tangential_ratio", "max_closure_residual_m",
    "dsp_start", "ssp_start", "dsp_neighbour", "ssp_neighbour",
    "dsp_newton_iterations", "ssp_newton_iterations", "dsp_solve_seconds", "ssp_solve_seconds",
    "solve_seconds", "worker", "finished_utc",
)  # fmt: skip


# --------------------------------------------------------------------------------------
# the grid
# --------------------------------------------------------------------------------------
_LIMITS = {
    "speed_m_s": (lambda v: v > 0, "must be > 0 (m/s)"),
    "step_length_m": (lambda v: v > 0, "must be > 0 (m)"),
    "dsp_fraction": (lambda v: 0 < v < 1, "must lie in (0, 1)"),
}


def _clean_axis(values, axis: str, key: str, given) -> tuple:
    """Sorted distinct values of ``axis`` rounded to 1e-9 (so that ids and identities are stable)."""
    ok, limit = _LIMITS[axis]
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(key, given, f"every value must be a finite number, got {v!r}")
        if not ok(v):
            raise ConfigError(key, given, f"{limit}, got {v!r}")
        out.append(round(float(v), 9))
    if not out:
        raise ConfigError(key, given, "no values")
    return tuple(sorted(set(out)))


def parse_axis(text: str, axis: str, key: str | None = None) -> tuple:
    """Values of one grid axis from ``START:STOP:COUNT`` (COUNT values from START to STOP,
    both included), a number, or comma-separated numbers.

    Parameters
    ----------
    text : str
        E.g. ``"0.5:1.0:6"``, ``"0.75"``, ``"0.4,0.45,0.5"``.
    axis : str
        One of :data:`AXES`.
    key : str, optional
        Named in errors (``--speed``, ``sweep.speed_m_s``); default ``axis``.

    Returns
    -------
    tuple of float
        Sorted, distinct, rounded to 1e-9.

    Raises
    ------
    ConfigError
        Not of one of these forms, COUNT not an integer >= 1, a value out of range
        (V > 0 m/s, L > 0 m, 0 < k < 1).
    """
    key = key or axis
    s = str(text).strip()
    form = "expected START:STOP:COUNT (e.g. 0.5:1.0:6), a number or comma-separated numbers"
    try:
        parts = [float(x) for x in s.split(":")] if ":" in s else None
        values = [float(x) for x in s.split(",")] if parts is None else None
    except ValueError:
        raise ConfigError(key, text, form) from None
    if parts is not None:
        if len(parts) != 3:
            raise ConfigError(key, text, form)
        start, stop, count = parts
        if not (count >= 1 and count == int(count)):
            raise ConfigError(key, text, f"COUNT must be an integer >= 1, got {s.split(':')[2].strip()}")
        if count == 1 and start != stop:
            raise ConfigError(key, text, "COUNT = 1 with START != STOP: give one number instead")
        values = np.linspace(start, stop, int(count)).tolist()
    return _clean_axis(values, axis, key, text)


def _axis_from_toml(value, axis: str) -> tuple:
    key = f"sweep.{axis}"
    if isinstance(value, str):
        return parse_axis(value, axis, key)
    if isinstance(value, list):
        return _clean_axis(value, axis, key, value)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return _clean_axis([value], axis, key, value)
    raise ConfigError(key, value, 'must be "START:STOP:COUNT", a number or a list of numbers')


def load_sweep_file(path) -> dict:
    """The axes of a sweep file: a TOML file holding a ``[sweep]`` table only, with any of
    ``speed_m_s``, ``step_length_m``, ``dsp_fraction``, each ``"START:STOP:COUNT"``, a
    number or a list of numbers.

    Returns
    -------
    dict
        Axis name -> tuple of float (only the axes the file gives).

    Raises
    ------
    ConfigError
        Missing, unreadable or invalid file (key ``--sweep``), another table, an unknown
        key or a bad value (key ``sweep.<name>``).
    """
    from ..io import read_input_file

    p = Path(path)
    raw = read_input_file(p, "--sweep")  # a regular file of at most 4 MiB
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("--sweep", str(p), f"not valid UTF-8 TOML: {exc}") from None
    other = sorted(set(data) - {"sweep"})
    if other or not isinstance(data.get("sweep"), dict):
        raise ConfigError("--sweep", str(p), "must hold a [sweep] table and nothing else"
                          + (f" (found {', '.join(other)}; gait settings go in --config)" if other else ""))
    table = data["sweep"]
    unknown = sorted(set(table) - set(AXES))
    if unknown:
        raise ConfigError(f"sweep.{unknown[0]}", table[unknown[0]], f"unknown key; known keys: {', '.join(AXES)}")
    return {k: _axis_from_toml(v, k) for k, v in table.items()}


@dataclass(frozen=True)
class SweepGrid:
    """The values of V (m/s), L (m) and k (-) whose every combination is a point."""

    speed_m_s: tuple
    step_length_m: tuple
    dsp_fraction: tuple

    @classmethod
    def make(cls, cfg: GaitConfig, **axes) -> "SweepGrid":
        """The grid of ``axes`` (name -> values; None or absent: the configuration's one
        value), e.g. ``SweepGrid.make(cfg, speed_m_s=(0.5, 0.75), step_length_m=(0.4, 0.5))``."""
        unknown = sorted(set(axes) - set(AXES))
        if unknown:
            raise ConfigError(unknown[0], axes[unknown[0]], f"unknown grid axis; known: {', '.join(AXES)}")
        vals = {}
        for name in AXES:
            v = axes.get(name)
            vals[name] = _clean_axis([getattr(cfg.gait, name)] if v is None else list(v), name, name, v)
        return cls(**vals)

    @property
    def size(self) -> int:
        return len(self.speed_m_s) * len(self.step_length_m) * len(self.dsp_fraction)

    def values(self) -> list:
        """(V, L, k) of every point, k slowest, then V, then L."""
        return [(V, L, k) for k in self.dsp_fraction for V in self.speed_m_s for L in self.step_length_m]

    def scales(self) -> tuple:
        """The grid step of each axis (smallest gap; 1 for an axis of one value)."""
        def step(v):
            return min(b - a for a, b in zip(v, v[1:])) if len(v) > 1 else 1.0
        return (step(self.speed_m_s), step(self.step_length_m), step(self.dsp_fraction))

    def to_dict(self) -> dict:
        return {k: list(getattr(self, k)) for k in AXES}


def point_id(V: float, L: float, k: float) -> str:
    """The point's name, e.g. ``V0.75_L0.5_k0.25`` (also its folder under ``points/``)."""
    return f"V{V:.9g}_L{L:.9g}_k{k:.9g}"


# --------------------------------------------------------------------------------------
# the configuration of a sweep and of its points
# --------------------------------------------------------------------------------------
def user_settings(cfg: GaitConfig) -> dict:
    """The configuration as the user gave it: every value, with ``"auto"`` where it follows
    the gait (what :func:`bip_opt.gait.config.to_toml` writes), as a nested dict."""
    d = cfg.to_dict()
    for name in cfg.auto:
        section, key = name.split(".")
        d[section][key] = "auto"
    return d


def sweep_identity(cfg: GaitConfig) -> dict:
    """What every point of a sweep shares: :func:`user_settings` without V, L and k."""
    d = user_settings(cfg)
    for key in AXES:
        d["gait"].pop(key)
    return d


@dataclass(frozen=True)
class Point:
    """A grid point: its values, and its configuration and phase specs, or why it is infeasible."""

    id: str
    speed_m_s: float
    step_length_m: float
    dsp_fraction: float
    cfg: GaitConfig | None
    specs: tuple | None
    infeasible: str | None = None

    @property
    def values(self) -> tuple:
        return (self.speed_m_s, self.step_length_m, self.dsp_fraction)


def build_point(bip, settings: dict, V: float, L: float, k: float) -> Point:
    """The point (V, L, k) of the configuration ``settings`` (:func:`user_settings`):
    loaded and validated, its transition postures built; a :class:`ConfigError` there
    makes it infeasible, with the error's text."""
    over = copy.deepcopy(settings)
    over["gait"].update(speed_m_s=V, step_length_m=L, dsp_fraction=k)
    pid = point_id(V, L, k)
    try:
        cfg = load_config(overrides=over)
        specs = tuple(cyclic_step_specs(bip, cfg))
    except ConfigError as exc:
        return Point(pid, V, L, k, None, None, str(exc))
    return Point(pid, V, L, k, cfg, specs)


# --------------------------------------------------------------------------------------
# worker side
# --------------------------------------------------------------------------------------
_MODELS: dict = {}
_MODELS_LOCK = threading.Lock()
#: how many times this process built the model (one per worker thread: 1 in a sweep's workers)
MODEL_LOADS = 0


def worker_model():
    """(BipModel, PlanarChain) of this process and thread, built on first use and kept."""
    global MODEL_LOADS
    from ..model import BipModel
    from ..planar import PlanarChain

    key = (os.getpid(), threading.get_ident())
    with _MODELS_LOCK:
        m = _MODELS.get(key)
        if m is None:
            bip = BipModel()
            m = _MODELS[key] = (bip, PlanarChain(bip))
            MODEL_LOADS += 1
    return m


class SweepWorkerPlugin(WorkerPlugin):
    """Builds the model when a worker starts (:func:`worker_model`); in the workers of our
    own LocalCluster (``ignore_sigint``) also ignores SIGINT: a Ctrl-C in the terminal
    reaches the whole process group, and the client decides."""

    name = "bip-opt-sweep"

    def __init__(self, ignore_sigint: bool = False):
        self.ignore_sigint = ignore_sigint

    def setup(self, worker):
        if self.ignore_sigint and threading.current_thread() is threading.main_thread():
            import signal

            signal.signal(signal.SIGINT, signal.SIG_IGN)
        executor = getattr(worker, "executors", {}).get("default")
        if executor is not None:  # built by the thread that runs the tasks, before the first one
            executor.submit(worker_model)
        else:
            worker_model()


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
        bip, chain = worker_model()
        phases = []
        for spec, seed in zip(task.specs, task.seeds):
            ph = solve_from_neighbour(bip, task.cfg, spec, seed, chain)
            entry, arrays = analyse(bip, task.cfg, ph.result)
            entry.update(stages=[s.__dict__ for s in ph.stages], newton_iterations=ph.newton_iterations,
                         solve_seconds=ph.seconds, start=ph.start)
            phases.append({"entry": entry, "arrays": arrays, "start": ph.start,
                           "seed": seed_of(ph.result) if ph.result.success else None})
        out["phases"] = phases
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


# --------------------------------------------------------------------------------------
# rows
# --------------------------------------------------------------------------------------
def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _base_row(p: Point) -> dict:
    row = dict.fromkeys(CSV_COLUMNS, "")
    row.update(id=p.id, speed_m_s=p.speed_m_s, step_length_m=p.step_length_m, dsp_fraction=p.dsp_fraction)
    return row


def infeasible_row(p: Point) -> dict:
    row = _base_row(p)
    row.update(status="infeasible", converged=False, message=p.infeasible, finished_utc=_now())
    return row


def point_row(p: Point, out: dict, neighbours, mass_kg: float, gravity: float) -> dict:
    """The CSV row of a solved point from :func:`solve_point`'s output.

    Step energy E = E_DSP + E_SSP (J); period T = L / V (s); steady power E / T (W);
    cost of transport E / (m g L) (-), with the robot's mass m (kg) and g (m/s^2).
    """
    row = _base_row(p)
    row.update(worker=out.get("worker", ""), solve_seconds=out.get("seconds", ""), finished_utc=_now())
    if "error" in out:
        row.update(status="error", converged=False, message=out["error"])
        return row
    e = {ph["entry"]["name"]: ph["entry"] for ph in out["phases"]}
    dsp, ssp = e["cyclic_dsp"], e["cyclic_ssp"]
    ok = dsp["converged"] and ssp["converged"]
    E = dsp["energy_J"] + ssp["energy_J"]
    T = p.step_length_m / p.speed_m_s
    bad = [f"{n}: {x['message']}" for n, x in e.items() if not x["converged"]]
    # a phase that no path solved and whose feasibility NLP certifies no motion (docs/ocp.md)
    certified = any(x.get("infeasible") for x in e.values() if not x["converged"])
    row.update(
        status="converged" if ok else CERTIFIED if certified else "not converged", converged=ok,
        message="; ".join(bad) or "converged",
        dsp_converged=dsp["converged"], ssp_converged=ssp["converged"],
        dsp_cost=dsp["cost"], dsp_energy_J=dsp["energy_J"], ssp_cost=ssp["cost"], ssp_energy_J=ssp["energy_J"],
        step_energy_J=E, period_s=T, steady_power_W=E / T, cost_of_transport=E / (mass_kg * gravity * p.step_length_m),
        max_abs_torque_Nm=max(max(x["max_abs_torque_Nm"]) for x in (dsp, ssp)),
        max_tangential_ratio=max(max(x["max_tangential_ratio"].values()) for x in (dsp, ssp)),
        max_closure_residual_m=dsp["max_closure_residual_m"],
        dsp_start=dsp["start"], ssp_start=ssp["start"], dsp_neighbour=neighbours[0], ssp_neighbour=neighbours[1],
        dsp_newton_iterations=dsp["newton_iterations"], ssp_newton_iterations=ssp["newton_iterations"],
        dsp_solve_seconds=dsp["solve_seconds"], ssp_solve_seconds=ssp["solve_seconds"],
    )
    return row


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def format_csv(rows) -> str:
    """CSV text of rows (dicts of :data:`CSV_COLUMNS`): floats as ``repr`` (exact), booleans
    ``true``/``false``, missing values empty."""
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in CSV_COLUMNS])
    return buf.getvalue()


_INT_COLUMNS = {"dsp_newton_iterations", "ssp_newton_iterations"}
_STR_COLUMNS = {"id", "status", "message", "dsp_start", "ssp_start", "dsp_neighbour", "ssp_neighbour",
                "worker", "finished_utc"}


def read_csv(path) -> list:
    """Rows of a ``sweep.csv``, typed (floats, ints, booleans; None for empty cells).

    Raises
    ------
    BipOptError
        Unreadable, or not a sweep CSV (its header is not :data:`CSV_COLUMNS`).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BipOptError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
    reader = csv.reader(_io.StringIO(text))
    header = next(reader, None)
    if header is None or tuple(header) != CSV_COLUMNS:
        raise BipOptError(f"{path} is not a sweep table of this version (its header differs from "
                          f"bip_opt.gait.sweep.CSV_COLUMNS)")
    rows = []
    for n, cells in enumerate(reader, start=2):
        if len(cells) != len(CSV_COLUMNS):
            raise BipOptError(f"{path}, line {n}: {len(cells)} cells, expected {len(CSV_COLUMNS)}")
        row = {}
        for c, v in zip(CSV_COLUMNS, cells):
            if c in _STR_COLUMNS:
                row[c] = v
            elif v == "":
                row[c] = None
            elif v in ("true", "false"):
                row[c] = v == "true"
            else:
                try:
                    row[c] = int(v) if c in _INT_COLUMNS else float(v)
                except ValueError:
                    raise BipOptError(f"{path}, line {n}: column {c} = {v!r} is not a number") from None
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------
# the sweep directory
# --------------------------------------------------------------------------------------
def _differences(a, b, prefix="") -> list:
    """Keys whose values differ between two nested dicts, as "key: a -> b"."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k, "(absent)"), b.get(k, "(absent)")
        if isinstance(x, dict) and isinstance(y, dict):
            out += _differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}: {x!r} in the directory, {y!r} now")
    return out


class SweepDirectory:
    """``DIR``: ``sweep.json``, ``sweep.csv``, ``points/<id>/`` (module docstring)."""

    def __init__(self, path):
        self.path = Path(os.path.realpath(path))
        self.manifest_path = self.path / "sweep.json"
        self.csv_path = self.path / "sweep.csv"
        self.points = self.path / "points"

    def read_manifest(self) -> dict | None:
        """sweep.json, or None if ``DIR`` is new or empty.

        Raises
        ------
        BipOptError
            ``DIR`` is not a directory, holds other files but no sweep.json, or its
            sweep.json cannot be read.
        """
        p = self.path
        if p.exists() and not p.is_dir():
            raise BipOptError(f"cannot write sweep directory {p}: it exists and is not a directory")
        if not self.manifest_path.exists():
            if p.is_dir() and any(p.iterdir()):
                raise BipOptError(f"sweep directory {p} exists and was not written by bip-opt sweep "
                                  f"(no sweep.json): choose a new or empty directory")
            return None
        try:
            m = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise BipOptError(f"cannot read {self.manifest_path}: {getattr(exc, 'strerror', None) or exc}") from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise BipOptError(f"{self.manifest_path} is not a sweep manifest of this version ({FORMAT!r})")
        return m

    def check_configuration(self, manifest: dict | None, identity: dict) -> None:
        """Refuse a directory made with another configuration (the keys that differ named)."""
        if manifest is None:
            return
        diff = _differences(manifest.get("configuration", {}), identity)
        if diff:
            more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
            raise BipOptError(
                f"sweep directory {self.path} holds a sweep of another configuration ({'; '.join(diff[:3])}{more}): "
                f"re-run with the configuration it was made with, or choose another --out")

    def write_manifest(self, manifest: dict) -> None:
        write_summary(self.manifest_path, manifest)

    def read_rows(self) -> dict:
        """id -> row of sweep.csv ({} if there is none yet)."""
        if not self.csv_path.exists():
            return {}
        return {r["id"]: r for r in read_csv(self.csv_path)}

    def write_rows(self, rows: dict) -> None:
        """Rewrite sweep.csv with every row (sorted by k, V, L), atomically and durably."""
        ordered = sorted(rows.values(), key=lambda r: (r["dsp_fraction"], r["speed_m_s"], r["step_length_m"]))
        text = format_csv(ordered).encode()
        atomic_write(self.csv_path, lambda fh: fh.write(text), durable=True)

    def write_point(self, p: Point, out: dict, row: dict) -> None:
        """``points/<id>/``: phase files, summary.json (the ``bip-opt step`` format, with a
        ``sweep_point`` entry) and continuation.npz, or error.txt; all-or-nothing."""
        target = self.points / p.id
        with StagedDirectory(target, what="point directory") as stage:
            if "error" in out:
                text = f"{out['error']}\n\n{out.get('traceback', '')}".encode()
                atomic_write(stage.path / "error.txt", lambda fh: fh.write(text))
            else:
                entries = [ph["entry"] for ph in out["phases"]]
                for spec, ph in zip(p.specs, out["phases"]):
                    write_phase_file(stage.path / f"{spec.name}.npz", spec, ph["arrays"], run_id=stage.run_id)
                summary = _summary(list(p.specs), entries, out["seconds"], 1, p.cfg, stage.run_id)
                summary["sweep_point"] = {
                    "id": p.id, "speed_m_s": p.speed_m_s, "step_length_m": p.step_length_m,
                    "dsp_fraction": p.dsp_fraction, "worker": out["worker"], "worker_pid": out["pid"],
                    "worker_model_loads": out["model_loads"],
                    "worker_malloc_trim_threshold": out.get("malloc_trim_threshold"), "row": row,
                }
                write_summary(stage.path / "summary.json", summary)
                seeds = {}
                for ph in out["phases"]:
                    if ph["seed"] is not None:
                        seeds.update(seed_arrays(ph["seed"]))
                atomic_write(stage.path / "continuation.npz", lambda fh: np.savez(fh, **seeds))
            stage.commit()

    def read_seeds(self, p: Point) -> dict:
        """phase name -> seed (PhaseResult without pieces) from ``points/<id>/continuation.npz``."""
        f = self.points / p.id / "continuation.npz"
        if p.specs is None or not f.is_file():
            return {}
        out = {}
        try:
            with np.load(f, allow_pickle=False) as z:
                for spec in p.specs:
                    if f"{spec.name}.t" in z.files:
                        out[spec.name] = seed_from_arrays(spec, z)
        except (OSError, ValueError, KeyError):
            return {}  # a damaged file: the point simply does not serve as a neighbour
        return out


def seed_arrays(seed: PhaseResult) -> dict:
    """The arrays of ``seed`` (:func:`seed_of`) that continuation.npz keeps, keyed
    ``<phase>.<name>``: nodes, values, pieces and, for a phase with junctions (a double
    support), their multipliers, which the neighbour's start also uses
    (:func:`bip_opt.gait.phase.resolve_phase`)."""
    n = seed.spec.name
    out = {f"{n}.t": seed.t, f"{n}.y": seed.y, f"{n}.piece_index": seed.piece_index, f"{n}.breaks": seed.breaks}
    if seed.junction_params is not None:
        out[f"{n}.junction_params"] = np.asarray(seed.junction_params, dtype=float)
    if seed.nlp_motion is not None:  # solver.direct = "nlp": the neighbour's NLP starts from it
        out.update({f"{n}.nlp.{k}": v for k, v in motion_arrays(seed.nlp_motion).items()})
    return out


def seed_from_arrays(spec, z) -> PhaseResult:
    """The seed of phase ``spec`` rebuilt from the mapping ``z`` of :func:`seed_arrays`
    (continuation.npz), as :func:`seed_of` gave it.  A file written before the junction
    multipliers were kept gives a seed without them (the start then sets them to zero)."""
    n = spec.name
    jp = f"{n}.junction_params"
    motion = None
    prefix = f"{n}.nlp."
    if f"{prefix}t" in z:
        motion = motion_from_arrays({k[len(prefix):]: z[k] for k in getattr(z, "files", z) if k.startswith(prefix)})
    return PhaseResult(spec, True, True, "converged", [], np.asarray(z[f"{n}.t"]), np.asarray(z[f"{n}.y"]),
                       np.asarray(z[f"{n}.piece_index"]), [], np.asarray(z[f"{n}.breaks"]), None, math.nan, math.nan,
                       0.0, 0.0, junction_params=np.asarray(z[jp]) if jp in z else None, nlp_motion=motion)


# --------------------------------------------------------------------------------------
# choosing the next point
# --------------------------------------------------------------------------------------
class _Planner:
    """The order of the points and their neighbours.

    With continuation, the next point is one with a solved neighbour (per phase: the
    nearest point whose phase converged, within NEIGHBOUR_RADIUS grid steps), those with
    a neighbour for both phases and the nearest neighbours first; when no pending point
    has one, the pending point nearest to the configuration's own gait, from scratch.
    Without continuation, nearest to the configuration's gait first.
    """

    def __init__(self, pending, scales, origin, continuation: bool):
        self.pending = list(pending)
        self.scales = np.asarray(scales, dtype=float)
        self.origin = np.asarray(origin, dtype=float)
        self.continuation = continuation
        self.seeds = {n: {} for n in PHASES}  # phase -> id -> (coords, seed or loader)

    def _coords(self, values) -> np.ndarray:
        return np.asarray(values, dtype=float) / self.scales

    def add(self, pid: str, values, phase: str, seed) -> None:
        """A converged phase that may start its neighbours (``seed`` a PhaseResult or a
        callable returning one or None)."""
        self.seeds[phase][pid] = (self._coords(values), seed)

    def _nearest(self, phase, c):
        best = None
        for pid, (cc, _) in self.seeds[phase].items():
            d = float(np.linalg.norm(cc - c))
            if d <= NEIGHBOUR_RADIUS and (best is None or d < best[0]):
                best = (d, pid)
        return best

    def _seed(self, phase, pid):
        coords, s = self.seeds[phase][pid]
        if callable(s):
            s = s()
            if s is None:
                del self.seeds[phase][pid]
                return None
            self.seeds[phase][pid] = (coords, s)
        return s

    def next(self):
        """(point, seeds, neighbour ids) of the next point to solve, or None."""
        if not self.pending:
            return None
        origin = self._coords(self.origin)

        def to_origin(p):
            return float(np.linalg.norm(self._coords(p.values) - origin))

        while True:
            best, choice = None, None
            if self.continuation:
                for p in self.pending:
                    c = self._coords(p.values)
                    near = [self._nearest(ph, c) for ph in PHASES]
                    found = [n for n in near if n is not None]
                    if not found:
                        continue
                    key = (len(PHASES) - len(found), max(n[0] for n in found), to_origin(p))
                    if best is None or key < best:
                        best, choice = key, (p, near)
            if choice is None:
                p = min(self.pending, key=to_origin)
                self.pending.remove(p)
                return p, (None,) * len(PHASES), ("",) * len(PHASES)
            p, near = choice
            seeds, ids, stale = [], [], False
            for ph, n in zip(PHASES, near):
                s = self._seed(ph, n[1]) if n is not None else None
                if n is not None and s is None:
                    stale = True  # a neighbour whose file could not be read: choose again
                seeds.append(s)
                ids.append(n[1] if s is not None else "")
            if stale:
                continue
            self.pending.remove(p)
            return p, tuple(seeds), tuple(ids)


# --------------------------------------------------------------------------------------
# progress
# --------------------------------------------------------------------------------------
@dataclass
class SweepProgress:
    """State of a sweep for a progress display.

    Attributes
    ----------
    total : int
        Points of the grid.
    done : int
        Points of the grid with a row (skipped ones from a previous run included).
    converged, failed, infeasible : int
        Among them (failed: not converged or error).
    skipped : int
        Rows found from a previous run.
    running : int
        Points being solved.
    elapsed_s : float
        Since the start of this run (s).
    remaining_s : float or None
        Estimate (s): the points still to solve (those in flight included) times the mean
        time per point so far, over the number of workers.
    last : dict or None
        The row of the point that just finished, or None (a periodic update).
    """

    total: int
    done: int = 0
    converged: int = 0
    failed: int = 0
    infeasible: int = 0
    skipped: int = 0
    running: int = 0
    elapsed_s: float = 0.0
    remaining_s: float | None = None
    last: dict | None = None


def _clock(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class ProgressDisplay:
    """Progress of a sweep on a stream: a bar redrawn in place on a terminal, else one line
    per finished point (for logs and CI)."""

    WIDTH = 24

    def __init__(self, stream=None, tty: bool | None = None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self._drawn = False

    def counters(self, s: SweepProgress) -> str:
        return (f"{s.done}/{s.total} points | {s.converged} converged, {s.failed} failed, "
                f"{s.infeasible} infeasible | {s.running} running | {_clock(s.elapsed_s)} elapsed, "
                f"~{_clock(s.remaining_s)} left")

    def __call__(self, s: SweepProgress) -> None:
        if self.tty:
            if s.last is not None and s.last["status"] in ("not converged", "error"):
                self._line(f"{s.last['id']}: {s.last['status']}: {s.last['message'][:200]}")
            filled = int(self.WIDTH * s.done / max(s.total, 1))
            bar = "#" * filled + "-" * (self.WIDTH - filled)
            self.stream.write(f"\r\x1b[2Ksweep [{bar}] {self.counters(s)}")
            self._drawn = True
            self.stream.flush()
        elif s.last is not None:
            r = s.last
            what = r["status"]
            if r["status"] == "converged":
                what += f", E = {r['step_energy_J']:.1f} J, {r['steady_power_W']:.0f} W"
            elif r["message"]:
                what += f": {r['message'][:200]}"
            where = f" ({r['worker']}, {r['solve_seconds']:.1f} s)" if r.get("worker") else ""
            self.stream.write(f"[{s.elapsed_s:7.1f} s] {r['id']}: {what}{where} | {self.counters(s)}\n")
            self.stream.flush()

    def _line(self, text):
        self.stream.write(("\r\x1b[2K" if self._drawn else "") + text + "\n")

    def close(self):
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False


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
        """Every feasible point converged."""
        return all(r["status"] in ("converged", "infeasible", CERTIFIED) for r in self.rows)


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
              connect_timeout_s: float = CONNECT_TIMEOUT_S, bip=None, warn=None) -> SweepResult:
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
    from ..model import BipModel

    if workers is not None and scheduler is not None:
        raise BipOptError("--workers applies to the local cluster; with --scheduler the cluster's workers are used")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise BipOptError(f"--workers = {workers}: must be an integer >= 1")
    if not (connect_timeout_s > 0):
        raise BipOptError(f"--connect-timeout = {connect_timeout_s}: must be > 0 s")
    if scheduler is not None:
        check_scheduler_address(scheduler)
    else:  # our own cluster: as many workers as the cores and the memory hold, each mesh within its share
        from ..resources import cap_processes, check_mesh_fits, usable_cores

        check_mesh_fits(cfg.solver.max_nodes, cfg.solver.nodes)  # one solve must fit; then as many as fit
        workers = cap_processes(workers or usable_cores(), "--workers", cfg.solver.max_nodes, warn or io_warn,
                                default=workers is None)
    t0 = time.perf_counter()
    bip = bip or BipModel()
    settings = user_settings(cfg)
    identity = sweep_identity(cfg)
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
    client = cluster = None
    try:
        manifest = sd.read_manifest()  # under the lock: what a run that just ended wrote
        sd.check_configuration(manifest, identity)
        rows = sd.read_rows()
        redo = ("not converged", "error", CERTIFIED) if retry else ()
        todo = [p for p in points if p.id not in rows or rows[p.id]["status"] in redo]
        skipped = len(points) - len(todo)
        feasible = [p for p in todo if p.infeasible is None]
        for p in feasible:  # a point's folder is replaced when it is solved again: refuse now, not after the solve
            folder = sd.points / p.id
            why = not_ours(folder, "point directory") if folder.is_dir() and any(folder.iterdir()) else None
            if why:
                raise BipOptError(why)
        if feasible:
            try:
                client, cluster = _connect(workers, scheduler, connect_timeout_s)
            except BaseException:  # nothing written yet: leave no trace
                lock.release()
                remove_dirs(created)
                raise
        manifest = manifest or {"format": FORMAT, "configuration": identity, "config_toml": _toml(cfg), "runs": []}
        manifest["grid"] = grid.to_dict()
        manifest["runs"].append({"run_id": run_id, "started_utc": _now(), "grid": grid.to_dict(),
                                 "continuation": continuation, "retry": retry,
                                 "cluster": scheduler or f"LocalCluster({_nworkers(client) if client else 0} workers)",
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
                _solve_all(client, sd, feasible, points, rows, grid, cfg, continuation, bip, tally, progress,
                           used)
        except KeyboardInterrupt:
            result = _result(sd, points, rows, tally, used, run_id, t0)
            _finish_manifest(sd, manifest, result, "interrupted")
            raise SweepInterrupted(result) from None
        result = _result(sd, points, rows, tally, used, run_id, t0)
        _finish_manifest(sd, manifest, result, "finished")
        return result
    finally:
        if client is not None:
            _close(client, cluster)
        lock.release()


def _toml(cfg) -> str:
    from .config import to_toml

    return to_toml(cfg, "configuration of the sweep (V, L, k: the values of each point)")


def _result(sd, points, rows, tally, used, run_id, t0) -> SweepResult:
    return SweepResult(sd.path, [rows[p.id] for p in points if p.id in rows], tally.solved, tally.skipped,
                       time.perf_counter() - t0, sorted(set(used)), run_id)


def _finish_manifest(sd, manifest, result: SweepResult, state: str) -> None:
    run = manifest["runs"][-1]
    run.update(state=state, ended_utc=_now(), solved=result.solved, seconds=result.seconds,
               workers=result.workers)
    sd.write_manifest(manifest)


def _nworkers(client) -> int:
    return len(client.nthreads())


#: address schemes of a Dask scheduler whose location is host:port
_HOST_PORT_SCHEMES = ("tcp", "tls", "ws", "wss")


def check_scheduler_address(address: str) -> None:
    """Refuse at once a ``--scheduler`` address that no scheduler can have.

    Dask's form is ``scheme://host:port`` (``tcp://`` when no scheme is given); a
    malformed one would otherwise be found out only after the connect timeout.

    Raises
    ------
    BipOptError
        Naming the address and what is wrong with it.
    """
    from distributed.comm import registry
    from distributed.comm.addressing import parse_address

    form = "expected tcp://HOST:PORT (or tls://, ws://, wss://; a port in 1-65535)"
    try:
        scheme, loc = parse_address(address, strict=False)
        registry.get_backend(scheme)
    except ValueError as exc:
        raise BipOptError(f"--scheduler = {address!r}: not a Dask scheduler address ({exc}); {form}") from None
    if scheme not in _HOST_PORT_SCHEMES:
        return  # inproc://, ucx://: their own location formats
    host, sep, port = loc.rpartition(":")
    if not sep or not host.strip("[]") or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise BipOptError(f"--scheduler = {address!r}: not a Dask scheduler address (location {loc!r}); {form}")


def _connect(workers, scheduler, timeout_s):
    """(client, cluster): a client of ``scheduler``, or of a new LocalCluster (cluster None
    for an external scheduler, which is not ours to close)."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise BipOptError(f"cannot connect to the Dask scheduler --scheduler {scheduler}: "
                              f"{exc or type(exc).__name__} (waited {timeout_s:g} s)") from None
        client.register_plugin(SweepWorkerPlugin(ignore_sigint=False))
        return client, None
    import dask

    from ..resources import usable_cores

    n = workers or usable_cores()
    # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which makes glibc give
    # memory back at nearly every free: the solver's many small arrays then run 1.6x slower
    # (docs/sweep.md); the workers get the allocator's defaults instead.  Their logs are kept
    # to CRITICAL: a worker stopped in the middle of a heartbeat (Ctrl-C) logs an ERROR with a
    # traceback, and what goes wrong in a task is recorded in its row anyway
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.CRITICAL)
    try:
        client = Client(cluster, set_as_default=False)
        client.register_plugin(SweepWorkerPlugin(ignore_sigint=True))
    except BaseException:
        cluster.close()
        raise
    return client, cluster


def _close(client, cluster) -> None:
    """Close the client; stop a local cluster's workers at once (a worker busy with a point
    would otherwise be given seconds to finish it), then the cluster.  On an external
    cluster, unregister the worker plugin (its workers keep the model they built)."""
    import contextlib

    if cluster is None:  # not our cluster: leave it as we found it
        with contextlib.suppress(Exception):
            client.unregister_worker_plugin(SweepWorkerPlugin.name)
    with contextlib.suppress(Exception):
        client.close(timeout=5)
    if cluster is not None:
        with contextlib.suppress(Exception):
            cluster.sync(_stop_nannies, cluster, 0.5)
        with contextlib.suppress(Exception):
            cluster.close(timeout=10)


async def _stop_nannies(cluster, timeout: float) -> None:
    import asyncio

    await asyncio.gather(*(w.close(timeout=timeout) for w in list(cluster.workers.values())),
                         return_exceptions=True)


def _solve_all(client, sd, feasible, points, rows, grid, cfg, continuation, bip, tally, progress, used):
    """The client's loop: keep every worker busy, write each point as it finishes."""
    from distributed import as_completed

    say = progress or (lambda s: None)
    planner = _Planner(feasible, grid.scales(), (cfg.gait.speed_m_s, cfg.gait.step_length_m, cfg.gait.dsp_fraction),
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
    mass, g = bip.total_mass, bip.gravity
    in_flight = {}
    done = as_completed(loop=client.loop)
    last_tick = 0.0
    say(tally.progress(0, len(feasible)))
    capacity, counted = 1, -math.inf
    while planner.pending or in_flight:
        if time.perf_counter() - counted > 1.0:  # the cluster may grow or shrink
            capacity, counted = max(1, _nworkers(client)), time.perf_counter()
        while len(in_flight) < capacity:
            nxt = planner.next()
            if nxt is None:
                break
            p, seeds, ids = nxt
            task = PointTask(p.id, p.cfg, p.specs, seeds, ids)
            fut = client.submit(solve_point, task, key=f"bip-opt-{p.id}-{uuid.uuid4().hex[:8]}", pure=False)
            in_flight[fut] = (p, ids)
            done.add(fut)
        finished = done.next_batch(block=False)
        for fut in finished:
            p, ids = in_flight.pop(fut)
            try:
                out = fut.result()
            except Exception as exc:  # the task itself failed (a worker died: KilledWorker, ...)
                out = {"id": p.id, "error": f"{type(exc).__name__}: {exc}", "seconds": None, "worker": ""}
            row = point_row(p, out, ids, mass, g)
            sd.write_point(p, out, row)
            rows[p.id] = row
            sd.write_rows(rows)
            tally.solved += 1
            tally.task_seconds += out.get("seconds") or 0.0
            if out.get("worker"):
                used.append(out["worker"])
            for phase, ph in zip(PHASES, out.get("phases", [])):
                if ph["seed"] is not None:
                    planner.add(p.id, p.values, phase, ph["seed"])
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
