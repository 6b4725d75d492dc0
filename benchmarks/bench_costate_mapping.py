"""The NLP's mapped costates against the converged indirect ones, per phase of the default
walk (JSON: per phase the median and largest difference as a fraction of each costate
component's largest value, J of the NLP against the indirect J, the IPOPT figures).

    python benchmarks/bench_costate_mapping.py [--intervals 20] [--out benchmarks/results/costate_mapping.json]

Each phase: the direct NLP (bip_opt.gait.nlp.solve_nlp) on ``--intervals`` intervals, its
multipliers mapped to the costates in the indirect stage's gauge (nlp_seed: the covector
mapping, align_gauge), against the indirect solution that solve_phase reaches from it
(error-controlled), interpolated within each piece at the NLP's points.
"""

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

from bip_opt.gait.config import load_config
from bip_opt.gait.nlp import interp_columns, nlp_seed, solve_nlp
from bip_opt.gait.phase import lands_flat, make_pieces, solve_phase
from bip_opt.gait.report import analyse
from bip_opt.gait.sequence import walk_specs
from bip_opt.model import BipModel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--intervals", type=int, default=20)
    ap.add_argument("--out", default="benchmarks/results/costate_mapping.json")
    a = ap.parse_args()
    cfg = load_config(overrides={"solver": {"direct": "nlp", "nlp_intervals": a.intervals}})
    bip = BipModel()
    report = {"command": "python benchmarks/bench_costate_mapping.py " + " ".join(sys.argv[1:]),
              "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0], "platform": platform.platform()},
              "intervals": a.intervals, "phases": {}}
    for spec in walk_specs(bip, cfg):
        pieces, breaks = make_pieces(bip, cfg, spec)
        ends = [(s.phase_q(spec.kind), s.phase_qdot(spec.kind)) for s in (spec.start, spec.end)]
        nlp = solve_nlp(pieces, breaks, *ends, cfg.solver.paper_level, intervals=a.intervals,
                        landing=lands_flat(cfg, spec))
        seed = nlp_seed(spec, pieces, nlp, lands_flat(cfg, spec))
        res = solve_phase(bip, cfg, spec)
        n2 = 2 * pieces[0].n
        errs = []
        scale = np.abs(res.y[:, n2:]).max(axis=0)
        for k in range(len(pieces)):
            s_sel, r_sel = seed.piece_index == k, res.piece_index == k
            w_ind = interp_columns(seed.t[s_sel], res.t[r_sel], res.y[r_sel, n2:])
            errs.append(np.abs(seed.y[s_sel, n2:] - w_ind) / scale)
        err = np.concatenate(errs)
        J = analyse(bip, cfg, res)[0]["augmented_cost"] if res.success else None
        entry = {"nlp_status": nlp.status, "nlp_iterations": nlp.iterations, "nlp_cost": nlp.cost,
                 "indirect_converged": res.success, "indirect_cost": J,
                 "cost_relative_difference": None if J is None else (nlp.cost - J) / J,
                 "costate_difference_median": float(np.median(err)), "costate_difference_max": float(err.max()),
                 "costate_difference_p90": float(np.quantile(err, 0.9)), "message": res.message}
        report["phases"][spec.name] = entry
        print(f"{spec.name}: NLP {nlp.status} {nlp.iterations} it, J {nlp.cost:.2f} vs {J}; costates median "
              f"{entry['costate_difference_median']:.2e}, 90 % {entry['costate_difference_p90']:.2e}, max "
              f"{entry['costate_difference_max']:.2e}", flush=True)
    Path(a.out).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
