"""A stair at the shipped gait (docs/gait.md, "Stairs"; docs/results.md): one step up and one
step down of 0.05 m and of 0.10 m (``bip-opt step stair``: the single support onto the
stair, the double support with the front foot on it, the single support that brings the
rear foot onto it), beside level walking at the same V and L (the cyclic step: its single
support, double support and single support, the phases the stair takes the place of).
Per phase: converged or not and why, the solution written, J, the energy, the mesh, the
closure (double support), the sole's least clearance above the stair's edge and its
largest depth under the clearance curve or the ground (single supports); per case the
"auto" hip shifts, the energy of the three phases beside level walking's and the change
of potential energy m g h; the time (one run, two workers: not a speed benchmark).  The
0.10 m step up again with a 0.03 m margin (at the shipped 0.02 m the penalty let the sole
pass under the edge, measured).

    python benchmarks/bench_stairs.py [--out benchmarks/results/stairs.json] [--jobs 2]
"""

import argparse
import json
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, solve_phases, stair_step_specs
from bip_opt.gait.transitions import stair_hip_shifts
from bip_opt.model import BipModel

#: (rise_m, more [stair] values): the shipped stair table otherwise
CASES = ((0.05, {}), (0.10, {}), (-0.05, {}), (-0.10, {}), (0.10, {"margin_m": 0.03}))


def phase_row(e) -> dict:
    keep = ("converged", "solution", "message", "cost", "energy_J", "mesh_nodes", "max_abs_torque_Nm",
            "max_closure_residual_m", "closure_treatment", "max_clearance_violation_m", "obstacles", "stages")
    return {k: e.get(k) for k in keep if k in e}


def solve(bip, cfg, specs, jobs):
    t0 = time.perf_counter()
    outcomes = solve_phases(bip, cfg, specs, workers=jobs)
    return [o.entry for o in outcomes], time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="benchmarks/results/stairs.json")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args()
    bip = BipModel()
    cfg = load_config()
    level, seconds = solve(bip, cfg, cyclic_step_specs(bip, cfg), a.jobs)
    by = {e["name"]: e for e in level}
    level_three = 2 * by["cyclic_ssp"]["energy_J"] + by["cyclic_dsp"]["energy_J"]
    out = {"benchmark": "a stair at the shipped gait", "speed_m_s": cfg.gait.speed_m_s,
           "step_length_m": cfg.gait.step_length_m, "jobs": a.jobs,
           "level": {"phases": {e["name"]: phase_row(e) for e in level}, "seconds": seconds,
                     "ssp_dsp_ssp_energy_J": level_three},
           "cases": {}}
    print(f"level: SSP + DSP + SSP {level_three:.1f} J, converged {all(e['converged'] for e in level)}", flush=True)
    for rise, more in CASES:
        c = load_config(overrides={"stair": {"rise_m": rise, **more}})
        name = f"rise {rise:+.2f} m" + "".join(f", {k} {v:g}" for k, v in more.items())
        shifts = stair_hip_shifts(bip, c)
        entries, seconds = solve(bip, c, stair_step_specs(bip, c), a.jobs)
        energy = sum(e["energy_J"] for e in entries)
        out["cases"][name] = {
            "rise_m": rise, **{f"stair.{k}": v for k, v in more.items()},
            "edge_x_m": entries[0]["obstacles"][0]["zone"]["a_m"] if entries[0]["obstacles"] else None,
            "hip_shifts_m": {"heel_touch": shifts[0], "toe_off": shifts[1]},
            "converged": all(e["converged"] for e in entries),
            "phases": {e["name"]: phase_row(e) for e in entries},
            "energy_J": energy, "energy_minus_level_J": energy - level_three,
            "potential_energy_change_J": bip.total_mass * bip.gravity * rise, "seconds": seconds}
        print(f"{name}: converged {out['cases'][name]['converged']}, "
              f"E = {energy:.1f} J (level {level_three:.1f} J), {seconds:.0f} s", flush=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
