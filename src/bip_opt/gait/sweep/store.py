"""The sweep directory: one ``sweep.csv`` row per point (:data:`CSV_COLUMNS`), each point's
phase files and ``summary.json``, and ``continuation.npz``, the solution that starts its
neighbours; written atomically, all or nothing per point (:class:`SweepDirectory`).
"""

from __future__ import annotations

import csv
import datetime
import io as _io
import json
import math
import os
from pathlib import Path

import numpy as np

from ...errors import BipOptError
from ...io import StagedDirectory, atomic_write, write_summary
from ..config import defaults
from ..nlp import motion_arrays, motion_from_arrays
from ..phase import PhaseResult
from ..report import write_phase_file
from ..sequence import run_summary
from .grid import Point


PHASES = ("cyclic_dsp", "cyclic_ssp")
FORMAT = "bip-opt sweep 1"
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
) + (
    "opt_status", "opt_message", "opt_start", "opt_neighbour", "opt_total_cost", "opt_initial_total_cost",
    "opt_step_energy_J", "opt_steady_power_W", "opt_cost_of_transport", "opt_max_abs_torque_Nm",
    "opt_max_tangential_ratio", "opt_active_bounds", "opt_active_conditions", "opt_kkt", "opt_iterations",
    "opt_evaluations", "opt_seconds",
)  # fmt: skip
#: the columns of a sweep.csv written before the ``opt_`` columns (read as such, the ``opt_``
#: cells empty)
FIXED_COLUMNS = CSV_COLUMNS[:CSV_COLUMNS.index("opt_status")]
#: ``opt_status`` of a point whose transition optimization (``--optimize-transitions``)
#: found no walkable start: neither the configured transitions nor a neighbour's optimized
#: ones could be solved there (the search's status 3)
NO_START = "no walkable start"


# --------------------------------------------------------------------------------------
# rows
# --------------------------------------------------------------------------------------
def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _base_row(p: Point) -> dict:
    row = dict.fromkeys(CSV_COLUMNS, "")
    row.update(id=p.id, speed_m_s=p.speed_m_s, step_length_m=p.step_length_m, dsp_fraction=p.dsp_fraction)
    return row


def infeasible_row(p: Point) -> dict:
    row = _base_row(p)
    row.update(status="infeasible", converged=False, message=p.infeasible, finished_utc=utc_now())
    return row


def _step_figures(entries, p: Point, mass_kg: float, gravity: float) -> dict:
    """Step energy, steady power, cost of transport, largest torque and friction ratio of the
    two phases' summary entries."""
    E = sum(x["energy_J"] for x in entries)
    T = p.step_length_m / p.speed_m_s
    return {"step_energy_J": E, "period_s": T, "steady_power_W": E / T,
            "cost_of_transport": E / (mass_kg * gravity * p.step_length_m),
            "max_abs_torque_Nm": max(max(x["max_abs_torque_Nm"]) for x in entries),
            "max_tangential_ratio": max(max(x["max_tangential_ratio"].values()) for x in entries)}


def optimized_columns(opt: dict, p: Point, mass_kg: float, gravity: float) -> dict:
    """The ``opt_`` cells of a point from the ``optimized`` block of :func:`solve_point`."""
    block = opt["summary"]
    status = "converged" if block["success"] else NO_START if block["status"] == 3 else "not converged"
    row = {"opt_status": status, "opt_message": block["message"], "opt_start": opt["start"],
           "opt_neighbour": opt.get("neighbour", ""), "opt_total_cost": block["total_cost"],
           "opt_initial_total_cost": block["initial_total_cost"],
           "opt_active_bounds": ";".join(f"{q['name']}={q['active_bound']}" for q in block["parameters"]
                                         if q["active_bound"]),
           "opt_active_conditions": ";".join(c["name"] for c in block["posture_conditions"] if c["active"]),
           "opt_kkt": block["max_scaled_projected_gradient"], "opt_iterations": block["iterations"],
           "opt_evaluations": block["evaluations"], "opt_seconds": opt["seconds"]}
    if opt["entries"]:
        f = _step_figures(opt["entries"], p, mass_kg, gravity)
        row.update({f"opt_{k}": v for k, v in f.items() if k != "period_s"})
    return row


def point_row(p: Point, out: dict, neighbours, mass_kg: float, gravity: float) -> dict:
    """The CSV row of a solved point from :func:`solve_point`'s output.

    Step energy E = E_DSP + E_SSP (J); period T = L / V (s); steady power E / T (W);
    cost of transport E / (m g L) (-), with the robot's mass m (kg) and g (m/s^2).
    """
    row = _base_row(p)
    row.update(worker=out.get("worker", ""), solve_seconds=out.get("seconds", ""), finished_utc=utc_now())
    if "error" in out:
        row.update(status="error", converged=False, message=out["error"])
        return row
    if out.get("optimized") is not None:
        row.update(optimized_columns(out["optimized"], p, mass_kg, gravity))
    e = {ph["entry"]["name"]: ph["entry"] for ph in out["phases"]}
    dsp, ssp = e["cyclic_dsp"], e["cyclic_ssp"]
    ok = dsp["converged"] and ssp["converged"]
    bad = [f"{n}: {x['message']}" for n, x in e.items() if not x["converged"]]
    # a phase that no path solved and whose feasibility NLP certifies no motion (docs/ocp.md)
    certified = any(x.get("infeasible") for x in e.values() if not x["converged"])
    row.update(
        status="converged" if ok else CERTIFIED if certified else "not converged", converged=ok,
        message="; ".join(bad) or "converged",
        dsp_converged=dsp["converged"], ssp_converged=ssp["converged"],
        dsp_cost=dsp["cost"], dsp_energy_J=dsp["energy_J"], ssp_cost=ssp["cost"], ssp_energy_J=ssp["energy_J"],
        **_step_figures((dsp, ssp), p, mass_kg, gravity),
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


_INT_COLUMNS = {"dsp_newton_iterations", "ssp_newton_iterations", "opt_iterations", "opt_evaluations"}
_STR_COLUMNS = {"id", "status", "message", "dsp_start", "ssp_start", "dsp_neighbour", "ssp_neighbour",
                "worker", "finished_utc", "opt_status", "opt_message", "opt_start", "opt_neighbour",
                "opt_active_bounds", "opt_active_conditions"}


def read_csv(path) -> list:
    """Rows of a ``sweep.csv``, typed (floats, ints, booleans; None for empty cells).

    Raises
    ------
    BipOptError
        Unreadable, or not a sweep CSV (its header is not :data:`CSV_COLUMNS`, or
        :data:`FIXED_COLUMNS` for a table written before the ``opt_`` columns: their cells
        are then empty).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BipOptError(f"cannot read {path}: {getattr(exc, 'strerror', None) or exc}") from None
    reader = csv.reader(_io.StringIO(text))
    header = next(reader, None)
    if header is None or tuple(header) not in (CSV_COLUMNS, FIXED_COLUMNS):
        raise BipOptError(f"{path} is not a sweep table of this version (its header differs from "
                          f"bip_opt.gait.sweep.CSV_COLUMNS)")
    columns = tuple(header)
    rows = []
    for n, cells in enumerate(reader, start=2):
        if len(cells) != len(columns):
            raise BipOptError(f"{path}, line {n}: {len(cells)} cells, expected {len(columns)}")
        row = {c: "" if c in _STR_COLUMNS else None for c in CSV_COLUMNS[len(columns):]}
        for c, v in zip(columns, cells):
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
def _differences(a, b, prefix="", added=None) -> list:
    """Keys whose values differ between two nested dicts, as "key: a -> b".  A key
    absent from ``a`` (the directory's) that holds in ``b`` its value of ``added`` (the
    shipped defaults) is not a difference: it was added to the configuration after the
    directory was made, and its default is what the earlier version did (the free
    timing's ranges, fixed; the decelerating double support's "auto" duration)."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k, "(absent)"), b.get(k, "(absent)")
        ref = added.get(k) if isinstance(added, dict) else None
        if isinstance(x, dict) and isinstance(y, dict):
            out += _differences(x, y, f"{prefix}{k}.", ref)
        elif x == "(absent)" and ref is not None and y == ref:
            continue
        elif x == "(absent)" and isinstance(y, dict) and isinstance(ref, dict) and not _differences({}, y, "", ref):
            continue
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
        diff = _differences(manifest.get("configuration", {}), identity, added=defaults())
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
                summary = run_summary(list(p.specs), entries, out["seconds"], 1, p.cfg, stage.run_id)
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
                if out.get("optimized") is not None:
                    self._write_optimized(stage, p, out)
            stage.commit()

    def _write_optimized(self, stage, p: Point, out: dict) -> None:
        """``points/<id>/optimized_gait.toml`` and ``points/<id>/optimized/``: the cyclic step at
        the optimized transitions, a results directory like ``bip-opt step``'s (its phase
        files and summary.json with the ``transition_optimization`` block)."""
        opt = out["optimized"]
        if opt["toml"]:
            text = opt["toml"].encode()
            atomic_write(stage.path / "optimized_gait.toml", lambda fh: fh.write(text))
        if not opt["entries"]:
            return
        with StagedDirectory(stage.path / "optimized", what="results directory") as inner:
            for spec, arrays in zip(opt["specs"], opt["arrays"]):
                write_phase_file(inner.path / f"{spec.name}.npz", spec, arrays, run_id=inner.run_id)
            summary = run_summary(list(opt["specs"]), opt["entries"], opt["seconds"], 1, opt["cfg"], inner.run_id)
            summary.update(success=bool(summary["success"] and opt["summary"]["success"]),
                           transition_optimization={"cyclic": opt["summary"]},
                           sweep_point={"id": p.id, "speed_m_s": p.speed_m_s, "step_length_m": p.step_length_m,
                                        "dsp_fraction": p.dsp_fraction, "optimized": True})
            write_summary(inner.path / "summary.json", summary)
            inner.commit()

    def read_optimized_values(self, p: Point) -> dict | None:
        """The optimized transition values (name -> value) of a point solved with
        ``--optimize-transitions`` whose search converged, or None."""
        f = self.points / p.id / "optimized" / "summary.json"
        try:
            block = json.loads(f.read_text(encoding="utf-8"))["transition_optimization"]["cyclic"]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if not block.get("success"):
            return None
        return {q["name"]: q["value"] for q in block["parameters"]}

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
