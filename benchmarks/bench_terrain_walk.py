"""A walk over mixed terrain (docs/gait.md, "Walks of several steps"; docs/results.md):
``bip-opt walk --config examples/terrain_walk.toml`` (the start; a level step over a 0.05 m
bell (27) with a 0.01 m margin; a step onto a 0.05 m stair; the step that brings the rear foot up; a level step on
it; the deceleration; the stop), through the library on two workers.  Per phase:
converged or not and why, the solution written, the energy, the mesh, the obstacles'
clearance; the walk's total energy, success and time (one run: not a speed benchmark).

    python benchmarks/bench_terrain_walk.py [--out benchmarks/results/terrain_walk.json] [--keep DIR]
    python benchmarks/bench_terrain_walk.py --config examples/stair_walk.toml --out benchmarks/results/stair_walk.json
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import run, walk_specs
from bip_opt.model import BipModel

CONFIG = Path(__file__).resolve().parents[1] / "examples" / "terrain_walk.toml"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/terrain_walk.json")
    ap.add_argument("--keep", default=None, help="results directory to keep (default: a temporary one)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--config", default=str(CONFIG), help="the walk's gait TOML (default: examples/terrain_walk.toml)")
    a = ap.parse_args()
    bip = BipModel()
    cfg = load_config(a.config)
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(a.keep) if a.keep else Path(tmp) / "walk"
        t0 = time.perf_counter()
        summary = run(walk_specs(bip, cfg), bip, cfg, out_dir, workers=a.jobs)
        seconds = time.perf_counter() - t0
    keep = ("name", "converged", "solution", "message", "energy_J", "cost", "mesh_nodes", "max_closure_residual_m",
            "max_clearance_violation_m")
    phases = [{**{k: p.get(k) for k in keep},
               "obstacles": [{"label": o["zone"]["label"], "shape": o["zone"]["shape"],
                              "min_clearance_m": o["min_clearance_m"], "clear": o["clear"]}
                             for o in p.get("obstacles") or []]} for p in summary["phases"]]
    record = {"benchmark": "a walk of several steps", "config": Path(a.config).name, "jobs": a.jobs,
              "success": summary["success"], "total_energy_J": summary["total_energy_J"],
              "total_duration_s": summary["total_duration_s"], "seconds": seconds, "phases": phases}
    Path(a.out).write_text(json.dumps(record, indent=1) + "\n")
    for p in phases:
        print(f"{p['name']}: converged {p['converged']} ({p['solution']}), E = {p['energy_J']:.1f} J")
    print(f"success {summary['success']}, {summary['total_energy_J']:.1f} J, {seconds:.0f} s")


if __name__ == "__main__":
    main()
