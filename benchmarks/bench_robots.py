"""Two robots through the same path: BIP and the human-sized model (docs/model.md, "A human-sized
biped"; docs/results.md, "A human-sized biped").

Cases, each the walk (start, cyclic step, deceleration, stop) unless said:
  * ``bip``: the shipped configuration (BIP, V = 0.75 m/s, L = 0.5 m);
  * ``human_at_bips_gait``: the same configuration with ``robot.urdf = "human_planar"``
    (what ``bip-opt walk --urdf human_planar`` solves);
  * ``human``: ``examples/human_walk.toml`` (V = 1.0 m/s, L = 0.55 m);
  * ``human_optimized_step``: the human's cyclic step with its transitions optimized within the
    shipped bounds (``bip-opt step cyclic --optimize-transitions --config examples/human_walk.toml``):
    the search's status, J* before and after, the energies, the active bounds and the checks at the
    optimum (BIP's: benchmarks/results/optimize_cyclic.json). Not in the default run (``--only
    human_optimized_step``): it ran past 37 minutes on two workers with the example's scaled ranges;
  * ``human_sweep``: a 3 x 3 sweep of the cyclic step around the human's gait (``--sweep-speeds``,
    ``--sweep-lengths``) on two workers, from ``examples/human_walk.toml``.
Per walk: per-phase convergence, J, energy, closure; the cyclic step's energy, steady power and
cost of transport E / (m g L); the largest torque; and the joint angles of one leg over a stride
in the anatomical convention (flexion and dorsiflexion positive, 0 standing straight on a flat
foot), assembled from the cyclic step through the leg swap: the leg lands (double support, front),
stands (single support, stance), pushes off (double support, rear) and swings (single support,
front).  One run each on two workers: the times are not a speed benchmark.

    python benchmarks/bench_robots.py [--out benchmarks/results/robots.json] [--jobs 2]
        [--sweep-speeds 0.875,1.0,1.125] [--sweep-lengths 0.5,0.525,0.55]
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import solve_phases, walk_specs
from bip_opt.model import BipModel

ROOT = Path(__file__).resolve().parents[1]


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rear_leg_angles(bip, th) -> dict:
    """Ankle dorsiflexion, knee and hip flexion (deg) of the chain L1-L2-L3 (rooted at the rear
    or stance foot), rows of theta (K, 7)."""
    beta = bip.foot.beta
    return {"ankle_dorsiflexion": np.degrees(wrap(th[:, 0] + beta - np.pi / 2 - th[:, 1])),
            "knee_flexion": np.degrees(wrap(th[:, 2] - th[:, 1])),
            "hip_flexion": np.degrees(wrap(th[:, 2] - th[:, 6]))}


def front_leg_angles(bip, th) -> dict:
    """The same for the chain L4-L5-L6 (the front or swing leg)."""
    alpha = bip.foot.alpha
    return {"ankle_dorsiflexion": np.degrees(wrap(th[:, 5] - th[:, 4] + np.pi / 2 - alpha)),
            "knee_flexion": np.degrees(wrap(th[:, 3] - th[:, 4])),
            "hip_flexion": np.degrees(wrap(th[:, 3] - th[:, 6] + np.pi))}


def stride(bip, arrays: dict) -> dict:
    """One leg's angles over a stride from the cyclic step's phases (docstring)."""
    dsp, ssp = arrays["cyclic_dsp"]["theta"], arrays["cyclic_ssp"]["theta"]
    parts = [front_leg_angles(bip, dsp), rear_leg_angles(bip, ssp), rear_leg_angles(bip, dsp),
             front_leg_angles(bip, ssp)]
    out = {}
    for key in parts[0]:
        v = np.concatenate([p[key] for p in parts])
        out[key] = {"min_deg": float(v.min()), "max_deg": float(v.max()), "range_deg": float(v.max() - v.min())}
    stance = rear_leg_angles(bip, ssp)
    t = arrays["cyclic_ssp"]["t"]
    mid = int(np.argmin(np.abs(t - 0.5 * (t[0] + t[-1]))))
    out["stance_knee_flexion_at_mid_stance_deg"] = float(stance["knee_flexion"][mid])
    return out


def walk(cfg, jobs: int) -> dict:
    bip = BipModel.for_config(cfg)
    t0 = time.perf_counter()
    outcomes = solve_phases(bip, cfg, walk_specs(bip, cfg), workers=jobs)
    entries = {o.entry["name"]: o.entry for o in outcomes}
    arrays = {o.entry["name"]: o.arrays for o in outcomes}
    keep = ("converged", "solution", "cost", "energy_J", "mesh_nodes", "max_abs_torque_Nm", "max_closure_residual_m",
            "message")
    step = entries["cyclic_dsp"]["energy_J"] + entries["cyclic_ssp"]["energy_J"]
    T = cfg.gait.step_length_m / cfg.gait.speed_m_s
    return {"robot": cfg.robot.urdf, "total_mass_kg": bip.total_mass, "speed_m_s": cfg.gait.speed_m_s,
            "step_length_m": cfg.gait.step_length_m, "converged": all(e["converged"] for e in entries.values()),
            "phases": {n: {k: e.get(k) for k in keep} for n, e in entries.items()},
            "total_energy_J": sum(e["energy_J"] for e in entries.values()),
            "total_cost": sum(e["cost"] for e in entries.values()),
            "cyclic_step_energy_J": step, "steady_power_W": step / T,
            "cost_of_transport": step / (bip.total_mass * bip.gravity * cfg.gait.step_length_m),
            "max_abs_torque_Nm": max(e["max_abs_torque_Nm"] for e in entries.values()),
            "stride_angles": stride(bip, arrays), "seconds": time.perf_counter() - t0}


def optimized(cfg, jobs: int) -> dict:
    from bip_opt.gait.optimize import optimized_step

    bip = BipModel.for_config(cfg)
    t0 = time.perf_counter()
    _, _, results, extra = optimized_step(bip, cfg, workers=jobs)
    block = extra["summary"]["transition_optimization"]["cyclic"]
    checks = block["checks"]
    step = sum(e["energy_J"] for e, _ in results)
    return {"robot": cfg.robot.urdf, "success": block["success"], "status": block["status"],
            "message": block["message"], "iterations": block["iterations"], "evaluations": block["evaluations"],
            "initial_total_cost": block["initial_total_cost"], "total_cost": block["total_cost"],
            "phases": {e["name"]: {k: e.get(k) for k in ("converged", "energy_J", "closure_treatment",
                                                         "max_closure_residual_m")} for e, _ in results},
            "cyclic_step_energy_J": step, "steady_power_W": step * cfg.gait.speed_m_s / cfg.gait.step_length_m,
            "cost_of_transport": step / (bip.total_mass * bip.gravity * cfg.gait.step_length_m),
            "parameters": [{k: p[k] for k in ("name", "value", "low", "high")} for p in block["parameters"]],
            "at_bounds": [p["name"] for p in block["parameters"] if p["value"] in (p["low"], p["high"])],
            "central_differences": [{k: c[k] for k in ("name", "costate_dJ_dz", "central_difference_dJ_dz",
                                                       "relative_difference")} for c in checks["central_difference"]],
            "perturbations": [{"success": c["success"], "message": c["message"][:300],
                               "delta_cost": c.get("delta_cost")} for c in checks["perturbations"]],
            "seconds": time.perf_counter() - t0}


def sweep(cfg, speeds, lengths, jobs: int) -> dict:
    from bip_opt.gait.sweep import SweepGrid, read_csv, run_sweep

    grid = SweepGrid.make(cfg, speed_m_s=speeds, step_length_m=lengths)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        run_sweep(grid, cfg, Path(d) / "map", workers=jobs, continuation=False)
        rows = read_csv(Path(d) / "map" / "sweep.csv")
    keep = ("speed_m_s", "step_length_m", "status", "message", "step_energy_J", "steady_power_W",
            "cost_of_transport", "max_abs_torque_Nm", "solve_seconds")
    return {"seconds": time.perf_counter() - t0, "points": [{k: r.get(k) for k in keep} for r in rows],
            "converged": sum(r["status"] == "converged" for r in rows), "count": len(rows)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "robots.json"))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--sweep-speeds", default="0.875,1.0,1.125")
    p.add_argument("--sweep-lengths", default="0.5,0.525,0.55")
    p.add_argument("--only", default=None, help="comma-separated cases")
    args = p.parse_args(argv)
    human = ROOT / "examples" / "human_walk.toml"
    cases = {
        "bip": lambda: walk(load_config(), args.jobs),
        "human_at_bips_gait": lambda: walk(load_config(overrides={"robot": {"urdf": "human_planar"}}), args.jobs),
        "human": lambda: walk(load_config(human), args.jobs),
        "human_optimized_step": lambda: optimized(load_config(human), args.jobs),
        "human_sweep": lambda: sweep(load_config(human), [float(v) for v in args.sweep_speeds.split(",")],
                                     [float(v) for v in args.sweep_lengths.split(",")], args.jobs),
    }
    only = args.only.split(",") if args.only else [c for c in cases if c != "human_optimized_step"]
    out = Path(args.out)
    record = json.loads(out.read_text()) if out.exists() and args.only else {}
    record["command"] = "python benchmarks/bench_robots.py" + (f" --only {args.only}" if args.only else "")
    for name in only:
        print(f"{name} ...", flush=True)
        record[name] = cases[name]()
        r = record[name]
        if "initial_total_cost" in r:
            print(f"  status {r['status']}, J* {r['initial_total_cost']:.1f} -> {r['total_cost']:.1f}, "
                  f"step {r['cyclic_step_energy_J']:.1f} J, {r['seconds']:.0f} s", flush=True)
        elif "total_energy_J" in r:
            print(f"  converged {r['converged']}, {r['total_energy_J']:.1f} J, step {r['cyclic_step_energy_J']:.1f} J, "
                  f"CoT {r['cost_of_transport']:.3f}, {r['seconds']:.0f} s", flush=True)
        else:
            print(f"  {r['converged']} of {r['count']} converged, {r['seconds']:.0f} s", flush=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)) + "\n")
    tmp.replace(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
