"""Timing of the per-node kernels (JSON, several runs, medians).

    python benchmarks/bench_kernels.py [--runs 7] [--out benchmarks/results/kernels.json]

* Pinocchio's Hamiltonian dynamics, one node per call (``calc``, ``calc_diff``) and its
  reaction map: the reference implementation the report and the tests use;
* the solver's batched closed forms (:class:`bip_opt.pmp.Piece`) on a mesh of 41 nodes:
  the node function (pointwise QPs included, with and without the active-set cache)
  and its exact Jacobian, reported per node.
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bip_opt.constraints import Closure, ReactionMap
from bip_opt.dynamics import HamiltonianDynamics
from bip_opt.gait.config import load_config
from bip_opt.gait.phase import piece_spec
from bip_opt.gait.transitions import heel_touch_state, toe_off_state
from bip_opt.model import BipModel
from bip_opt.planar import PlanarChain
from bip_opt.pmp import Piece, StageParams

NODES = 41


def timeit(fn, reps):
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--out", default="benchmarks/results/kernels.json")
    a = ap.parse_args()
    bip = BipModel()
    chain = PlanarChain(bip)
    cfg = load_config()
    rng = np.random.default_rng(0)
    out = {"runs": a.runs, "reps_per_run": a.reps, "unit": "microseconds per node", "nodes_per_batch": NODES,
           "blas_threads": 1, "kernels": {}}
    L = cfg.gait.step_length_m
    for kind, nh in (("ssp", 0), ("dsp", 3)):
        if kind == "ssp":
            piece = Piece(bip, chain, piece_spec(bip, cfg, "ssp", curve=(-L, L - bip.foot.sole_length)))
            dyn = HamiltonianDynamics(bip, "ssp")
            x = toe_off_state(bip, cfg).phase_x(dyn)
        else:
            piece = Piece(bip, chain, piece_spec(bip, cfg, "dsp", nh, 0.21))
            dyn = HamiltonianDynamics(bip, "dsp", Closure(bip, 0.21, nh))
            x = heel_touch_state(bip, cfg).phase_x(dyn)
        n = piece.n
        X = x + np.concatenate([rng.normal(scale=0.02, size=(NODES, n)), rng.normal(scale=0.5, size=(NODES, n))], 1)
        W = np.concatenate([rng.normal(scale=300, size=(NODES, n)), rng.normal(scale=30, size=(NODES, n))], 1)
        Y = np.concatenate([X, W], axis=1)
        t = np.zeros(NODES)
        params = StageParams("bench", 150.0, 150.0)
        ev = piece.evaluate(t, Y, params)
        act = (ev.act_row, ev.act_box)
        u = rng.normal(scale=50, size=dyn.nu)
        d = dyn.create_data()
        rm = ReactionMap(dyn)
        rd = rm.create_data()
        cases = {
            "pinocchio/calc": (lambda: dyn.calc(d, x, u), 1),
            "pinocchio/calc_diff": (lambda: dyn.calc_diff(d, x, u), 1),
            "pinocchio/reaction_map": (lambda: rm.calc(rd, d, x), 1),
            "pmp/node_function_cold": (lambda: piece.evaluate(t, Y, params), NODES),
            "pmp/node_function_cached_active_sets": (lambda: piece.evaluate(t, Y, params, act=act), NODES),
            "pmp/node_jacobian": (lambda: piece.jacobian(t, Y, params, *act), NODES),
        }
        with threadpool_limits(1):
            for name, (fn, per) in cases.items():
                reps = a.reps if per > 1 else 20 * a.reps
                samples = [1e6 * timeit(fn, reps) / per for _ in range(a.runs)]
                out["kernels"][f"{kind}/{name}"] = {"median": statistics.median(samples), "samples": samples}
                print(f"{kind}/{name}: median {statistics.median(samples):.1f} us per node")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
