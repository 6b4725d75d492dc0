"""The cyclic single support over a box (docs/gait.md, "Obstacles"; docs/results.md): a
0.10 m high, 0.10 m wide box mid-gap (x = [0.055, 0.155] m of the step's frame, margin
0.01 m, penalty unit 0.2 mm, and again with the clearance curve's 1 mm) at L = 0.5 m and
V = 0.5 and 0.75 m/s, beside the same single support on level ground.  Per case: converged or not and why, the solution the phase writes (the maximum
principle's, or the direct NLP's own where the indirect stage failed), J, the energy,
the sole's least clearance above each box at the nodes and between them, the mesh and
the time (one run: not a speed benchmark).

    python benchmarks/bench_obstacles.py [--out benchmarks/results/obstacles.json]
    python benchmarks/bench_obstacles.py --bells --out benchmarks/results/obstacles_bell.json

``--bells``: the paper's bell (27) instead, 0.05 m high on [0.03, 0.18] m and 0.10 m high on
[0.055, 0.155] m (the box's width), with a 0.01 m margin (the zone the bell grown by it),
and the 0.05 m bell without one, at the same speeds (two cases at a time on two cores).
"""

import argparse
import json
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.phase import solve_phase
from bip_opt.gait.report import analyse
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.model import BipModel

BOX = {"x_m": [0.055, 0.155], "height_m": 0.10, "margin_m": 0.01}
BELLS = {"bell 0.05 m, margin 0.01 m": {"shape": "bell", "x_m": [0.03, 0.18], "height_m": 0.05, "margin_m": 0.01},
         "bell 0.05 m, no margin": {"shape": "bell", "x_m": [0.03, 0.18], "height_m": 0.05},
         "bell 0.10 m, margin 0.01 m": {"shape": "bell", "x_m": [0.055, 0.155], "height_m": 0.10, "margin_m": 0.01}}
SPEEDS = (0.5, 0.75)


def row(bip, cfg, spec):
    t0 = time.perf_counter()
    res = solve_phase(bip, cfg, spec)
    seconds = time.perf_counter() - t0
    e = analyse(bip, cfg, res).entry
    return {"converged": e["converged"], "solver_success": bool(res.success), "solution": res.solution,
            "message": e["message"], "cost": e["cost"], "energy_J": e["energy_J"], "mesh_nodes": e["mesh_nodes"],
            "max_abs_torque_Nm": e["max_abs_torque_Nm"], "obstacles": e["obstacles"], "seconds": seconds}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/obstacles.json")
    ap.add_argument("--bells", action="store_true", help="the bells of BELLS instead of the box")
    a = ap.parse_args()
    if a.bells:
        return bells(a.out)
    bip = BipModel()
    out = {"benchmark": "the cyclic single support over a box", "box": BOX, "step_length_m": 0.5, "cases": {}}
    for V in SPEEDS:
        for name, obstacles in (("level", None), ("box", [BOX]),
                                ("box, the clearance curve's 1 mm penalty unit", [dict(BOX, penalty_unit_mm=1.0)])):
            over = {"gait": {"speed_m_s": V}}
            if obstacles:
                over["obstacle"] = obstacles
            cfg = load_config(overrides=over)
            _, ssp = cyclic_step_specs(bip, cfg)
            r = row(bip, cfg, ssp)
            out["cases"][f"V{V}_{name}"] = r
            print(f"V = {V} m/s, {name}: converged {r['converged']}, solution {r['solution']}, "
                  f"E = {r['energy_J']:.1f} J, {r['seconds']:.0f} s", flush=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")


def _bell_case(job):
    V, name, obstacle = job
    bip = BipModel()
    cfg = load_config(overrides={"gait": {"speed_m_s": V}, "obstacle": [obstacle]})
    _, ssp = cyclic_step_specs(bip, cfg)
    return f"V{V}_{name}", row(bip, cfg, ssp)


def bells(path):
    from concurrent.futures import ProcessPoolExecutor

    from threadpoolctl import threadpool_limits

    out = {"benchmark": "the cyclic single support over the paper's bell (27)", "bells": BELLS, "step_length_m": 0.5,
           "cases": {}}
    jobs = [(V, name, ob) for V in SPEEDS for name, ob in BELLS.items()]
    with threadpool_limits(1), ProcessPoolExecutor(2) as pool:
        for key, r in pool.map(_bell_case, jobs):
            out["cases"][key] = r
            print(f"{key}: converged {r['converged']}, solution {r['solution']}, E = {r['energy_J']:.1f} J, "
                  f"{r['seconds']:.0f} s", flush=True)
    Path(path).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
