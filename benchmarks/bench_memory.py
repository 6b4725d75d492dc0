"""Peak memory of the phase BVP solver against the number of mesh nodes, for a bound on
``[solver] max_nodes`` that a machine's memory can hold.

For each phase of the cyclic step (cyclic_dsp, two pieces and a junction; cyclic_ssp)
and each total mesh size m, a fresh interpreter builds the phase's problem exactly as
``gait.phase`` does (``_pieces_and_ends``, the final stage of ``homotopy_plan``,
``PhaseProblem``, the configured scheme) on the solver's initial mesh (``phase_mesh``
with m / pieces nodes per piece; ``solve_collocation``'s own mesh preparation adds the
junction copies, so the system has m nodes), from a smooth guess (the end states
joined linearly, projected onto the closure for the exact double support; costates
zero), and then does what the Newton iteration and the mesh error estimate do:

    sys = scheme(t, ny, fixed, junctions, params)      (the sparsity pattern)
    R = sys.residual(...);  J = sys.linearize(...);  lu = splu(J);  dZ = lu.solve(-R)
    sys.residual at Z + dZ                            (the line search's trial point)
    J, lu again while the first factor is alive        (the next Newton step, as in _newton)
    pp = sys.interpolant(...);  sys.defect(..., pp, problem.defect_groups)

recording ru_maxrss (KiB) before the system (baseline: imports, model, pieces,
problem, guess) and after each of these steps.  The values of the guess do not
matter, the sizes do.  peak = a + b m is fitted per phase by least squares on the
medians of the repetitions.

Independently one real ``solve_phase`` of cyclic_dsp with ``solver.nodes`` raised
(``--real-nodes``, ``--real-max-nodes``) runs in its own interpreter, alongside the
sweep on the second core, with a time limit; its peak is compared with the fit.

    python benchmarks/bench_memory.py [--nodes 250,500,1000,2000,4000] [--reps 3]
        [--real-nodes 400] [--real-max-nodes 1000] [--real-timeout 480] [--no-real]
        [--out benchmarks/results/memory.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PHASES = ("cyclic_dsp", "cyclic_ssp")
#: the children's environment: one BLAS thread (as solve_phase's default), no inherited pinning
THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def maxrss_bytes() -> int:
    """Peak resident memory of this process so far (ru_maxrss is KiB on Linux)."""
    return 1024 * resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def vm_hwm_bytes() -> int | None:
    """VmHWM of /proc/self/status (the peak RSS of this address space only)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return 1024 * int(line.split()[1])
    except OSError:
        pass
    return None


# --------------------------------------------------------------------------------------
# child: one phase, one mesh size
# --------------------------------------------------------------------------------------
class _Captured(Exception):
    """Raised by the capturing scheme with the arguments solve_collocation builds it with."""


def capture_scheme_args(problem, t, y, scheme):
    """(t, ny, fixed_idx, junctions, n_params) that ``solve_collocation`` passes to
    ``scheme`` on its first mesh pass: its own junction and fixed-node preparation,
    stopped before the system is built."""
    from bip_opt.bvp import solve_collocation

    class Capture(scheme):
        def __init__(self, *args):
            raise _Captured(args)

    try:
        solve_collocation(problem, t, y, scheme=Capture)
    except _Captured as exc:
        return exc.args[0]
    raise RuntimeError("solve_collocation did not build its scheme")


def child_step(phase: str, m: int) -> dict:
    rec = {"phase": phase, "m_requested": m, "rss": {}}
    import numpy as np
    from scipy.interpolate import interp1d
    from scipy.sparse.linalg import splu

    from bip_opt.gait.config import load_config
    from bip_opt.gait.phase import SCHEMES, homotopy_plan, lands_flat, pieces_and_ends, project_to_closure
    from bip_opt.gait.sequence import cyclic_step_specs
    from bip_opt.model import BipModel
    from bip_opt.pmp import PhaseProblem, phase_mesh

    rec["rss"]["after_imports"] = maxrss_bytes()
    bip = BipModel()
    cfg = load_config()
    spec = {s.name: s for s in cyclic_step_specs(bip, cfg)}[phase]
    pieces, breaks, x0, x1 = pieces_and_ends(bip, cfg, spec)
    final = homotopy_plan(spec.kind, cfg.solver, None)[-1]  # kappa = 0: the error control's problem
    problem = PhaseProblem(pieces, breaks, x0, x1, final, landing=lands_flat(cfg, spec))
    scheme = SCHEMES[cfg.solver.scheme]
    n_pieces = len(pieces)
    # the solver's mesh: phase_mesh's nodes per piece (switches shared), then one junction copy per switch
    per_piece = max(2, round(m / n_pieces))
    t0, _ = phase_mesh(breaks, per_piece)
    s = (t0 - t0[0]) / (t0[-1] - t0[0])
    X = (1.0 - s)[:, None] * x0[None, :] + s[:, None] * x1[None, :]
    if spec.kind == "dsp" and cfg.solver.closure == "exact":
        X = project_to_closure(pieces, breaks, t0, X)
    Y0 = np.concatenate([X, np.zeros_like(X)], axis=1).T  # (ny, m0): states, costates 0
    args = capture_scheme_args(problem, t0, Y0, scheme)
    t = args[0]
    y = interp1d(t0, Y0, axis=1, assume_sorted=True)(np.clip(t, t0[0], t0[-1]))
    p = np.zeros(sum(int(v) for v in args[4]))
    ny = int(args[1])
    rec.update(ny=ny, nx=int(problem.nx), m=int(t.size), pieces=n_pieces, nodes_per_piece=per_piece,
               junctions=len(args[3]), n_params=int(p.size), scheme=cfg.solver.scheme,
               closure=cfg.solver.closure if spec.kind == "dsp" else None)
    rss = rec["rss"]
    rss["baseline"] = maxrss_bytes()
    times = {}

    def mark(name, t_start):
        rss[name] = maxrss_bytes()
        times[name] = time.perf_counter() - t_start

    c = time.perf_counter()
    sys_ = scheme(*args)
    mark("scheme", c)
    c = time.perf_counter()
    R, rel, b = sys_.residual(problem, y, p)
    mark("residual", c)
    c = time.perf_counter()
    _, _, _, J = sys_.linearize(problem, y, p)
    mark("linearize", c)
    rec.update(unknowns=int(J.shape[0]), jac_nnz=int(J.nnz))
    c = time.perf_counter()
    try:
        lu = splu(J)
        dZ = lu.solve(-R)
        rec["lu_nnz"] = int(lu.L.nnz + lu.U.nnz)
        rec["singular"] = False
    except RuntimeError as exc:  # "Factor is exactly singular": the sizes are still those of a step
        rec["singular"] = str(exc)
        lu, dZ = None, np.zeros(J.shape[0])
    mark("splu_solve", c)
    c = time.perf_counter()
    Z = sys_.join(y, p)
    dZ = np.where(np.isfinite(dZ), dZ, 0.0)
    scale = 0.1 / max(1.0, float(np.max(np.abs(dZ))))  # a trial point near y (the sizes matter)
    yn, pn = sys_.split(Z + scale * dZ)
    Rn, _, _ = sys_.residual(problem, yn, pn)
    mark("line_search_residual", c)
    c = time.perf_counter()
    _, _, _, J = sys_.linearize(problem, yn, pn)  # the next step: the old factor is still alive
    try:
        lu2 = splu(J)
        lu2.solve(-Rn)
    except RuntimeError:
        lu2 = None
    mark("second_step", c)
    c = time.perf_counter()
    pp = sys_.interpolant(problem, yn)
    d = sys_.defect(problem, yn, pp, problem.defect_groups)
    mark("defect", c)
    rec["max_defect"] = float(np.max(d))
    rec["cache_entries"] = int(sum(len(v) for k, v in problem.cache.items() if isinstance(k, int)))
    rec["peak"] = maxrss_bytes()
    rec["vm_hwm"] = vm_hwm_bytes()
    rec["seconds"] = times
    del lu, lu2
    return rec


# --------------------------------------------------------------------------------------
# child: one real solve
# --------------------------------------------------------------------------------------
def child_real(phase: str, nodes: int, max_nodes: int, log: str | None = None) -> dict:
    from bip_opt.gait.config import load_config
    from bip_opt.gait.phase import solve_phase
    from bip_opt.gait.sequence import cyclic_step_specs
    from bip_opt.model import BipModel

    bip = BipModel()
    cfg = load_config(overrides={"solver": {"nodes": nodes, "max_nodes": max_nodes}})
    spec = {s.name: s for s in cyclic_step_specs(bip, cfg)}[phase]
    base = maxrss_bytes()
    c = time.perf_counter()
    say = None
    if log:  # one JSON line per progress message: the peak so far, should the solve be given up
        fh = open(log, "a", buffering=1)

        def say(msg):
            fh.write(json.dumps({"s": time.perf_counter() - c, "rss": maxrss_bytes(), "msg": msg}) + "\n")

    res = solve_phase(bip, cfg, spec, progress=say)
    seconds = time.perf_counter() - c
    acc = res.accuracy or {}
    return {
        "phase": phase, "nodes": nodes, "max_nodes": max_nodes, "success": bool(res.success),
        "message": res.message[:400], "closure": res.closure, "closure_fallback": res.closure_fallback is not None,
        "seconds": seconds, "baseline": base, "peak": maxrss_bytes(), "vm_hwm": vm_hwm_bytes(),
        "stage_nodes": [int(st.nodes) for st in res.stages],
        "final_nodes": int(res.stages[-1].nodes) if res.stages else None,
        "max_stage_nodes": max((int(st.nodes) for st in res.stages), default=None),
        "nodes_per_piece": acc.get("nodes_per_piece"),
    }


# --------------------------------------------------------------------------------------
# parent
# --------------------------------------------------------------------------------------
def child_command(*args) -> list:
    return [sys.executable, os.path.abspath(__file__), *map(str, args)]


def child_env() -> dict:
    return {**os.environ, **THREAD_ENV}


def run_child(args, timeout, tries=4, wait=30.0):
    """The JSON line of a child; a failed child is run again after ``wait`` s (src/ may be
    mid-edit by someone else when the child imports it), at most ``tries`` times."""
    for k in range(tries):
        r = subprocess.run(child_command(*args), env=child_env(), capture_output=True, text=True, timeout=timeout)
        if r.returncode == 0:
            out = json.loads(r.stdout.strip().splitlines()[-1])
            out["tries"] = k + 1
            return out
        print(f"child {args} failed (exit {r.returncode}), try {k + 1}/{tries}: "
              f"{r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ''}", flush=True)
        if k + 1 < tries:
            time.sleep(wait)
    raise RuntimeError(f"child {args} failed {tries} times ({r.returncode}): {r.stderr[-2000:]}")


def git_head() -> str | None:
    """The checked-out commit (read only; the work tree may hold others' edits)."""
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                           text=True, timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def machine() -> dict:
    import numpy as np
    import scipy

    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = 1024 * int(line.split()[1])
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "mem_total_bytes": mem, "machine": platform.machine(),
            "python": sys.version.split()[0], "numpy": np.__version__, "scipy": scipy.__version__,
            "child_env": THREAD_ENV}


def fit_line(ms, ys) -> dict:
    """Least squares y = a + b m; residuals and the largest relative one."""
    import numpy as np

    A = np.column_stack([np.ones(len(ms)), np.asarray(ms, float)])
    (a, b), *_ = np.linalg.lstsq(A, np.asarray(ys, float), rcond=None)
    res = np.asarray(ys, float) - (a + b * np.asarray(ms, float))
    return {"a_bytes": float(a), "b_bytes_per_node": float(b), "residuals_bytes": [float(r) for r in res],
            "max_abs_residual_bytes": float(np.max(np.abs(res))),
            "max_rel_residual": float(np.max(np.abs(res) / np.asarray(ys, float)))}


def summarize(rows, phase, m_values) -> dict:
    """Medians per m of the peak, the baseline and each step's peak; the fits."""
    by_m = {}
    for m in m_values:
        rs = [r for r in rows if r["phase"] == phase and r["m_requested"] == m]
        if not rs:
            continue
        steps = list(rs[0]["rss"])
        by_m[m] = {
            "m": rs[0]["m"], "runs": len(rs),
            "peak_bytes": statistics.median(r["peak"] for r in rs),
            "vm_hwm_bytes": statistics.median(r["vm_hwm"] for r in rs) if rs[0]["vm_hwm"] else None,
            "rss_median_bytes": {k: statistics.median(r["rss"][k] for r in rs) for k in steps},
            "seconds_median": {k: statistics.median(r["seconds"][k] for r in rs) for k in rs[0]["seconds"]},
            "unknowns": rs[0]["unknowns"], "jac_nnz": rs[0]["jac_nnz"], "lu_nnz": rs[0].get("lu_nnz"),
            "cache_entries": rs[0]["cache_entries"], "singular": rs[0]["singular"],
        }
    ms = [v["m"] for v in by_m.values()]
    peaks = [v["peak_bytes"] for v in by_m.values()]
    base = [v["rss_median_bytes"]["baseline"] for v in by_m.values()]
    newton = [v["rss_median_bytes"]["second_step"] for v in by_m.values()]
    first = next(iter(by_m.values()))
    one = [r for r in rows if r["phase"] == phase][0]
    return {
        "ny": one["ny"], "nx": one["nx"], "pieces": one["pieces"], "junctions": one["junctions"],
        "scheme": one["scheme"], "closure": one["closure"], "by_m": {str(k): v for k, v in by_m.items()},
        "fit_peak": fit_line(ms, peaks),
        "fit_peak_newton_only": fit_line(ms, newton),
        "fit_increment_over_baseline": fit_line(ms, [p - b for p, b in zip(peaks, base)]),
        "baseline_median_bytes": statistics.median(base),
        "lu_nnz_per_node": (first["lu_nnz"] / first["m"]) if first["lu_nnz"] else None,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nodes", default="250,500,1000,2000,4000", help="total mesh nodes of a phase")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--phases", default=",".join(PHASES))
    ap.add_argument("--real-nodes", type=int, default=400)
    ap.add_argument("--real-max-nodes", type=int, default=1000)
    ap.add_argument("--real-timeout", type=float, default=480.0, help="seconds; the real solve is given up after")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--child-timeout", type=float, default=600.0)
    ap.add_argument("--out", default="benchmarks/results/memory.json")
    a = ap.parse_args()
    m_values = [int(v) for v in a.nodes.split(",")]
    phases = a.phases.split(",")
    t_start = time.perf_counter()

    real_log = Path(tempfile.gettempdir()) / f"bench_memory_real_{os.getpid()}.log"
    real_log.unlink(missing_ok=True)
    real_cmd = child_command("--child-real", "cyclic_dsp", a.real_nodes, a.real_max_nodes, real_log)
    real_proc, real_tries = None, 0

    def start_real():
        return subprocess.Popen(real_cmd, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    if not a.no_real:  # on the second core, alongside the sweep
        real_proc, real_tries = start_real(), 1
        real_started = time.perf_counter()

    rows = []
    for rep in range(a.reps):  # repetitions outermost: a drift of the machine spreads over all sizes
        for phase in phases:
            for m in m_values:
                if real_proc is not None and real_tries < 3 and real_proc.poll() not in (None, 0):
                    # it failed (src/ mid-edit?): start it again, the time limit from now
                    print(f"real solve failed (exit {real_proc.returncode}); starting it again", flush=True)
                    real_proc.communicate()
                    real_proc, real_tries = start_real(), real_tries + 1
                    real_started = time.perf_counter()
                r = run_child(("--child-step", phase, m), a.child_timeout)
                r["rep"] = rep
                rows.append(r)
                print(f"rep {rep} {phase:10s} m={r['m']:5d} ny={r['ny']} baseline {r['rss']['baseline'] / 2**20:7.1f} MiB"
                      f"  peak {r['peak'] / 2**20:7.1f} MiB  ({sum(r['seconds'].values()):.1f} s"
                      f"{', SINGULAR' if r['singular'] else ''})", flush=True)

    real = None
    if real_proc is not None:
        remaining = max(1.0, a.real_timeout - (time.perf_counter() - real_started))
        try:
            out, err = real_proc.communicate(timeout=remaining)
            if real_proc.returncode == 0:
                real = json.loads(out.strip().splitlines()[-1])
            else:
                real = {"error": f"exit {real_proc.returncode}: {err[-1500:]}"}
        except subprocess.TimeoutExpired:
            real_proc.kill()
            real_proc.communicate()
            real = {"error": f"given up after {a.real_timeout:.0f} s (--real-timeout)", "nodes": a.real_nodes,
                    "max_nodes": a.real_max_nodes}
        if real_log.exists():  # the progress: peak so far at each message
            lines = [json.loads(x) for x in real_log.read_text().splitlines() if x.strip()]
            real["progress"] = lines
            real["peak_at_last_message"] = lines[-1]["rss"] if lines else None
            real_log.unlink()
        real["wall_seconds"] = time.perf_counter() - real_started
        real["tries"] = real_tries

    fits = {ph: summarize(rows, ph, m_values) for ph in phases}
    if real is not None and "peak" in real and real["phase"] in fits:
        f = fits[real["phase"]]["fit_peak"]
        m_real = real["max_stage_nodes"]
        pred = f["a_bytes"] + f["b_bytes_per_node"] * m_real
        real["predicted_peak_bytes"] = pred
        real["predicted_at_nodes"] = m_real
        real["measured_over_predicted"] = real["peak"] / pred

    result = {
        "what": "peak RSS (ru_maxrss) of one phase's collocation system: scheme pattern, residual, linearize, "
                "splu + solve, a line-search residual, a second linearize + splu with the first factor alive, "
                "interpolant + defect; fresh interpreter per point, medians of the repetitions; fit peak = a + b m",
        "machine": machine(), "git_head": git_head(), "reps": a.reps, "nodes": m_values,
        "raw": rows, "phases": fits, "real_solve": real,
        "wall_seconds": time.perf_counter() - t_start,
    }
    path = Path(a.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, path)

    print(f"\n{'phase':10s} {'ny':>3s} {'m':>6s} {'baseline MiB':>12s} {'peak MiB':>9s} {'fit MiB':>8s}")
    for ph, s in fits.items():
        f = s["fit_peak"]
        for v in s["by_m"].values():
            print(f"{ph:10s} {s['ny']:3d} {v['m']:6d} {v['rss_median_bytes']['baseline'] / 2**20:12.1f} "
                  f"{v['peak_bytes'] / 2**20:9.1f} {(f['a_bytes'] + f['b_bytes_per_node'] * v['m']) / 2**20:8.1f}")
        print(f"{ph}: peak = {f['a_bytes'] / 2**20:.1f} MiB + {f['b_bytes_per_node'] / 1024:.1f} KiB x m "
              f"(max residual {100 * f['max_rel_residual']:.1f} %)")
    if real is not None:
        if "peak" in real:
            print(f"real solve {real['phase']} nodes={real['nodes']} max_nodes={real['max_nodes']}: "
                  f"{'converged' if real['success'] else 'not converged'}, final mesh {real['final_nodes']}, "
                  f"peak {real['peak'] / 2**20:.1f} MiB, predicted {real['predicted_peak_bytes'] / 2**20:.1f} MiB "
                  f"at {real['predicted_at_nodes']} nodes, {real['seconds']:.0f} s")
        else:
            print(f"real solve: {real['error']}")
    print("wrote", path)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child-step":
        print(json.dumps(child_step(sys.argv[2], int(sys.argv[3]))))
    elif len(sys.argv) > 1 and sys.argv[1] == "--child-real":
        print(json.dumps(child_real(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]),
                                    sys.argv[5] if len(sys.argv) > 5 else None)))
    else:
        main()
