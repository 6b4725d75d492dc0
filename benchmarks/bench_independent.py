"""The NLP's verdicts on the 5 x 5 map against an independent solver (tests/independent_dsp.py).

    python benchmarks/bench_independent.py [--workers 2] [--maxiter 300]

For every point of ``benchmarks/results/infeasibility_mesh.json`` (the double support of
the cyclic step on the map of docs/results.md, the NLP's feasibility verdict on 20, 40
and 80 intervals), the feasibility problem of ``tests/independent_dsp.py`` (Pinocchio's RNEA,
trapezoidal collocation on 5 + 12 intervals, SLSQP from a cubic guess) is solved, and
``benchmarks/results/independent_check.json`` records both verdicts.  A point the NLP
certifies infeasible that the independent solver makes feasible would refute the
certificate; a feasible point the independent solver cannot make feasible measures its
own reach.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

HERE = Path(__file__).parent
SRC = HERE / "results" / "infeasibility_mesh.json"
OUT = HERE / "results" / "independent_check.json"


def _one(args):
    point, maxiter, mesh, level = args
    from threadpoolctl import threadpool_limits

    sys.path.insert(0, str(HERE.parent / "tests"))
    from independent_dsp import check

    from bip_opt.gait.config import load_config
    from bip_opt.model import BipModel

    with threadpool_limits(1):
        cfg = load_config(overrides={"gait": {"speed_m_s": point["speed_m_s"],
                                              "step_length_m": point["step_length_m"]}})
        out = check(BipModel(), cfg, maxiter=maxiter, n_rocker=mesh[0], n_flat=mesh[1], closure_level=level)
    verdicts = {m: v["verdict"] for m, v in point["meshes"].items()}
    return {"id": point["id"], "speed_m_s": point["speed_m_s"], "step_length_m": point["step_length_m"],
            "nlp_verdicts": verdicts, "independent": out}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--maxiter", type=int, default=300)
    ap.add_argument("--rocker", type=int, default=5, help="trapezoid intervals of the heel rocker")
    ap.add_argument("--flat", type=int, default=12, help="trapezoid intervals of the foot-flat part")
    ap.add_argument("--only", default=None, help="comma-separated point ids")
    ap.add_argument("--closure-level", choices=("acceleration", "position"), default="acceleration")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    points = json.loads(SRC.read_text())["points"]
    if args.only:
        points = [p for p in points if p["id"] in args.only.split(",")]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as ex:
        rows = []
        for r in ex.map(_one, [(p, args.maxiter, (args.rocker, args.flat), args.closure_level) for p in points]):
            ind = r["independent"]
            print(f"{r['id']}: NLP {r['nlp_verdicts']}, independent "
                  f"{'feasible' if ind['feasible'] else 'not feasible'} ({ind['message']}, {ind['iterations']} it, "
                  f"eq {ind['max_equality_violation']:.1e}, rows {ind['max_inequality_violation_N']:.1e} N, "
                  f"{ind['seconds']:.0f} s)", file=sys.stderr, flush=True)
            rows.append(r)
    infeasible = [r for r in rows if r["nlp_verdicts"].get("20") == "infeasible"]
    feasible = [r for r in rows if r["nlp_verdicts"].get("20") == "feasible"]
    result = {
        "command": "python benchmarks/bench_independent.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "independent_solver": f"tests/independent_dsp.py: Pinocchio RNEA, trapezoid {args.rocker} + {args.flat} "
                              f"intervals, closure at {args.closure_level} level, "
                              f"SLSQP (maxiter {args.maxiter}) from a cubic guess, finite-difference Jacobians",
        "summary": {
            "nlp_infeasible": len(infeasible),
            "nlp_infeasible_made_feasible_by_the_independent_solver": [r["id"] for r in infeasible
                                                                        if r["independent"]["feasible"]],
            "nlp_feasible": len(feasible),
            "nlp_feasible_also_feasible_independently": sum(r["independent"]["feasible"] for r in feasible),
            "wall_s": time.perf_counter() - t0,
        },
        "points": rows,
    }
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
