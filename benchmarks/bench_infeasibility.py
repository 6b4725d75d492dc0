"""The feasibility verdict against the mesh: the cyclic double support of every point of a
gait map, its feasibility NLP (bip_opt.gait.nlp.infeasibility) on 20, 40 and 80 intervals
(JSON: per point and mesh the verdict, the least slack integral, the rows left short).

    python benchmarks/bench_infeasibility.py [--speed 0.5:1.0:5] [--step-length 0.35:0.55:5]
        [--intervals 20,40,80] [--out benchmarks/results/infeasibility_mesh.json]

A certificate that is a discretization artifact would vanish on a finer mesh; one of the
continuous problem keeps a least integral (N s, mesh-independent by construction) that
converges as the mesh is refined.  Points out of reach before solving are skipped.
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.nlp import infeasibility
from bip_opt.gait.phase import lands_flat, make_pieces
from bip_opt.gait.sweep import SweepGrid, build_point, parse_axis, user_settings
from bip_opt.model import BipModel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", default="0.5:1.0:5")
    ap.add_argument("--step-length", default="0.35:0.55:5")
    ap.add_argument("--intervals", default="20,40,80")
    ap.add_argument("--out", default="benchmarks/results/infeasibility_mesh.json")
    a = ap.parse_args()
    meshes = [int(x) for x in a.intervals.split(",")]
    cfg = load_config()
    bip = BipModel()
    grid = SweepGrid.make(cfg, speed_m_s=parse_axis(a.speed, "speed_m_s"),
                          step_length_m=parse_axis(a.step_length, "step_length_m"))
    settings = user_settings(cfg)
    report = {"command": "python benchmarks/bench_infeasibility.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0], "platform": platform.platform()},
              "intervals": meshes, "points": []}
    for V in grid.speed_m_s:
        for L in grid.step_length_m:
            p = build_point(bip, settings, V, L, cfg.gait.dsp_fraction)
            if p.infeasible is not None:
                continue
            spec = p.specs[0]
            pieces, breaks = make_pieces(bip, p.cfg, spec)
            ends = [(s.phase_q(spec.kind), s.phase_qdot(spec.kind)) for s in (spec.start, spec.end)]
            entry = {"id": p.id, "speed_m_s": V, "step_length_m": L, "meshes": {}}
            for N in meshes:
                t0 = time.perf_counter()
                v = infeasibility(pieces, breaks, *ends, p.cfg.solver.paper_level, intervals=N,
                                  landing=lands_flat(p.cfg, spec))
                entry["meshes"][str(N)] = {"verdict": v["verdict"], "total_slack_N_s": v["total_slack"],
                                           "status": v["status"], "iterations": v["iterations"],
                                           "seconds": time.perf_counter() - t0, "violated": v["violated"][:3]}
            report["points"].append(entry)
            print(p.id, "  ".join(f"{N}: {m['verdict']} {m['total_slack_N_s']:.3g} N s"
                                  for N, m in entry["meshes"].items()), flush=True)
    Path(a.out).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
