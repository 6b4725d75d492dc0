"""What "converged" means: the error control (mesh refinement until the defects meet the
tolerance, then the open-loop replay and the closure between the nodes), and the
closure's residual and projection.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ...bvp import interval_index, junction_intervals, solve_collocation
from ...pmp import PhaseProblem
from ..replay import forward_drift, segmented_drift
from .result import PlanOutcome, Stage
from .settings import CLOSURE_TOL_M, MIN_DEFECT_TOL, NEWTON_MAX_ITER, NEWTON_XTOL, SCHEMES


def max_closure(pieces, breaks, t, Y) -> float | None:
    """Largest closure residual (m; the foot angle as the tip's displacement) over the mesh."""
    worst = None
    k_of = interval_index(breaks, t)
    for k, piece in enumerate(pieces):
        if not piece.nh:
            continue
        sel = k_of == k
        C, _ = piece.closure(Y[: piece.n, sel].T)
        c = np.abs(C[:, :2]).max(axis=1)
        if piece.nh == 3:
            c = np.maximum(c, np.abs(C[:, 2]) * piece.ell)
        worst = float(c.max()) if worst is None else max(worst, float(c.max()))
    return worst


def project_to_closure(pieces, breaks, t, X, iterations: int = 4):
    """States on the closure manifold: at each node of a piece with a closure, the
    configuration moved (Gauss-Newton, least change) to C(q) = 0 and the velocity
    projected onto Phi v = 0, the momentum p = M v recomputed.

    The direct stage meets the closure only in the penalized sense (mm); with the exact
    closure the BVP's motion stays on C = dC/dt = 0, so its first stage starts there.

    Parameters
    ----------
    pieces, breaks : as in :class:`PhaseProblem`
    t : ndarray, shape (m,)
    X : ndarray, shape (m, 2 n)
        (q, p) at the nodes; not modified.

    Returns
    -------
    ndarray, shape (m, 2 n)
    """
    X = np.array(X, dtype=float)
    k_of = interval_index(breaks, t)
    for k, piece in enumerate(pieces):
        sel = np.flatnonzero(k_of == k)
        if not piece.nh or sel.size == 0:
            continue
        n = piece.n
        q, p = X[sel, :n], X[sel, n:]
        M = piece.kinematics(q).M
        v = np.linalg.solve(M, p[..., None])[..., 0]
        for _ in range(iterations):
            C, Phi = piece.closure(q)
            q = q - np.einsum("kij,kj->ki", np.linalg.pinv(Phi), C)
        C, Phi = piece.closure(q)
        v = v - np.einsum("kij,kj->ki", np.linalg.pinv(Phi), np.einsum("kij,kj->ki", Phi, v))
        M = piece.kinematics(q).M
        X[sel, :n], X[sel, n:] = q, np.einsum("kij,kj->ki", M, v)
    return X


def check_accuracy(bip, problem: PhaseProblem, out: PlanOutcome, solver, name: str, say):
    """Error control of the converged plan's solution (docs/ocp.md): refine the mesh until
    the continuous defect of every interval, states and costates, is <= ``solver.tol``;
    then replay the controls open loop (``replay.forward_drift``) and measure the
    closure between the nodes; while the drift exceeds ``solver.drift_tol_rad`` (or the
    closure 0.01 mm), divide the defect tolerance by ten and refine on.  Where that
    ladder ends (a tightened tolerance cannot be met: Newton's round-off floor, or the
    mesh limit; or the tolerance would go below ``MIN_DEFECT_TOL``) with the closure met and only the
    open-loop drift too large, the last solution that met its tolerance is replayed in
    segments of bounded amplification (``replay.segmented_drift``): converged when that
    drift is within ``solver.drift_tol_rad`` (docs/ocp.md, "The replay check").  Fails
    when the mesh limit ``solver.max_nodes`` comes before the first tolerance is met.

    Updates ``out`` (t, Y, p, stages); returns (success, message, accuracy dict).
    """
    scheme = SCHEMES[solver.scheme]
    final = problem.with_params(out.params)
    tol = solver.tol
    acc = {"scheme": solver.scheme, "order": scheme.order, "tol": solver.tol, "drift_tol_rad": solver.drift_tol_rad,
           "closure_tol_m": CLOSURE_TOL_M if final.pieces[-1].nc else None, "max_nodes": solver.max_nodes}
    last = None  # (tolerance, open-loop drift) of the last pass that met its tolerance and the closure
    while True:
        stage_problem = final.with_params(replace(out.params, label="refine"))  # fresh work counters

        def report(n_pass, nodes, niter, d):
            say(f"{name}: refine   mesh {nodes} nodes, {niter} Newton steps, defect states {d[0]:.1e} "
                f"costates {d[1]:.1e} (tol {tol:.0e})")

        res = solve_collocation(stage_problem, out.t, out.Y, tol=min(solver.newton_tol, 0.01 * tol),
                                max_iter=NEWTON_MAX_ITER, refine=True, mesh_tol=tol, max_nodes=solver.max_nodes,
                                max_refinements=60, scheme=scheme, p0=out.p, progress=report, xtol=NEWTON_XTOL)
        work = dict(stage_problem.stats, linear_solve_seconds=res.linear_solve_seconds)
        closure = max_closure(final.pieces, final.breaks, res.t, res.y) if res.success else None
        out.stages.append(Stage(f"refine {tol:.0e}", out.params.r_S, out.params.r_h, 0.0, res.success, res.niter,
                                res.n_nodes, res.max_residual, res.seconds, res.message, closure,
                                [float(r) for r in res.residual_history], work))
        if not res.success:
            failed = f"error control at defect tolerance {tol:.0e} did not converge: {res.message}"
            if last is not None:
                return _segmented_check(bip, final, out, solver, name, say, acc, last, failed)
            acc["defect_tol_used"] = tol
            acc["converged"] = False
            return False, failed, acc
        acc["defect_tol_used"] = tol
        out.t, out.Y, out.p = res.t, res.y, res.p
        k_of = final.piece_of(res.t)
        acc["nodes_per_piece"] = [int(np.sum(k_of == k)) for k in range(len(final.pieces))]
        acc["max_defect_states"], acc["max_defect_costates"] = res.defect_by_group
        drift = dict(forward_drift(bip, stage_problem, res.t, res.y, scheme), check="open loop")
        acc["forward_drift"] = drift
        dev = drift.get("max_angle_deviation_rad", np.inf)
        cl = between_closure(final, res.t, res.y, scheme) if final.pieces[-1].nc else None
        acc["max_closure_between_nodes_m"] = cl
        say(f"{name}: replay   drift {dev:.2e} rad (limit {solver.drift_tol_rad:g})"
            + (f", closure {1e3 * cl:.4f} mm between the nodes (limit {1e3 * CLOSURE_TOL_M:g})" if cl is not None else ""))
        closure_met = cl is None or cl <= CLOSURE_TOL_M
        if dev <= solver.drift_tol_rad and closure_met:
            acc["converged"] = True
            return True, "converged", acc
        what = (f"the open-loop replay drifts {dev:.2e} rad (limit {solver.drift_tol_rad:g})"
                if dev > solver.drift_tol_rad else f"the closure reaches {1e3 * cl:.4f} mm")
        last = (tol, drift) if closure_met else None
        if tol / 10 < MIN_DEFECT_TOL:
            failed = f"{what} with the defect at {tol:.0e}, the smallest tolerance tried"
            if last is not None:
                return _segmented_check(bip, final, out, solver, name, say, acc, last, failed)
            acc["converged"] = False
            return False, failed, acc
        tol /= 10


def _segmented_check(bip, final, out: PlanOutcome, solver, name, say, acc, last, failed):
    """The end of the tolerance ladder: the last solution that met its defect tolerance
    (``out``), with its closure met, replayed in segments of bounded amplification."""
    tol, drift = last
    problem = final.with_params(replace(out.params, label="refine"))
    seg = segmented_drift(bip, problem, out.t, out.Y, SCHEMES[solver.scheme])
    acc["defect_tol_used"] = tol
    acc["forward_drift"] = dict(drift, check="segments", segmented=seg)
    if "failed" in seg:
        acc["converged"] = False
        return False, f"{failed}; the replay in segments failed: {seg['failed']}", acc
    dev = seg["max_angle_deviation_rad"]
    say(f"{name}: replay   in {seg['segments']} segments (an angle error grows at most {seg['gain_limit']:g}x "
        f"in each; up to {max(seg['amplification']):.2g}x over a piece): drift {dev:.2e} rad "
        f"(limit {solver.drift_tol_rad:g}) at the defect {tol:.0e}")
    if dev <= solver.drift_tol_rad:
        acc["converged"] = True
        return True, "converged", acc
    acc["converged"] = False
    return False, (f"{failed}; in segments of at most {seg['gain_limit']:g}x amplification it drifts {dev:.2e} rad "
                   f"(limit {solver.drift_tol_rad:g})"), acc


def between_closure(problem: PhaseProblem, t, Y, scheme) -> float:
    """Largest closure residual (m) at the nodes and at the defect points of every interval
    of the solution's interpolant, over the pieces with a closure."""
    from ...bvp import DEFECT_POINTS

    system = scheme(t, problem.ny, (), junction_intervals(t, problem.junction_times), problem.junction_params)
    pp = system.interpolant(problem, Y)
    reg = np.flatnonzero(system.regular)
    tau = np.concatenate([t, (t[reg, None] + DEFECT_POINTS[None, :] * system.h[reg, None]).ravel()])
    return max_closure(problem.pieces, problem.breaks, tau, pp(tau))


def binding_note(problem: PhaseProblem, res, ws) -> str:
    """What binds at the failed iterate, and what the direct stage could not meet."""
    parts = []
    if np.all(np.isfinite(res.y)):
        found = {}
        for k, piece in enumerate(problem.pieces):
            sel = np.flatnonzero(problem.piece_of(res.t) == k)
            for name, b in piece.binding(res.t[sel], res.y[:, sel].T, problem.params).items():
                e = found.setdefault(name, dict(b))
                e["nodes"] = max(e["nodes"], b["nodes"]) if e is not b else e["nodes"]
                e["slack"] = max(e["slack"], b["slack"])
        def rank(item):
            return (-item[1]["slack"], -item[1]["nodes"])
        items = sorted(found.items(), key=rank)[:4]
        if items:
            parts.append("binding at the last iterate: " + "; ".join(
                f"{n} ({'needs ' + format(b['slack'], '.3g') + ' N of slack, ' if b['slack'] > 0 else ''}"
                f"active at {b['nodes']} nodes, from t = {b['t']:.3f} s)" for n, b in items))
    if ws.violations:
        parts.append("the direct stage could not meet " + "; ".join(
            f"{n} (by {v:.3g} at t = {tt:.3f} s)" for n, v, tt in ws.violations[:3]))
    return (". " + ". ".join(parts)) if parts else ""
