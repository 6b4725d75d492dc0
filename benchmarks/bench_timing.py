"""Free timing (issue 32, docs/ocp.md "Free timing"): the Hamiltonian's gradient in each free
duration against central differences of J*, and the optimized cyclic step and walk with
free timing beside the same optimizations with the timing fixed (JSON).

    python benchmarks/bench_timing.py --part gradients [--out FILE]
    python benchmarks/bench_timing.py --part step [--workers 2] [--out FILE]
    python benchmarks/bench_timing.py --part step_wide [--workers 2] [--out FILE]
    python benchmarks/bench_timing.py --part walk [--workers 2] [--out FILE]

``gradients``: on fixed 21-node meshes (the polynomial direct stage, whose fixed meshes are
``solver.nodes`` per piece; the double supports with the exact closure), dJ*/dz
from the Hamiltonian at the pieces' ends against (J*(z + h) - J*(z - h)) / 2h, h = 1e-3 of
each range, for k and epsilon (the cyclic step; with the hips given as numbers, so that k
moves the timing alone, and with the "auto" hips that follow k) and for the start's, the
decelerating double support's and the stop's durations (the walk's three end phases).

``step_wide``: the free-timing cyclic step with k in [0.05, 0.40] and epsilon in [0.02,
0.10] (the heel rocker within the double support held by the search's condition).

``step`` and ``walk``: ``bip-opt step cyclic`` / ``bip-opt walk --optimize-transitions
--config examples/free_timing.toml``, and the same configuration with every duration fixed
at its configured value (the timing's ranges collapsed); the walk also beside the fixed
walk (the shipped configuration) and the paper.  One run of each (an optimization is one
long computation; its figures are not timings to take medians of).  ``step`` also checks
dJ*/dk at the optimum against a central difference of J* on the fixed meshes.
"""

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bip_opt.gait import optimize as O
from bip_opt.gait.breakdown import phase_breakdown
from bip_opt.gait.config import load_config, with_values
from bip_opt.gait.optimize.run import end_specs
from bip_opt.gait.sequence import cyclic_step_specs, solve_phases, walk_specs
from bip_opt.model import BipModel
from bip_opt.urdf import ACTUATED_JOINTS

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "free_timing.toml"
#: the paper's energies (Table 2 of docs/results.md)
PAPER = {"start_ssp": 81.9, "cyclic_dsp": 96.3, "cyclic_ssp": 109.5, "decel_dsp": 112.1, "stop_ssp": 105.1}


def fixed_timing():
    """The example's configuration with the ranges of the durations collapsed (low = high:
    fixed) and the durations the shipped configuration's (the example's start is 0.75 s, the
    middle of its range, where its search begins)."""
    collapsed = {}
    for name in O.TIMING_KEYS:
        table, key = name.split(".")
        collapsed.setdefault(f"{table}_bounds", {})[key] = [0.0, 0.0]
    return load_config(EXAMPLE, overrides=collapsed | {"start": {"duration_s": load_config().start.duration_s}})


def gradient_rows(bip, cfg, sections, build_specs, only_timing: bool, workers: int, label: str,
                  params=None, error_control: bool = False, h: float = 1e-3) -> list:
    if params is None:
        params = O.free_parameters(cfg, sections)
    if only_timing:
        params = tuple(p for p in params if p.name in O.TIMING_KEYS)
    problem = O.TransitionProblem(bip, cfg, params, build_specs, workers)
    v0 = O.current_values(cfg, params)
    z = problem.to_z(v0)
    n = len(params)
    points = [v0] + [problem.from_z(z + s * h * np.eye(n)[i]) for i in range(n) for s in (1.0, -1.0)]
    t0 = time.perf_counter()
    base, *pairs = problem.evaluate_many(points, error_control=error_control)
    seconds = time.perf_counter() - t0
    if not base.success or not all(e.success for e in pairs):  # recorded (the other parts still written)
        why = "; ".join(e.message[:300] for e in [base] + pairs if not e.success)
        print(f"{label}: not every solve converged: {why}", flush=True)
        return [{"case": label, "values": [p.name for p in params], "at": v0.tolist(), "failed": why,
                 "seconds_for_case": seconds}]
    g = base.grad * problem.span
    rows = []
    for i, p in enumerate(params):
        up, down = pairs[2 * i], pairs[2 * i + 1]
        # at a bound from_z clips the step outside the range: a one-sided difference there
        side = "low" if z[i] - h < 0.0 else "high" if z[i] + h > 1.0 else None
        fd = ((up.cost - base.cost) / h if side == "low" else (base.cost - down.cost) / h if side == "high"
              else (up.cost - down.cost) / (2 * h))
        r_h = sorted({e.entry["weights"]["r_h"] for ev in (base, up, down) for e in ev.results if e.entry["kind"] == "DSP"})
        rows.append({"case": label, "value": p.name, "at": float(v0[i]), "range": [p.lo, p.hi],
                     "double_support_r_h_of_the_three_solves": r_h,
                     "difference": f"one-sided (at the {side} bound)" if side else "central",
                     "hamiltonian_dJ_dz": float(g[i]), "central_difference_dJ_dz": float(fd),
                     "relative_difference": float(abs(g[i] - fd) / abs(fd)), "step_z": h,
                     "error_control": error_control})
        print(f"{label}: {p.name}: {g[i]:.4g} against {fd:.4g} ({rows[-1]['relative_difference']:.2%})", flush=True)
    for r in base.results:
        print(f"  {r.entry['name']}: dJ*/db {r.entry['dJ_dbreaks_J_s']}, H per piece "
              f"{r.entry['hamiltonian_range_per_piece_J_s']}", flush=True)
    rows[-1]["seconds_for_case"] = seconds
    return rows


def part_gradients(bip, workers):
    # the polynomial direct stage: its fixed meshes are solver.nodes per piece (the NLP start's
    # are the NLP's own, solver.nlp_intervals over the phase, whatever solver.nodes says)
    mesh = {"direct": "polynomial"}
    base = load_config(EXAMPLE, overrides={"solver": {"nodes": 21} | mesh})
    numeric = with_values(base, {"toe_off.hip_x_m": base.toe_off.hip_x_m, "heel_touch.hip_x_m": base.heel_touch.hip_x_m})
    rows = []
    rows += gradient_rows(bip, numeric, ("gait",), cyclic_step_specs, True, workers, "cyclic step, hips as numbers")
    rows += gradient_rows(bip, base, ("gait",), cyclic_step_specs, True, workers, 'cyclic step, "auto" hips')
    fine = load_config(EXAMPLE, overrides={"solver": {"nodes": 41} | mesh})  # the same, its discretization error halved
    rows += gradient_rows(bip, fine, ("gait",), cyclic_step_specs, True, workers, 'cyclic step, "auto" hips, 41 nodes')
    rows += gradient_rows(bip, base, O.END_SECTIONS, end_specs, True, workers, "walk's end phases")
    rows += gradient_rows(bip, fine, O.END_SECTIONS, end_specs, True, workers, "walk's end phases, 41 nodes")
    finer = load_config(EXAMPLE, overrides={"solver": {"nodes": 81} | mesh})  # the fixed meshes' difference converging
    rows += gradient_rows(bip, finer, O.END_SECTIONS, end_specs, True, workers, "walk's end phases, 81 nodes")
    # the error-controlled solves (every switch of the active sets a mesh node, the defect held to
    # solver.tol): J* of the continuous problem, its central difference at a step 10 times longer
    # (the refined meshes' noise, about 1e-5 of J*, then stays below 0.1 % of the difference)
    for what, sections, build in (("cyclic step, hips as numbers", ("gait",), cyclic_step_specs),
                                  ("walk's end phases", O.END_SECTIONS, end_specs)):
        cfg = numeric if sections == ("gait",) else load_config(EXAMPLE, overrides={"solver": mesh})
        rows += gradient_rows(bip, cfg, sections, build, True, workers, f"{what}, error-controlled",
                              error_control=True, h=1e-2)
    # why free timing requires the exact closure: the same check with the penalty closure
    # (free_parameters refuses it, so the values are given here)
    pen = with_values(load_config(EXAMPLE, overrides={"solver": {"nodes": 21, "closure": "penalty"} | mesh,
                                                      "optimize": {"closure": "penalty"}}),
                      {"toe_off.hip_x_m": base.toe_off.hip_x_m, "heel_touch.hip_x_m": base.heel_touch.hip_x_m})
    timing = tuple(O.FreeParameter("gait", k, *getattr(pen.gait_bounds, k)) for k in ("dsp_fraction", "heel_rocker_s"))
    rows += gradient_rows(bip, pen, ("gait",), cyclic_step_specs, True, workers,
                          "cyclic step, hips as numbers, penalty closure (refused by --optimize-transitions)", timing)
    return {"mesh_nodes_per_piece": 21, "closure": "exact (but the penalty case)", "rows": rows,
            "max_relative_difference": {case: max(r.get("relative_difference", float("nan")) for r in rows
                                                  if r["case"] == case)
                                        for case in dict.fromkeys(r["case"] for r in rows)}}


def step_block(res, seconds) -> dict:
    cfg = res.cfg
    block = res.summary()
    return {"seconds": seconds, "success": res.success, "status": res.status, "message": res.message,
            "iterations": block["iterations"], "evaluations": block["evaluations"],
            "initial_total_cost": res.initial_cost, "total_cost": res.cost,
            "max_scaled_projected_gradient": block["max_scaled_projected_gradient"],
            "dsp_fraction": cfg.gait.dsp_fraction, "heel_rocker_s": cfg.gait.heel_rocker_s,
            "energy_J": {r.entry["name"]: r.entry["energy_J"] for r in res.point.results},
            "phase_costs": dict(zip([s.name for s in res.point.specs], res.costs)),
            "parameters": block["parameters"], "posture_conditions": block["posture_conditions"],
            "checks": block["checks"]}


#: ``step_wide``: the cyclic step's timing in a box that does not bind before the double support
#: does (the heel rocker within it is a condition of the search, MIN_FOOT_FLAT_S)
WIDE = {"gait_bounds": {"dsp_fraction": [0.05, 0.40], "heel_rocker_s": [0.02, 0.10]}}


def part_step_wide(bip, workers):
    return part_step(bip, workers, cases=(("free_timing_wide", load_config(EXAMPLE, overrides=WIDE)),)) | {
        "overrides": WIDE}


def part_step(bip, workers, cases=None):
    out = {}
    for label, cfg in cases or (("free_timing", load_config(EXAMPLE)), ("fixed_timing", fixed_timing())):
        t0 = time.perf_counter()
        res = O.optimize_transitions(bip, cfg, O.CYCLIC_SECTIONS, cyclic_step_specs, print, workers)
        out[label] = step_block(res, time.perf_counter() - t0)
        print(f"{label}: {out[label]['message']}; J* {res.cost:.3f}, k {res.cfg.gait.dsp_fraction:.4f}", flush=True)
        if label.startswith("free_timing") and res.success:  # dJ*/dk and d(epsilon) at the optimum, fixed meshes
            at = with_values(replace(cfg, solver=replace(cfg.solver, nodes=21, direct="polynomial")),
                             {p["name"]: p["value"] for p in out[label]["parameters"]})
            out["timing_check_at_optimum"] = gradient_rows(bip, at, ("gait",), cyclic_step_specs, True, workers,
                                                           "at the optimum")
    return out


def breakdowns(bip, cfg, results) -> dict:
    """gait.breakdown.phase_breakdown of every phase of a walk."""
    return {r.entry["name"]: phase_breakdown(r.arrays, ACTUATED_JOINTS, cfg.limits.torque_Nm,
                                             cfg.gait.min_normal_force_N, cfg.gait.friction_coefficient,
                                             bip.total_mass * bip.gravity) for r in results}


def part_walk(bip, workers, only=None):
    out = {"paper_energy_J": PAPER}
    t0 = time.perf_counter()
    fixed_cfg = load_config()
    results = solve_phases(bip, fixed_cfg, walk_specs(bip, fixed_cfg), workers=workers) if not only else []
    out["fixed_walk"] = {"seconds": time.perf_counter() - t0,
                         "energy_J": {r.entry["name"]: r.entry["energy_J"] for r in results},
                         "durations_s": {r.entry["name"]: r.entry["t1"] - r.entry["t0"] for r in results},
                         "converged": all(r.converged for r in results),
                         "breakdown": breakdowns(bip, fixed_cfg, results)}
    if only:
        del out["fixed_walk"]
    for label, cfg in (("free_timing", load_config(EXAMPLE)), ("fixed_timing", fixed_timing())):
        if only and label not in only:
            continue
        t0 = time.perf_counter()
        specs, final, results, extra = O.optimized_walk(bip, cfg, print, workers)
        summ = extra["summary"]
        out[label] = {"seconds": time.perf_counter() - t0, "success": summ["success"],
                      "energy_J": {r.entry["name"]: r.entry["energy_J"] for r in results},
                      "durations_s": {s.name: s.duration for s in specs},
                      "dsp_fraction": final.gait.dsp_fraction, "heel_rocker_s": final.gait.heel_rocker_s,
                      "dJ_dbreaks_J_s": {r.entry["name"]: r.entry["dJ_dbreaks_J_s"] for r in results},
                      "breakdown": breakdowns(bip, final, results),
                      "transition_optimization": summ["transition_optimization"]}
        e = out[label]["energy_J"]
        print(f"{label}: success {summ['success']}, total {sum(e.values()):.2f} J, durations "
              f"{out[label]['durations_s']}", flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--part", choices=("gradients", "step", "step_wide", "walk"), required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--only", nargs="+", default=None, help="walk: these cases alone (free_timing, fixed_timing), "
                    "merged into the existing --out file")
    a = ap.parse_args()
    bip = BipModel()
    t0 = time.perf_counter()
    parts = {"gradients": part_gradients, "step": part_step, "step_wide": part_step_wide, "walk": part_walk}
    body = parts[a.part](bip, a.workers, a.only) if a.only else parts[a.part](bip, a.workers)
    path = Path(a.out or f"benchmarks/results/timing_{a.part}.json")
    out = {"benchmark": f"free timing ({a.part})", "date": time.strftime("%Y-%m-%d"), "workers": a.workers,
           "config": str(EXAMPLE.relative_to(EXAMPLE.parents[1])), "seconds": time.perf_counter() - t0} | body
    if a.only and path.exists():  # the other cases as they were
        out = json.loads(path.read_text()) | body | {"rerun": {"cases": a.only, "seconds": out["seconds"],
                                                               "date": out["date"]}}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1, default=float))
    tmp.replace(path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
