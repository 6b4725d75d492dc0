"""A sweep directory (`bip-opt sweep --out DIR`) as a JSON record of the map it holds:
per point the status and its reason, the step energy, the seconds, and per double support
the closure treatment, the direct NLP's status and the feasibility verdict.

    python benchmarks/sweep_table.py DIR --command "bip-opt sweep ..." --wall-seconds S
        [--out benchmarks/results/sweep_9x9_nlp.json]

The map itself is made by the command (recorded in the JSON); this only reads its files.
"""

import argparse
import collections
import json
import os
import platform
from pathlib import Path

from bip_opt.gait.sweep import read_csv


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--command", required=True, help="the command that made the sweep")
    ap.add_argument("--wall-seconds", type=float, required=True, help="its wall time (s)")
    ap.add_argument("--out", default="benchmarks/results/sweep_9x9_nlp.json")
    a = ap.parse_args()
    d = Path(a.dir)
    points = []
    for r in read_csv(d / "sweep.csv"):
        entry = {k: r.get(k) for k in ("id", "speed_m_s", "step_length_m", "dsp_fraction", "status", "step_energy_J",
                                       "cost_of_transport", "solve_seconds")}
        entry["message"] = (r.get("message") or "")[:400]
        f = d / "points" / r["id"] / "summary.json"
        if f.is_file():
            for ph in json.loads(f.read_text())["phases"]:
                nlp = ph.get("direct_nlp") or {}
                entry[ph["name"]] = {
                    "converged": ph["converged"], "closure_treatment": ph.get("closure_treatment"),
                    "solve_seconds": ph["solve_seconds"], "nlp_status": nlp.get("status"),
                    "nlp_iterations": nlp.get("iterations"),
                    "feasibility": (nlp.get("feasibility") or {}).get("verdict"),
                    "from_the_nlp": "from the direct NLP" in ph["message"],
                }
        points.append(entry)
    statuses = collections.Counter(p["status"] for p in points)
    out = {
        "what": "a gait map read from its sweep directory (benchmarks/sweep_table.py)",
        "command": a.command, "wall_seconds": a.wall_seconds,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "counts": dict(statuses), "points": points,
    }
    tmp = Path(a.out).with_suffix(".tmp")
    tmp.write_text(json.dumps(out, indent=1) + "\n")
    os.replace(tmp, a.out)
    print(json.dumps(out["counts"]))


if __name__ == "__main__":
    main()
