"""Wall time of the whole cyclic step, per phase and per stage (JSON, medians).

    python benchmarks/bench_cyclic.py [--runs 3] [--out benchmarks/results/cyclic.json]

Each run solves both phases from the shipped configuration, warm start and
continuation included, exactly as `bip-opt step cyclic` does.
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.phase import solve_phase
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.model import BipModel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default="benchmarks/results/cyclic.json")
    a = ap.parse_args()
    bip = BipModel()
    cfg = load_config()
    runs = []
    for k in range(a.runs):
        t0 = time.perf_counter()
        run = {"phases": {}}
        for spec in cyclic_step_specs(bip, cfg):
            res = solve_phase(bip, cfg, spec)
            sp = res.pieces[0][0]
            run["phases"][spec.name] = {
                "converged": res.success,
                "seconds": res.seconds,
                "warm_start_seconds": res.warm_seconds,
                "newton_iterations": sum(s.niter for s in res.stages),
                "mesh_nodes": int(res.t.size),
                "node_evaluations": int(sum(p.nfev for p, _ in res.pieces)),
                "stages": [{"label": s.label, "r_S": s.r_S, "r_h": s.r_h, "kappa": s.kappa,
                            "seconds": s.seconds, "newton_iterations": s.niter} for s in res.stages],
            }
            del sp
        run["total_seconds"] = time.perf_counter() - t0
        runs.append(run)
        print(f"run {k}: {run['total_seconds']:.1f} s")
    med = {"total_seconds": statistics.median(r["total_seconds"] for r in runs)}
    for name in runs[0]["phases"]:
        med[name] = {key: statistics.median(r["phases"][name][key] for r in runs)
                     for key in ("seconds", "warm_start_seconds", "newton_iterations", "node_evaluations")}
    out = {"runs": runs, "median": med, "target_seconds": 20.0}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(med, indent=2))


if __name__ == "__main__":
    main()
