"""Timing of the per-node kernels (JSON, several runs, medians).

    python benchmarks/bench_kernels.py [--runs 7] [--out benchmarks/results/kernels.json]
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from bip_opt.gait.config import load_config
from bip_opt.gait.transitions import heel_touch_state
from bip_opt.model import BipModel
from bip_opt.ocp import Subphase, clearance_curves


def timeit(fn, reps):
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--out", default="benchmarks/results/kernels.json")
    a = ap.parse_args()
    bip = BipModel()
    cfg = load_config()
    rng = np.random.default_rng(0)
    out = {"runs": a.runs, "reps_per_run": a.reps, "unit": "microseconds per call", "kernels": {}}
    for kind, nh in (("ssp", 0), ("dsp", 3)):
        sp = (Subphase(bip, "ssp", cfg, curves=clearance_curves(cfg, bip)) if kind == "ssp"
              else Subphase(bip, "dsp", cfg, nh=3, heel_x=0.21))
        x = heel_touch_state(bip, cfg).phase_x(sp.dyn)
        w = np.concatenate([rng.normal(scale=300, size=sp.n), rng.normal(scale=30, size=sp.n)])
        u = rng.normal(scale=50, size=sp.nu)
        d = sp.dyn.create_data()
        y = np.concatenate([x, w])
        cases = {
            "calc": lambda: sp.dyn.calc(d, x, u),
            "calc_diff": lambda: sp.dyn.calc_diff(d, x, u),
            "reaction_map": lambda: sp.react.calc(sp.rdata, d, x),
            "pointwise_qp_node": lambda: sp.control(x, w),
            "pmp_node_rhs": lambda: sp.node(y, 150.0, 150.0),
        }
        for name, fn in cases.items():
            samples = [1e6 * timeit(fn, a.reps) for _ in range(a.runs)]
            out["kernels"][f"{kind}/{name}"] = {"median": statistics.median(samples), "samples": samples}
            print(f"{kind}/{name}: median {statistics.median(samples):.1f} us")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
