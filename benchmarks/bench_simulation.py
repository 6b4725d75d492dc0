"""MuJoCo simulation of solved walks, the contact settings, and the export's replay.

    python benchmarks/bench_simulation.py WALK_DIR [OPTIMIZED_WALK_DIR] [--runs 3]

writes ``benchmarks/results/simulation.json``:

* ``contact``: the start posture held 1 s on one flat foot (the robot's whole weight,
  1028 N, on the two spheres of the stance sole) with its static torques and the PD, for
  several contact time constants and time steps: penetration, slip, hip drift, the
  normal force's error against m g;
* ``walks``: each directory simulated with PD tracking (the per-phase figures of
  ``simulation.json``) and with the planned torques alone (the time until a joint is
  0.05 rad off), and the simulation's wall time (median of ``--runs``);
* ``export``: the walk exported at 1, 2 and 4 kHz and replayed through Pinocchio from
  the exported torques (and front-foot forces) linear between the rows: the largest
  angle deviation from the plan per phase.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from bip_opt.gait.config import load_config
from bip_opt.gait.export import columns, reference
from bip_opt.gait.replay import replay_samples
from bip_opt.gait.transitions import standing_state, static_reactions, static_torques
from bip_opt.model import BipModel
from bip_opt.sim.model import SimModel, SimSettings
from bip_opt.sim.report import run_config
from bip_opt.sim.run import Kinematics, PlannedPhase, phase_metrics, planned_state, simulate_phase, simulate_results
from bip_opt.viz.results import load

OUT = Path(__file__).parent / "results" / "simulation.json"


def contact_study(bip, cfg) -> list:
    st = standing_state(bip, cfg, "start")
    ph = PlannedPhase.standing(st.theta, static_torques(bip, st), static_reactions(bip, st), 1.0)
    base = SimSettings.from_config(cfg)
    rows = []
    for dt in (2.5e-4, 5e-4, 1e-3):
        for tc in (2e-3, 4e-3, 8e-3, 2e-2):
            if tc < 2 * dt:
                continue
            s = dataclasses.replace(base, timestep_s=dt, contact_timeconst_s=tc)
            sm = SimModel.build(bip, s)
            kin = Kinematics(bip)
            t0 = time.perf_counter()
            tr, _ = simulate_phase(sm, kin, ph, planned_state(bip, ph, 0.0), kp=s.kp_Nm_rad, kd=s.kd_Nms_rad,
                                   standing_hip_z=1.0)
            wall = time.perf_counter() - t0
            m = phase_metrics(tr, dt)
            total = sum(tr.normal[c][-int(0.2 / dt):].mean() for c in tr.normal)
            rows.append({"timestep_s": dt, "contact_timeconst_s": tc,
                         "stance_penetration_m": float(-min(tr.height["A1"].min(), tr.height["B1"].min())),
                         "max_slip_m": m["max_slip_all_m"],
                         "hip_drift_m": float(np.linalg.norm(tr.hip[-1] - tr.hip[0])),
                         "weight_error_rel": float(total / (bip.total_mass * bip.gravity) - 1.0),
                         "wall_s": wall})
            print(rows[-1], file=sys.stderr)
    return rows


def simulate_walk(bip, directory, runs: int) -> dict:
    res = load(directory)
    cfg = run_config(res)
    sm = SimModel.build(bip, SimSettings.from_config(cfg))
    walls = []
    for _ in range(runs):
        t0 = time.perf_counter()
        tracked = simulate_results(sm, res.phases)
        walls.append(time.perf_counter() - t0)
    ff = simulate_results(sm, res.phases, feedforward_only=True)
    keep = ("max_joint_error_deg", "max_hip_path_error_m", "max_trunk_error_deg", "max_slip_m",
            "longest_contact_lost_s", "max_gap_held_m", "unplanned_contact_s", "normal_force_rel_rms",
            "max_abs_torque_Nm", "saturated_fraction", "max_penetration_m", "fell", "failed")
    return {
        "directory": str(directory),
        "closure": [p.get("closure_treatment") for p in res.summary["phases"]],
        "tracked": {"success": tracked.success, "message": tracked.message,
                    "phases": [{"name": m["name"], **{k: m[k] for k in keep}} for m in tracked.phases],
                    "leg_swaps": tracked.swaps},
        "feedforward_drift_s": {m["name"]: m["joint_drift_s"] for m in ff.phases},
        "feedforward_fell": {m["name"]: m["fell"] for m in ff.phases},
        "wall_s": walls, "wall_s_median": statistics.median(walls),
    }


def export_replay(bip, directory, rates=(1000.0, 2000.0, 4000.0)) -> dict:
    res = load(directory)
    names = [c for c, _, _ in columns()]
    col = {c: i for i, c in enumerate(names)}
    taus = [col[c] for c in names if c.startswith("tau_")]
    front = [col["front_T"], col["front_N_A"], col["front_N_B"]]
    out = {}
    for rate in rates:
        data, _ = reference(bip, res.phases, rate)
        per = {}
        for k, p in enumerate(res.phases):
            rows = data[data[:, col["phase"]] == k]
            r = replay_samples(bip, p, rows[:, 0], rows[:, taus], rows[:, front])
            per[p["name"]] = r.get("max_angle_deviation_rad", r.get("failed"))
        # the node values alone, linear (what a user of the phase files would do)
        out[f"{rate:g} Hz"] = per
        print(rate, per, file=sys.stderr)
    node = {}
    for p in res.phases:
        keep = np.concatenate([[True], np.diff(p["t"]) > 0])
        r = replay_samples(bip, p, p["t"][keep], p["tau"][keep], p["contact_front"][keep])
        node[p["name"]] = r.get("max_angle_deviation_rad", r.get("failed"))
    out["nodes, linear"] = node
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("walks", nargs="+", help="results directories of converged walks")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    bip = BipModel()
    cfg = load_config()
    result = {
        "command": "python benchmarks/bench_simulation.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "settings": dataclasses.asdict(SimSettings.from_config(cfg)),
        "contact": contact_study(bip, cfg),
        "walks": [simulate_walk(bip, d, args.runs) for d in args.walks],
        "export": export_replay(bip, args.walks[0]),
    }
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
