"""Wall time of a whole sequence, per phase and per stage (JSON, several runs, medians).

    python benchmarks/bench_sequence.py [--sequence walk|cyclic] [--runs 3] [--workers 2]
                                        [--blas-threads 1|none] [--out FILE]

Each run solves every phase from the shipped configuration, warm start and
continuation included, exactly as `bip-opt walk` / `bip-opt step cyclic` do.  Per
phase: solve and warm-start seconds, Newton steps, seconds per Newton step, node
evaluations (all, and with the Jacobian), and the seconds in Jacobians, pointwise QPs
and sparse linear solves.  ``--blas-threads none`` leaves OpenBLAS's threads as they
are (the "before" of the one-thread-per-process measurement).
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, run, walk_specs
from bip_opt.model import BipModel

WORK_KEYS = ("nodes", "jacobian_nodes", "rhs_seconds", "qp_seconds", "jacobian_seconds", "linear_solve_seconds")


def phase_figures(p):
    work = {k: sum(st.get("work", {}).get(k, 0.0) for st in p["stages"]) for k in WORK_KEYS}
    newton_seconds = sum(st["seconds"] for st in p["stages"])
    return {
        "converged": p["converged"],
        "solve_seconds": p["solve_seconds"],
        "warm_start_seconds": p["warm_start_seconds"],
        "newton_seconds": newton_seconds,
        "newton_iterations": p["newton_iterations"],
        "seconds_per_newton_step": newton_seconds / max(1, p["newton_iterations"]),
        "mesh_nodes": p["mesh_nodes"],
        "stages": [{k2: st[k2] for k2 in ("label", "r_S", "r_h", "kappa", "niter", "seconds")}
                   for st in p["stages"]],
        **{"node_evaluations" if k == "nodes" else k: work[k] for k in WORK_KEYS},
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequence", choices=("walk", "cyclic"), default="walk")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--blas-threads", default="1", help="BLAS threads per solving process, or 'none'")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    blas = None if a.blas_threads == "none" else int(a.blas_threads)
    out_path = Path(a.out or f"benchmarks/results/{a.sequence}.json")
    bip = BipModel()
    cfg = load_config()
    make = walk_specs if a.sequence == "walk" else cyclic_step_specs
    runs = []
    for k in range(a.runs):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            summary = run(make(bip, cfg), bip, cfg, Path(d) / "out", workers=a.workers, blas_threads=blas)
            wall = time.perf_counter() - t0
        runs.append({"wall_seconds": wall, "success": summary["success"],
                     "phases": {p["name"]: phase_figures(p) for p in summary["phases"]}})
        print(f"run {k}: {wall:.1f} s wall, success {summary['success']}", flush=True)
    names = list(runs[0]["phases"])
    keys = [k for k, v in runs[0]["phases"][names[0]].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    median = {
        "wall_seconds": statistics.median(r["wall_seconds"] for r in runs),
        "phases": {n: {key: statistics.median(r["phases"][n][key] for r in runs) for key in keys} for n in names},
    }
    result = {"sequence": a.sequence, "runs": runs, "workers": a.workers, "blas_threads": a.blas_threads,
              "median": median, "target_seconds": 60.0 if a.sequence == "walk" else 20.0}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(median, indent=2))


if __name__ == "__main__":
    main()
