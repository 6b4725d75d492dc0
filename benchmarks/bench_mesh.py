"""Mesh independence of the cyclic step: the same configuration from initial meshes of
21, 41 and 81 nodes per piece (``solver.nodes``); the error control then refines each
to its own final mesh.  JSON: per initial mesh and phase, convergence, J, E, final
mesh, defects, drift and closure, and the largest relative spread of J and E.

    python benchmarks/bench_mesh.py [--nodes 21,41,81] [--out benchmarks/results/mesh_independence.json]
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, run
from bip_opt.model import BipModel

KEYS = ("converged", "cost", "energy_J", "mesh_nodes_per_piece", "max_defect_states", "max_defect_costates",
        "defect_tol", "max_closure_residual_m", "max_closure_between_nodes_m", "solve_seconds")


def spread(values):
    """max |v - v_ref| / |v_ref|, v_ref the value from the finest initial mesh."""
    ref = values[-1]
    return max(abs(v - ref) for v in values) / abs(ref)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nodes", default="21,41,81")
    ap.add_argument("--out", default="benchmarks/results/mesh_independence.json")
    a = ap.parse_args()
    bip = BipModel()
    sizes = [int(n) for n in a.nodes.split(",")]
    out = {"nodes": sizes, "runs": {}}
    for n in sizes:
        cfg = load_config(overrides={"solver": {"nodes": n}})
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            summary = run(cyclic_step_specs(bip, cfg), bip, cfg, Path(d) / "out", workers=1)
            wall = time.perf_counter() - t0
        phases = {p["name"]: {k: p[k] for k in KEYS} | {
            "drift_rad": p["forward_sim_drift"].get("max_angle_deviation_rad")} for p in summary["phases"]}
        out["runs"][str(n)] = {"success": summary["success"], "wall_seconds": wall, "phases": phases}
        print(f"initial {n:3d} nodes: {'ok' if summary['success'] else 'FAILED'} {wall:5.1f} s  " + "  ".join(
            f"{k}: J={p['cost']:.2f} E={p['energy_J']:.3f} mesh {p['mesh_nodes_per_piece']}" for k, p in phases.items()),
            flush=True)
    names = list(next(iter(out["runs"].values()))["phases"])
    out["spread"] = {k: {
        "cost": spread([out["runs"][str(n)]["phases"][k]["cost"] for n in sizes]),
        "energy_J": spread([out["runs"][str(n)]["phases"][k]["energy_J"] for n in sizes]),
    } for k in names}
    out["success"] = all(r["success"] for r in out["runs"].values())
    for k, s in out["spread"].items():
        print(f"{k}: J spread {100 * s['cost']:.4f} %, E spread {100 * s['energy_J']:.4f} %")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
