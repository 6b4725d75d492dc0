"""The replay check on the walk's single supports (docs/ocp.md, "The replay check"): per
phase, the check that decided (the open loop's, or the segments' where the tolerance
ladder ended), the open-loop and segmented drifts of the final solution, the open loop's
amplification of an angle error, and the defect tolerance reached.  Two walks: the
shipped one, and the fixed walk of the free-timing example's optimized cycle
(benchmarks/results/free_timing_cycle.toml, whose start lasts 0.75 s).

    python benchmarks/bench_replay.py [--out benchmarks/results/replay_check.json]
"""

import argparse
import json
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.phase import SCHEMES, solve_phase
from bip_opt.gait.replay import SEGMENT_GAIN, forward_drift, segmented_drift
from bip_opt.gait.sequence import walk_specs
from bip_opt.model import BipModel
from bip_opt.pmp import PhaseProblem

CONFIGS = {"shipped": None, "free-timing cycle": "benchmarks/results/free_timing_cycle.toml"}


def phase_row(bip, cfg, spec):
    t0 = time.perf_counter()
    res = solve_phase(bip, cfg, spec)
    seconds = time.perf_counter() - t0
    row = {"converged": bool(res.success), "message": res.message, "seconds": seconds,
           "duration_s": spec.duration}
    acc = res.accuracy or {}
    if not acc.get("forward_drift"):
        return row
    t = res.t - spec.t0
    Y = res.y.T.copy()
    nx = res.pieces[0].nx
    problem = PhaseProblem(res.pieces, res.breaks, Y[:nx, 0], Y[:nx, -1], res.params)
    scheme = SCHEMES[cfg.solver.scheme]
    seg = segmented_drift(bip, problem, t, Y, scheme)
    row.update(check=acc["forward_drift"].get("check"), defect_tol=acc.get("defect_tol_used"),
               mesh_nodes=int(t.size),
               open_loop_drift_rad=forward_drift(bip, problem, t, Y, scheme).get("max_angle_deviation_rad"),
               segmented_drift_rad=seg.get("max_angle_deviation_rad"), segments=seg.get("segments"),
               amplification=max(seg["amplification"]) if "amplification" in seg else None)
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/replay_check.json")
    a = ap.parse_args()
    bip = BipModel()
    out = {"benchmark": "the replay check on the walk's single supports", "segment_gain": SEGMENT_GAIN, "walks": {}}
    for name, path in CONFIGS.items():
        cfg = load_config(path)
        rows = {}
        for spec in walk_specs(bip, cfg):
            if spec.kind != "ssp":
                continue
            rows[spec.name] = r = phase_row(bip, cfg, spec)
            print(f"{name} {spec.name}: {'converged' if r['converged'] else 'NOT converged'} by {r.get('check')} "
                  f"at defect {r.get('defect_tol')}, open loop {r.get('open_loop_drift_rad', float('nan')):.2e} rad, "
                  f"segments {r.get('segmented_drift_rad', float('nan')):.2e} rad ({r.get('segments')}), "
                  f"amplification {r.get('amplification') or float('nan'):.3g}, {r['seconds']:.1f} s", flush=True)
        out["walks"][name] = {"config": path or "the shipped configuration", "phases": rows}
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
