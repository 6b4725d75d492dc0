"""Wall time of the optimized cyclic step (issue 10): `bip-opt step cyclic
--optimize-transitions` on the shipped configuration, several runs, medians (JSON).

    python benchmarks/bench_optimize.py [--runs 3] [--workers 2] [--out FILE]

Each run is the library call the command makes (bip_opt.gait.optimize.optimized_step):
the presolve on the fixed meshes, the error-controlled search from its optimum (and the
solve at the configured transitions), the checks at the optimum.  Reported per run:
seconds, outer iterations, evaluations (each: both phases solved, with the error control
or on the fixed meshes), phase solves, the presolve's share and the checks' (and how many
of the checks' phase solves idle workers did in earlier batches), the phase solves that
went on from an earlier solve's plan at the same values instead of the direct stage, J*
at the start and at the optimum, the largest scaled projected gradient, status and
message; and the ratio of the median to the median fixed-transition cyclic step with as
many workers (benchmarks/results/cyclic_two_workers.json or cyclic.json) (the issue's
target: <= 10).
"""

import argparse
import json
import statistics
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.optimize import optimized_step
from bip_opt.model import BipModel


def _check_evaluations(checks) -> int:
    """Evaluations of the checks: the fixed-mesh optimum and two per central difference,
    one per perturbation."""
    cd = len(checks["central_difference"])
    return (1 + 2 * cd if cd else 0) + len(checks["perturbations"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/optimize_cyclic.json")
    a = ap.parse_args()
    bip = BipModel()
    cfg = load_config()
    runs = []
    for k in range(a.runs):
        t0 = time.perf_counter()
        _, _, results, extra = optimized_step(bip, cfg, workers=a.workers)
        seconds = time.perf_counter() - t0
        block = extra["summary"]["transition_optimization"]["cyclic"]
        runs.append({
            "seconds": seconds, "success": block["success"], "status": block["status"],
            "message": block["message"], "iterations": block["iterations"], "evaluations": block["evaluations"],
            "phase_solves": block["phase_solves"], "initial_total_cost": block["initial_total_cost"],
            "total_cost": block["total_cost"], "max_scaled_projected_gradient": block["max_scaled_projected_gradient"],
            "energy_J": [e["energy_J"] for e, _ in results],
            # where the time goes: the presolve on the fixed meshes (its iterations and
            # evaluations, and the error-controlled solves at its optimum and at the
            # configured values), and the checks at the optimum (one batch)
            "presolve": {k: block["presolve"][k] for k in ("status", "iterations", "evaluations", "seconds",
                                                           "total_cost") if k in block["presolve"]}
            if block["presolve"] else None,
            "checks_seconds": block["checks"].get("seconds"),
            "checks_evaluations": _check_evaluations(block["checks"]),
            # the checks' phase solves the idle workers of earlier batches did (spare jobs)
            "spare_phase_solves": block.get("spare_phase_solves"),
            "checks_phase_solves_done_earlier": block["checks"].get("phase_solves_done_earlier"),
            # phase solves that went on from an earlier solve's plan at the same values
            "phase_solves_from_kept_plans": block.get("phase_solves_from_kept_plans"),
        })
        print(f"run {k}: {seconds:.1f} s, {block['iterations']} iterations, {block['evaluations']} evaluations, "
              f"J* {block['initial_total_cost']:.1f} -> {block['total_cost']:.1f}, status {block['status']}",
              flush=True)
    med = statistics.median(r["seconds"] for r in runs)
    # the fixed-transition cyclic step with as many workers (benchmarks/bench_sequence.py)
    fixed_path = Path("benchmarks/results/" + ("cyclic_two_workers.json" if a.workers == 2 else "cyclic.json"))
    fixed = None
    if fixed_path.exists():
        d = json.loads(fixed_path.read_text())
        fixed = d["median"]["wall_seconds"] if d.get("workers") == a.workers else None
    out = {
        "benchmark": "optimized cyclic step (bip-opt step cyclic --optimize-transitions)",
        "date": time.strftime("%Y-%m-%d"), "workers": a.workers, "runs": runs, "median_seconds": med,
        "fixed_transition_median_seconds": fixed,
        "ratio_to_fixed": med / fixed if fixed else None, "target_ratio": 10.0,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(a.out).with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(a.out)
    print(f"median {med:.1f} s" + (f", {med / fixed:.1f} x the fixed-transition cyclic step ({fixed:.1f} s)"
                                  if fixed else ""))


if __name__ == "__main__":
    main()
