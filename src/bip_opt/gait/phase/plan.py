"""The homotopy plan: the stages of the tracking continuation (``track``, ``untrack``,
``closure``), run on one mesh, with smaller steps inserted where a stage fails and the
arclength continuation around a turning point in the tracking factor.
"""

from __future__ import annotations

import math
from dataclasses import replace

from ...bvp import arclength, solve_collocation
from ...pmp import PhaseProblem, StageParams, Tracking
from .accuracy import max_closure
from .result import PlanOutcome, Stage
from .settings import ARCLENGTH_MAX_STEPS, FIRST_STAGE_MAX_ITER, MAX_INSERTED_STAGES, NEWTON_MAX_ITER, NEWTON_XTOL, SCHEMES, TRACK_KAPPAS_DOWN, TRACK_KAPPA_MAX, TRACK_KAPPA_START, TRACK_KAPPA_START_EXACT


def homotopy_plan(kind: str, solver: dict, tracking: Tracking) -> list:
    """The stages of :func:`solve_phase` (module docstring), as immutable StageParams.

    The penalized problem itself (r_S = r_h = ``solver.paper_level``) from the first
    stage, with the tracking term at kappa = 1, then kappa down to 0, then (double
    support) the closure factor alone up through ``solver.closure_levels``.
    """
    r = solver.paper_level
    # the direct stage's costates ignore the closure's multipliers (they are determined
    # only up to them, docs/ocp.md): with the exact closure the extremal starts farther
    # from them and the tracking starts stronger (measured on the walk's two double
    # supports: kappa = 1 and 10 fail on both, 100 on the cyclic one, 1000 converges)
    k0 = TRACK_KAPPA_START_EXACT if (kind == "dsp" and solver.closure == "exact") else TRACK_KAPPA_START
    plan = [StageParams("track", r, r, k0, tracking=tracking)]
    plan += [StageParams("track", r, r, k, tracking=tracking) for k in (100.0, 10.0, 1.0) if k < k0]
    plan += [StageParams("untrack", r, r, k, tracking=tracking if k > 0 else None) for k in TRACK_KAPPAS_DOWN]
    if kind == "dsp" and solver.closure == "penalty":
        plan += [StageParams("closure", r, r_h) for r_h in solver.closure_levels if r_h > r]
    return plan


def intermediate_stage(prev: StageParams | None, failed: StageParams) -> StageParams | None:
    """A stage between the last converged one and one that failed (adaptive continuation).

    From the warm start (``prev`` None) the tracking is made ten times stronger (up to
    kappa = TRACK_KAPPA_MAX); between two stages the parameter that changed (kappa or
    r_h) is interpolated geometrically (kappa -> 0 goes through kappa_prev / 10).
    None when no smaller step exists.
    """
    if prev is None:
        if failed.kappa <= 0 or failed.kappa * 10 > TRACK_KAPPA_MAX:
            return None
        return replace(failed, kappa=failed.kappa * 10)
    if failed.kappa != prev.kappa:
        k = prev.kappa / 10 if failed.kappa == 0 else math.sqrt(prev.kappa * failed.kappa)
        if not (min(prev.kappa, failed.kappa) < k < max(prev.kappa, failed.kappa)) or abs(k - prev.kappa) < 1e-3 * prev.kappa:
            return None
        return replace(failed, kappa=k, tracking=failed.tracking or prev.tracking)
    if failed.r_h != prev.r_h and prev.r_h > 0:
        r = math.sqrt(prev.r_h * failed.r_h)
        if abs(r / prev.r_h - 1) < 0.05:
            return None
        return replace(failed, r_h=r)
    return None


def run_plan(problem: PhaseProblem, todo: list, t, Y, solver, name: str, say, adapt: int = MAX_INSERTED_STAGES,
              p0=None) -> PlanOutcome:
    """Solve the stages of ``todo`` in turn from (t, Y) (junction parameters ``p0``),
    inserting at most ``adapt`` smaller steps on failure."""
    todo = list(todo)
    out = PlanOutcome([], True, False, "converged", t, Y, None, None, p=p0)
    scheme = SCHEMES[solver.scheme]
    inserted = 0
    while todo:
        params = todo.pop(0)
        stage_problem = problem.with_params(params)
        # from the direct stage, a failing first stage is given up early (a smaller step follows)
        max_iter = NEWTON_MAX_ITER if out.params is not None else FIRST_STAGE_MAX_ITER
        res = solve_collocation(stage_problem, out.t, out.Y, tol=solver.newton_tol, max_iter=max_iter,
                                scheme=scheme, p0=out.p, xtol=NEWTON_XTOL)
        _record_stage(out, problem, stage_problem, params, res, name, say)
        if not res.success:
            between = intermediate_stage(out.params, params)
            if between is not None and inserted >= adapt:
                out.limited, between = True, None
            if between is not None:
                inserted += 1
                out.inserted = inserted
                say(f"{name}: smaller continuation step: kappa={between.kappa:g}, r_h={between.r_h:g}")
                todo[:0] = [between, params]
                continue
            rescued, note = _around_turning_point(problem, out, params, solver, scheme, name, say)
            if rescued is None:
                out.success = False
                out.message = (f"stage {params.label} (r_S={params.r_S:g}, r_h={params.r_h:g}, "
                               f"kappa={params.kappa:g}) did not converge: {res.message}{note}")
                out.failed = (stage_problem, res)
                return out
            res = rescued
        out.t, out.Y, out.params, out.p = res.t, res.y, params, res.p
        if params.kappa == 0.0 and params.r_S >= solver.paper_level:
            out.paper_ok = True
    return out


def _record_stage(out: PlanOutcome, problem: PhaseProblem, stage_problem: PhaseProblem, params: StageParams, res,
                  name: str, say, how: str = "") -> None:
    """Append the Stage of the solve ``res`` of ``params`` to ``out`` and say its line."""
    closure = max_closure(problem.pieces, problem.breaks, res.t, res.y) if res.success else None
    out.stages.append(Stage(params.label, params.r_S, params.r_h, params.kappa, res.success, res.niter,
                            res.n_nodes, res.max_residual, res.seconds, res.message, closure,
                            [float(r) for r in res.residual_history],
                            dict(stage_problem.stats, linear_solve_seconds=res.linear_solve_seconds)))
    extra = f", closure {1e3 * closure:.3f} mm" if closure is not None else ""
    say(f"{name}: {params.label:8s} r_S={params.r_S:<8g} r_h={params.r_h:<8g} "
        f"kappa={params.kappa:<7g} {'ok' if res.success else 'FAILED'}{how} in {res.niter} Newton steps, "
        f"defect {res.max_residual:.1e}{extra}, {res.seconds:.1f} s")


def _around_turning_point(problem: PhaseProblem, out: PlanOutcome, params: StageParams, solver, scheme, name: str,
                          say) -> tuple:
    """The stage ``params`` that natural continuation in kappa could not reach from the
    last converged stage ``out.params``: pseudo-arclength continuation in kappa
    (:func:`bip_opt.bvp.arclength`) on the same mesh, then Newton at ``params.kappa``
    from the path's point there, both recorded as stages of ``out`` ("arclength", then
    the stage's own label).  Only for a decrease of kappa at the same penalty factors
    and tracking reference: a turning point of the path in kappa (docs/ocp.md, "The
    homotopy plan").  Returns (converged BVPResult or None, a note for the message)."""
    prev = out.params
    if (prev is None or prev.tracking is None or params.r_S != prev.r_S or params.r_h != prev.r_h
            or not params.kappa < prev.kappa):
        return None, ""
    tracking = prev.tracking
    arc = arclength(lambda k: problem.with_params(replace(params, kappa=k, tracking=tracking)), out.t, out.Y,
                    out.p, prev.kappa, params.kappa, tol=solver.newton_tol, scheme=scheme,
                    max_steps=ARCLENGTH_MAX_STEPS)
    out.stages.append(Stage("arclength", params.r_S, params.r_h, params.kappa, arc.success, arc.newton_steps,
                            int(out.t.size), math.nan, arc.seconds, arc.message, None,
                            [float(k) for k in arc.lam_path]))
    say(f"{name}: arclength in kappa from {prev.kappa:g} towards {params.kappa:g}: {arc.message} "
        f"(kappa between {min(arc.lam_path):.4g} and {max(arc.lam_path):.4g}, {arc.newton_steps} Newton steps), "
        f"{arc.seconds:.1f} s")
    if not arc.success:
        return None, f"; arclength continuation from kappa={prev.kappa:g}: {arc.message}"
    stage_problem = problem.with_params(params)
    res = solve_collocation(stage_problem, out.t, arc.y, tol=solver.newton_tol, max_iter=NEWTON_MAX_ITER,
                            scheme=scheme, p0=arc.p, xtol=NEWTON_XTOL)
    _record_stage(out, problem, stage_problem, params, res, name, say, how=" from the arclength path")
    if not res.success:
        return None, f"; from the arclength path's point at kappa={params.kappa:g}: {res.message}"
    return res, ""
