"""Gait-map sweep: a 5 x 5 grid of the cyclic step on a local Dask cluster, with and
without continuation (JSON: wall time, points per minute, convergence, how each phase
was started, agreement of the two maps, the machine's load).

    python benchmarks/bench_sweep.py [--speed 0.5:1.0:5] [--step-length 0.35:0.55:5]
        [--workers 2] [--out benchmarks/results/sweep.json] [--keep DIR] [--pairs 4] [--direct nlp]

Each mode runs `bip-opt sweep` (the library function behind it) into a fresh directory
with the shipped configuration.  Then a neighbour study, in one process: for a few
pairs of adjacent grid points, the second point's phases solved (a) from the direct
stage, (b) with ``solve_phase(initial=neighbour)`` alone (the final level directly) and
(c) with the sweep's continuation (:func:`bip_opt.gait.sweep.solve_from_neighbour`).
"""

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.phase import solve_phase
from bip_opt.gait.sweep import (
    SweepGrid, build_point, parse_axis, run_sweep, solve_from_neighbour, started_from_neighbour, user_settings,
)  # fmt: skip
from bip_opt.model import BipModel


def loadavg():
    with open("/proc/loadavg") as fh:
        return [float(x) for x in fh.read().split()[:3]]


def summarize(result, wall):
    rows = result.rows
    feasible = [r for r in rows if r["status"] != "infeasible"]
    conv = [r for r in rows if r["status"] == "converged"]
    starts = {}
    for r in feasible:
        for ph in ("dsp", "ssp"):
            key = f"{ph}:{r[f'{ph}_start']}"
            starts[key] = starts.get(key, 0) + 1
    per_phase = {}
    for ph in ("dsp", "ssp"):
        for how in ("scratch", "neighbour", "fallback"):
            sel = [r[f"{ph}_solve_seconds"] for r in feasible if r[f"{ph}_start"] == how and r[f"{ph}_solve_seconds"]]
            if sel:
                per_phase[f"{ph}:{how}"] = {"n": len(sel), "median_s": statistics.median(sel), "mean_s": statistics.mean(sel)}
    return {
        "wall_seconds": wall,
        "points": len(rows), "feasible": len(feasible), "converged": len(conv),
        "not_converged": sum(r["status"] == "not converged" for r in rows),
        "errors": sum(r["status"] == "error" for r in rows),
        "infeasible": sum(r["status"] == "infeasible" for r in rows),
        "points_per_minute": len(feasible) / (wall / 60.0),
        "task_seconds_total": sum(r["solve_seconds"] or 0 for r in feasible),
        "starts": starts,
        "phase_seconds_by_start": per_phase,
        "rows": [{k: r[k] for k in ("id", "speed_m_s", "step_length_m", "status", "message", "step_energy_J",
                                    "steady_power_W", "cost_of_transport", "dsp_cost", "ssp_cost", "dsp_start",
                                    "ssp_start", "dsp_solve_seconds", "ssp_solve_seconds", "solve_seconds")}
                 for r in rows],
    }


def neighbour_study(bip, cfg, rows, n_pairs):
    """Adjacent converged pairs (same L, consecutive V; then same V, consecutive L)."""
    by = {(r["speed_m_s"], r["step_length_m"]): r for r in rows if r["status"] == "converged"}
    Vs = sorted({v for v, _ in by})
    Ls = sorted({L for _, L in by})
    pairs = []
    for L in Ls[1:3]:
        for a, b in zip(Vs, Vs[1:]):
            if (a, L) in by and (b, L) in by:
                pairs.append(((a, L), (b, L)))
                break
    for V in Vs[1:3]:
        for a, b in zip(Ls, Ls[1:]):
            if (V, a) in by and (V, b) in by:
                pairs.append(((V, a), (V, b)))
                break
    settings = user_settings(cfg)
    out = []
    for src, dst in pairs[:n_pairs]:
        p0 = build_point(bip, settings, *src, cfg.gait.dsp_fraction)
        p1 = build_point(bip, settings, *dst, cfg.gait.dsp_fraction)
        seeds = [solve_phase(bip, p0.cfg, s) for s in p0.specs]
        case = {"from": list(src), "to": list(dst), "phases": {}}
        for spec, seed in zip(p1.specs, seeds):
            t0 = time.perf_counter()
            a = solve_phase(bip, p1.cfg, spec)
            ta = time.perf_counter() - t0
            t0 = time.perf_counter()
            b = solve_phase(bip, p1.cfg, spec, initial=seed)
            tb = time.perf_counter() - t0
            c = solve_from_neighbour(bip, p1.cfg, spec, seed)
            case["phases"][spec.name] = {
                "scratch": {"converged": a.success, "seconds": ta},
                "final_level_directly": {"converged": b.success, "seconds": tb,
                                         "from_neighbour": started_from_neighbour(b)},
                "sweep_continuation": {"converged": c.result.success, "seconds": c.seconds, "start": c.start,
                                       "newton_iterations": c.newton_iterations},
            }
        out.append(case)
        print(f"  pair {src} -> {dst}: " + "; ".join(
            f"{n}: scratch {v['scratch']['seconds']:.1f} s, final level directly {v['final_level_directly']['seconds']:.1f} s "
            f"({'from neighbour' if v['final_level_directly']['from_neighbour'] else 'fell back'}), "
            f"continuation {v['sweep_continuation']['seconds']:.1f} s ({v['sweep_continuation']['start']})"
            for n, v in case["phases"].items()), flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", default="0.5:1.0:5")
    ap.add_argument("--step-length", default="0.35:0.55:5")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default="benchmarks/results/sweep.json")
    ap.add_argument("--keep", default=None, help="keep the continuation sweep's directory here")
    ap.add_argument("--pairs", type=int, default=4, help="pairs of the neighbour study (0: none)")
    ap.add_argument("--direct", choices=("polynomial", "nlp"), default=None,
                    help="solver.direct (default: the shipped configuration's)")
    a = ap.parse_args()
    cfg = load_config(overrides={"solver": {"direct": a.direct}} if a.direct else None)
    bip = BipModel()
    grid = SweepGrid.make(cfg, speed_m_s=parse_axis(a.speed, "speed_m_s"),
                          step_length_m=parse_axis(a.step_length, "step_length_m"))
    report = {
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0], "platform": platform.platform(),
                    "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
        "command": "python benchmarks/bench_sweep.py " + " ".join(sys.argv[1:]),
        "grid": grid.to_dict(), "workers": a.workers, "solver_nodes": cfg.solver.nodes, "direct": cfg.solver.direct,
        "loadavg": {"before": loadavg()}, "modes": {},
    }
    print(f"grid {len(grid.speed_m_s)} x {len(grid.step_length_m)}, {a.workers} workers, load {loadavg()}", flush=True)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode, cont in (("scratch", False), ("continuation", True)):
            d = Path(a.keep) if (cont and a.keep) else Path(tmp) / mode
            t0 = time.perf_counter()
            res = run_sweep(grid, cfg, d, workers=a.workers, continuation=cont)
            wall = time.perf_counter() - t0
            results[mode] = res
            s = summarize(res, wall)
            s["loadavg_after"] = loadavg()
            report["modes"][mode] = s
            print(f"{mode:13s} {wall:6.1f} s, {s['points_per_minute']:.1f} points/min, {s['converged']}/"
                  f"{s['feasible']} converged, {s['infeasible']} infeasible, starts {s['starts']}, "
                  f"load {s['loadavg_after']}", flush=True)
    a_rows = {r["id"]: r for r in results["scratch"].rows if r["status"] == "converged"}
    b_rows = {r["id"]: r for r in results["continuation"].rows if r["status"] == "converged"}
    both = sorted(set(a_rows) & set(b_rows))
    rel = [abs(b_rows[i]["step_energy_J"] - a_rows[i]["step_energy_J"]) / a_rows[i]["step_energy_J"] for i in both]
    relJ = [max(abs(b_rows[i][c] - a_rows[i][c]) / abs(a_rows[i][c]) for c in ("dsp_cost", "ssp_cost")) for i in both]
    cot = [r["cost_of_transport"] for r in results["continuation"].rows if r["status"] == "converged"]
    report["comparison"] = {
        "converged_in_both": len(both),
        "only_scratch": sorted(set(a_rows) - set(b_rows)), "only_continuation": sorted(set(b_rows) - set(a_rows)),
        "max_rel_step_energy_difference": max(rel) if rel else None,
        "max_rel_cost_J_difference": max(relJ) if relJ else None,
        "speedup_wall": report["modes"]["scratch"]["wall_seconds"] / report["modes"]["continuation"]["wall_seconds"],
        "cost_of_transport_range": [min(cot), max(cot)] if cot else None,
    }
    print(f"comparison: {report['comparison']}", flush=True)
    if a.pairs:
        print("neighbour study (one process):", flush=True)
        report["neighbour_study"] = neighbour_study(bip, cfg, list(results["continuation"].rows), a.pairs)
    report["loadavg"]["after"] = loadavg()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
