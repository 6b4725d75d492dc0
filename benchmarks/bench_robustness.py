"""Robustness around the default: the cyclic step from the shipped configuration with one
change at a time (JSON: convergence, Newton steps, stages and time per case and phase).

    python benchmarks/bench_robustness.py [--runs 1] [--out benchmarks/results/robustness.json]
        [--direct polynomial|nlp]

Each case solves both phases of the cyclic step in one process, exactly as
`bip-opt step cyclic --jobs 1` does with a configuration holding that one change.
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, run
from bip_opt.model import BipModel

CASES = {
    "default": {},
    "clearance.height_m=0.03": {"clearance": {"height_m": 0.03}},
    "clearance.height_m=0.05": {"clearance": {"height_m": 0.05}},
    "clearance.height_m=0.06": {"clearance": {"height_m": 0.06}},
    "gait.speed_m_s=0.65": {"gait": {"speed_m_s": 0.65}},
    "gait.speed_m_s=0.85": {"gait": {"speed_m_s": 0.85}},
    "gait.step_length_m=0.45": {"gait": {"step_length_m": 0.45}},
    "gait.step_length_m=0.52": {"gait": {"step_length_m": 0.52}},
    "gait.friction_coefficient=0.4": {"gait": {"friction_coefficient": 0.4}},
    "gait.friction_coefficient=0.7": {"gait": {"friction_coefficient": 0.7}},
    "weights.D_lambda=0.5": {"weights": {"D_lambda": 0.5}},
    "weights.D_lambda=2": {"weights": {"D_lambda": 2.0}},
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/robustness.json")
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--direct", default="polynomial", choices=("polynomial", "nlp"),
                    help="solver.direct of every case (the indirect stage's start, docs/ocp.md)")
    a = ap.parse_args()
    bip = BipModel()
    names = a.cases.split(",") if a.cases else list(CASES)
    out = {"runs": a.runs, "direct": a.direct, "cases": {}}
    for name in names:
        over = {**CASES[name], "solver": {**CASES[name].get("solver", {}), "direct": a.direct}}
        cfg = load_config(overrides=over)
        runs = []
        for _ in range(a.runs):
            with tempfile.TemporaryDirectory() as d:
                t0 = time.perf_counter()
                summary = run(cyclic_step_specs(bip, cfg), bip, cfg, Path(d) / "out", workers=1)
                wall = time.perf_counter() - t0
            runs.append({
                "wall_seconds": wall,
                "success": summary["success"],
                "phases": {p["name"]: {
                    "converged": p["converged"], "message": p["message"], "cost": p["cost"],
                    "energy_J": p["energy_J"], "newton_iterations": p["newton_iterations"],
                    "stages": len(p["stages"]), "solve_seconds": p["solve_seconds"],
                    "warm_start_seconds": p["warm_start_seconds"], "mesh_nodes": p["mesh_nodes"],
                    "closure_treatment": p.get("closure_treatment"), "closure_fallback": p.get("closure_fallback"),
                    "max_closure_residual_m": p.get("max_closure_residual_m"),
                    "drift_rad": p["forward_sim_drift"].get("max_angle_deviation_rad"),
                    "direct_nlp": p.get("direct_nlp"), "infeasible": p.get("infeasible"),
                } for p in summary["phases"]},
            })
        out["cases"][name] = {
            "override": CASES[name],
            "success": all(r["success"] for r in runs),
            "median_wall_seconds": statistics.median(r["wall_seconds"] for r in runs),
            "runs": runs,
        }
        ph = runs[0]["phases"]
        print(f"{name:32s} {'ok' if out['cases'][name]['success'] else 'FAILED':6s} "
              f"{out['cases'][name]['median_wall_seconds']:6.1f} s  "
              + "  ".join(f"{n}: {'ok' if p['converged'] else 'FAIL'} {p['newton_iterations']} Newton"
                          + (f" ({p['closure_treatment']} closure)" if p["closure_treatment"] else "")
                          for n, p in ph.items()), flush=True)
        for n, p in ph.items():
            if not p["converged"]:
                print(f"    {n}: {p['message']}", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
