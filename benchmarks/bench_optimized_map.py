"""The map of optimal gaits: `bip-opt sweep --optimize-transitions` on a grid of the cyclic step,
with the grid continuation of the outer problem and without it (JSON, written after each mode).

    python benchmarks/bench_optimized_map.py [--speed 0.5:1.0:5] [--step-length 0.35:0.55:5]
        [--workers 2] [--modes continuation,scratch] [--keep DIR] [--checks]
        [--out benchmarks/results/optimized_map.json]

Each mode runs the library call behind the command (``run_sweep(optimize_transitions=True)``)
into a fresh directory (``--keep DIR``: ``DIR/<mode>``, for ``bip-opt plot``).  The
configuration is the shipped one with ``[solver] direct = "nlp"`` (the map's robust start,
docs/ocp.md) and, unless ``--checks``, ``[optimize] central_differences = 0`` and
``perturbations = 0``: the checks at each optimum (nine error-controlled evaluations) are
left out of a map; the search and its stopping test (the KKT criterion against
``optimize.gtol``) are the same.

``continuation``: each point's search starts at its nearest solved neighbour's optimized
values, and a point whose configured transitions cannot be walked is searched again from a
neighbour's optimum once one is known.  ``scratch``: every search starts at the configured
values (``--no-continuation``, which also solves the fixed-transition phases from scratch).
"""

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from bip_opt.gait.config import load_config
from bip_opt.gait.sweep import SweepGrid, parse_axis, run_sweep

OVERRIDES = {"solver": {"direct": "nlp"}}
NO_CHECKS = {"optimize": {"central_differences": 0, "perturbations": 0}}


def loadavg():
    with open("/proc/loadavg") as fh:
        return [float(x) for x in fh.read().split()[:3]]


def mode_figures(result, wall) -> dict:
    rows = result.rows
    tried = [r for r in rows if r.get("opt_status")]
    conv = [r for r in rows if r.get("opt_status") == "converged"]
    secs = [r["opt_seconds"] for r in tried if r.get("opt_seconds")]
    return {
        "wall_seconds": wall,
        "points": len(rows),
        "fixed": {s: sum(r["status"] == s for r in rows)
                  for s in ("converged", "not converged", "certified infeasible", "infeasible", "error")},
        "optimized": {s: sum(r.get("opt_status") == s for r in rows)
                      for s in ("converged", "not converged", "no walkable start")},
        "optimized_points_per_minute": len(conv) / (wall / 60.0),
        "search_seconds_median": statistics.median(secs) if secs else None,
        "search_seconds_total": sum(secs),
        "starts": {s: sum(r.get("opt_start") == s for r in tried) for s in ("configured", "neighbour", "fallback")},
        "energy_at_or_below_fixed": sum(1 for r in conv if r["step_energy_J"] is not None
                                        and r["opt_step_energy_J"] <= r["step_energy_J"]),
        "energy_above_fixed": [r["id"] for r in conv if r["step_energy_J"] is not None
                               and r["opt_step_energy_J"] > r["step_energy_J"]],
        "rows": [{k: r.get(k) for k in ("id", "speed_m_s", "step_length_m", "status", "step_energy_J",
                                        "cost_of_transport", "dsp_cost", "ssp_cost", "opt_status", "opt_start",
                                        "opt_neighbour", "opt_total_cost", "opt_step_energy_J",
                                        "opt_steady_power_W", "opt_cost_of_transport", "opt_max_abs_torque_Nm",
                                        "opt_max_tangential_ratio", "opt_active_bounds", "opt_active_conditions",
                                        "opt_kkt", "opt_iterations", "opt_evaluations", "opt_seconds",
                                        "opt_message")}
                 for r in rows],
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", default="0.5:1.0:5")
    ap.add_argument("--step-length", default="0.35:0.55:5")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--modes", default="continuation,scratch")
    ap.add_argument("--keep", default=None, help="keep each mode's sweep directory under this folder")
    ap.add_argument("--checks", action="store_true", help="keep the checks at each optimum")
    ap.add_argument("--out", default="benchmarks/results/optimized_map.json")
    a = ap.parse_args()
    over = dict(OVERRIDES, **({} if a.checks else NO_CHECKS))
    cfg = load_config(overrides=over)
    grid = SweepGrid.make(cfg, speed_m_s=parse_axis(a.speed, "speed_m_s"),
                          step_length_m=parse_axis(a.step_length, "step_length_m"))
    out = {
        "what": "bip-opt sweep --optimize-transitions on the grid below (the library call), per mode: wall "
                "time, the fixed-transition and optimized statuses, how each search started, per-point rows",
        "command": "python benchmarks/bench_optimized_map.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if v not in (None, False) and k != "out"),
        "configuration_overrides": over,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "grid": grid.to_dict(), "workers": a.workers, "modes": {},
    }
    keep = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="bip-opt-optmap-"))
    for mode in a.modes.split(","):
        target = keep / mode
        t0 = time.perf_counter()
        before = loadavg()
        res = run_sweep(grid, cfg, target, workers=a.workers, continuation=mode == "continuation",
                        optimize_transitions=True, progress=None)
        wall = time.perf_counter() - t0
        out["modes"][mode] = dict(mode_figures(res, wall), directory=str(target),
                                  loadavg={"before": before, "after": loadavg()})
        m = out["modes"][mode]
        print(f"{mode}: {wall:.0f} s, optimized {m['optimized']}, fixed {m['fixed']}, starts {m['starts']}",
              flush=True)
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
    if {"continuation", "scratch"} <= set(out["modes"]):
        c, s = out["modes"]["continuation"], out["modes"]["scratch"]
        out["speedup_wall"] = s["wall_seconds"] / c["wall_seconds"]
        both = {r["id"]: r for r in s["rows"] if r["opt_status"] == "converged"}
        diffs = [abs(r["opt_total_cost"] - both[r["id"]]["opt_total_cost"]) / abs(both[r["id"]]["opt_total_cost"])
                 for r in c["rows"] if r["opt_status"] == "converged" and r["id"] in both]
        out["largest_relative_J_difference_between_modes"] = max(diffs) if diffs else None
        Path(a.out).write_text(json.dumps(out, indent=1) + "\n")
        print(f"speed-up {out['speedup_wall']:.2f}x; J* agree to {out['largest_relative_J_difference_between_modes']}")


if __name__ == "__main__":
    main()
