"""Walking up and down a slope at the shipped gait (docs/gait.md, "Slopes"; docs/results.md).

For each inclination (degrees, positive uphill) the cyclic step (``bip-opt step cyclic``
with ``gait.slope_deg``), its transition values the shipped ones (the trunk upright in the
world): refused before any solve (the key and the message), or solved: per phase converged
or not, J, the energy ∫Σ|φ̇τ| and the mesh; per slope the step's energy, its cost of
transport E / (m g L), and the joints' net work ∫ τ·φ̇ over the cycle beside the potential
energy the robot gains, m g L sin(slope) (their difference measures the discretization:
nothing in the kernels states this balance).  With ``--optimize`` the cyclic step again
with its transitions optimized (``--optimize-transitions``, the shipped bounds), from the
same configuration.  With ``--walks`` the walk (start, cyclic step, deceleration, stop) at
those inclinations.  The times are one run's on two workers: not a speed benchmark.

    python benchmarks/bench_slopes.py [--slopes -8,-6,-4,-2,0,2,4,6,8] [--optimize]
        [--walks -3,3] [--out benchmarks/results/slopes.json] [--jobs 2]
"""

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from bip_opt.errors import ConfigError
from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, solve_phases, walk_specs
from bip_opt.model import BipModel


def phase_row(e) -> dict:
    keep = ("converged", "solution", "message", "cost", "energy_J", "mesh_nodes", "max_abs_torque_Nm",
            "max_closure_residual_m", "closure_treatment")
    return {k: e.get(k) for k in keep if k in e}


def net_work(arrays) -> float:
    """∫ τ·φ̇ dt (J) over a phase's nodes (trapezoid)."""
    return float(np.trapezoid(np.sum(arrays["tau"] * arrays["joint_rates"], axis=1), arrays["t"]))


def solve(bip, cfg, specs, jobs) -> dict:
    t0 = time.perf_counter()
    outcomes = solve_phases(bip, cfg, specs, workers=jobs)
    entries = [o.entry for o in outcomes]
    energy = sum(e["energy_J"] for e in entries)
    return {"converged": all(e["converged"] for e in entries),
            "phases": {e["name"]: phase_row(e) for e in entries},
            "energy_J": energy, "net_work_J": sum(net_work(o.arrays) for o in outcomes),
            "cost": sum(e["cost"] for e in entries), "seconds": time.perf_counter() - t0}


def case(bip, cfg, build, jobs) -> dict:
    try:
        specs = build(bip, cfg)
    except ConfigError as e:
        return {"refused": True, "key": e.key, "message": str(e)}
    return {"refused": False, **solve(bip, cfg, specs, jobs)}


def optimized(bip, cfg, jobs) -> dict:
    from bip_opt.gait.optimize import optimized_step

    t0 = time.perf_counter()
    try:
        specs, cfg_opt, results, extra = optimized_step(bip, cfg, workers=jobs)
    except ConfigError as e:
        return {"refused": True, "key": e.key, "message": str(e)}
    block = extra["summary"]["transition_optimization"]["cyclic"]
    outcomes = results  # the phases' PhaseOutcome at the optimum
    entries = [o.entry for o in outcomes]
    return {"refused": False, "success": block["success"], "message": block.get("message"),
            "converged": all(e["converged"] for e in entries), "total_cost": block["total_cost"],
            "phases": {e["name"]: phase_row(e) for e in entries},
            "energy_J": sum(e["energy_J"] for e in entries), "net_work_J": sum(net_work(o.arrays) for o in outcomes),
            "active_bounds": {p["name"]: p["active_bound"] for p in block["parameters"] if p["active_bound"]},
            "values": {p["name"]: p["value"] for p in block["parameters"]},
            "seconds": time.perf_counter() - t0}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--slopes", default="-8,-6,-4,-2,0,2,4,6,8")
    ap.add_argument("--optimize", action="store_true")
    ap.add_argument("--walks", default="")
    ap.add_argument("--out", default="benchmarks/results/slopes.json")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    slopes = [float(s) for s in a.slopes.split(",") if s]
    walks = [float(s) for s in a.walks.split(",") if s]
    base = load_config()
    L = base.gait.step_length_m
    out = {"benchmark": "the cyclic step on a slope at the shipped gait", "speed_m_s": base.gait.speed_m_s,
           "step_length_m": L, "jobs": a.jobs, "cyclic": {}, "optimized": {}, "walks": {}}
    for deg in slopes:
        bip = BipModel(slope_rad=math.radians(deg))
        m, g = bip.total_mass, bip.gravity
        cfg = load_config(overrides={"gait": {"slope_deg": deg}})
        climb = m * g * L * math.sin(math.radians(deg))
        row = case(bip, cfg, cyclic_step_specs, a.jobs)
        row.update(potential_energy_gain_J=climb)
        if not row["refused"]:
            row["cost_of_transport"] = row["energy_J"] / (m * g * L)
        out["cyclic"][f"{deg:g}"] = row
        print(f"slope {deg:+g} deg: " + (f"refused ({row['key']})" if row["refused"] else
              f"converged {row['converged']}, E = {row['energy_J']:.1f} J, net work {row['net_work_J']:.2f} J "
              f"(m g L sin a = {climb:.2f} J), {row['seconds']:.0f} s"), flush=True)
        if a.optimize and row["refused"]:  # the search starts at the configured transitions
            out["optimized"][f"{deg:g}"] = {"refused": True, "key": row["key"], "message": row["message"]}
        elif a.optimize:
            opt = optimized(bip, cfg, a.jobs)
            opt.update(potential_energy_gain_J=climb)
            out["optimized"][f"{deg:g}"] = opt
            print("  optimized: " + (f"refused ({opt['key']})" if opt["refused"] else
                  f"success {opt['success']}, E = {opt['energy_J']:.1f} J, net work {opt['net_work_J']:.2f} J, "
                  f"{opt['seconds']:.0f} s"), flush=True)
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    for deg in walks:
        bip = BipModel(slope_rad=math.radians(deg))
        cfg = load_config(overrides={"gait": {"slope_deg": deg}})
        row = case(bip, cfg, walk_specs, a.jobs)
        out["walks"][f"{deg:g}"] = row
        print(f"walk at {deg:+g} deg: " + (f"refused ({row['key']})" if row["refused"] else
              f"converged {row['converged']}, E = {row['energy_J']:.1f} J, {row['seconds']:.0f} s"), flush=True)
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
