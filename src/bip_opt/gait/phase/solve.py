"""The entry point, :func:`solve_phase`: it chooses the start (a kept plan, the direct NLP,
a neighbouring gait's solution, the polynomial direct stage and the homotopy), runs it,
then the error control, and falls back to the paper's penalty closure for a double
support whose exact closure fails.
"""

from __future__ import annotations

import copy
import time
from dataclasses import replace

import numpy as np
from scipy.interpolate import CubicSpline

from ...jobs import blas_threads as blas_threads_limited
from ...model import BipModel
from ...pmp import PhaseProblem, Tracking, phase_mesh
from .accuracy import binding_note, project_to_closure
from .finish import finish
from .plan import homotopy_plan, run_plan
from .result import PhaseResult, PlanOutcome, PlanState, plan_fingerprint
from .settings import FAIL_FAST_INSERTED_STAGES, MAX_INSERTED_STAGES, TRACK_ANGLE_UNIT, TRACK_MOMENTUM_UNIT
from .spec import PhaseSpec, lands_flat, pieces_and_ends
from .starts import direct_solution, resolve_phase, solve_from_nlp
from .warmstart import warm_start


def solve_phase(bip: BipModel, cfg, spec: PhaseSpec, progress=None, chain=None,
                blas_threads: int | None = 1, initial: PhaseResult | None = None,
                error_control: bool = True, fail_fast: bool = False,
                end_state_hessian: bool | str = False, keep_plan: bool = False,
                resume: PlanState | None = None, nlp_piece_intervals: tuple | None = None) -> PhaseResult:
    """Solve one phase by the homotopy plan of the module docstring.

    Parameters
    ----------
    bip : BipModel
    cfg : GaitConfig
    spec : PhaseSpec
    progress : callable, optional
        Called with one line of text per event.
    chain : PlanarChain, optional
        Built from ``bip`` when absent.
    blas_threads : int or None
        BLAS threads during the solve (threadpoolctl); None leaves them as they are.
        The default 1: the solver's linear algebra is many small matrices, which extra
        threads only slow down, and ``--jobs N`` processes must not oversubscribe the
        cores (docs/results.md measures both).
    initial : PhaseResult, optional
        A solved phase of the same kind from a neighbouring gait (continuation across
        gait parameters): its solution, mapped onto this phase in normalized time,
        starts the final stage directly (no direct stage, no homotopy).  If that does
        not converge, the phase is solved from the direct stage as usual.
    error_control : bool
        False: the solution of the discrete equations on the initial mesh
        (``solver.nodes`` per piece), without refinement, replay or closure checks
        between the nodes (``accuracy`` None; ``success`` says only that the plan
        converged there).  The mesh then depends on the phase's times alone, so J* is
        a smooth function of the end states: what a finite difference of J* and the
        outer optimization of :mod:`bip_opt.gait.optimize` need.
    fail_fast : bool
        Give up sooner: at most FAIL_FAST_INSERTED_STAGES smaller continuation steps, no
        fallback to the penalty (the outer optimization's trial points: a failure there
        shortens the step, and the closure treatment stays that of the start).
    end_state_hessian : bool or "breaks"
        Also the Hessian of J* with respect to the end states of a converged solution
        (:func:`end_state_hessian`, into ``PhaseResult.end_state_hessian``); "breaks":
        with respect to the end states and the pieces' end times (free timing).
    keep_plan : bool
        Keep the converged plan, before the error control, in ``PhaseResult.plan``.
    resume : PlanState, optional
        The kept plan of an earlier solve of this phase: where it :meth:`~PlanState.serves`
        this solve (the same spec, configuration and continuation), the solve goes on
        from it (the error control, or none, and the Hessian) instead of solving the
        direct stage and the homotopy again; otherwise it is ignored.  Not with
        ``initial``.
    nlp_piece_intervals : tuple of int, optional
        With ``solver.direct = "nlp"``: the NLP's intervals per piece, instead of
        ``solver.nlp_intervals`` shared in proportion to the pieces' durations (a fixed-mesh
        difference of J* in a duration keeps its base point's counts:
        :func:`bip_opt.gait.nlp.piece_intervals`).
    """
    args = (bip, cfg, spec, progress, chain, initial, error_control, fail_fast, end_state_hessian, keep_plan, resume,
            nlp_piece_intervals)
    with blas_threads_limited(blas_threads):
        return solve_with_fallback(*args)


def solve_with_fallback(bip, cfg, spec, progress, chain, initial, error_control=True,
                         fail_fast=False, hessian=False, keep_plan=False, resume=None,
                         nlp_piece_intervals=None) -> PhaseResult:
    """The phase with the configured closure; a double support whose exact closure fails
    is solved again with the paper's penalty (``closure_fallback`` says why).

    The exact closure's BVP is the harder one to start (docs/ocp.md): of the twelve
    one-change cases of benchmarks/bench_robustness.py, one fails from the direct stage
    while its penalty version converges.  The fallback's result is the penalized
    problem's, with its closure residual reported (mm, not 0.01 mm).
    """
    res = solve_configured(bip, cfg, spec, progress, chain, initial, error_control,
                           adapt=FAIL_FAST_INSERTED_STAGES if fail_fast else MAX_INSERTED_STAGES, hessian=hessian,
                           keep_plan=keep_plan, resume=resume, nlp_piece_intervals=nlp_piece_intervals)
    if spec.kind != "dsp":
        return res
    res.closure = cfg.solver.closure
    if res.success or res.infeasible is not None or cfg.solver.closure != "exact" or fail_fast:
        return res  # certified infeasible: the penalty's contact rows and torque box are the same
    say = progress or (lambda msg: None)
    say(f"{spec.name}: the exact closure failed ({res.message[:120]}); solving with the paper's penalty")
    pen = replace(cfg, solver=replace(cfg.solver, closure="penalty"))
    again = solve_configured(bip, pen, spec, progress, chain,
                             initial if initial and initial.closure == "penalty" else None, error_control,
                             hessian=hessian, keep_plan=keep_plan)
    again.closure, again.closure_fallback = "penalty", res.message
    again.seconds += res.seconds
    if again.direct_nlp is None:  # the NLP of the exact closure's attempt (the penalty has none)
        again.direct_nlp = res.direct_nlp
    if res.solution == "direct NLP" and not again.success:  # the exact problem's NLP solution is the answer
        res.message += f"; the penalty closure: {again.message[:200]}"
        res.seconds = again.seconds  # both attempts
        return res
    return again


def solve_configured(bip, cfg, spec, progress, chain, initial=None, error_control=True,
                     adapt: int = MAX_INSERTED_STAGES, hessian: bool = False, keep_plan: bool = False,
                     resume: PlanState | None = None, nlp_piece_intervals: tuple | None = None) -> PhaseResult:
    """The phase with the configured closure treatment (no fallback to another): the first of
    these starts that converges.

    1. A kept plan of the same problem (``resume``): its error control only.
    2. With ``solver.direct = "nlp"``: the NLP from the neighbour's NLP solution (``initial``),
       then from scratch (:func:`bip_opt.gait.phase.starts.solve_from_nlp`).  A certified
       verdict of infeasibility ends the solve there.
    3. The neighbour's indirect solution (``initial``): the final stage from it.
    4. The polynomial direct stage and the homotopy plan.

    When every start fails and an NLP converged, the result is that NLP's own solution,
    marked ``solution = "direct NLP"`` (:func:`bip_opt.gait.phase.starts.direct_solution`).
    """
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    solver = cfg.solver
    if (resume is not None and initial is None and nlp_piece_intervals is None  # a kept plan has its own mesh
            and resume.serves(bip, spec, cfg, adapt)):
        return _from_kept_plan(bip, cfg, spec, say, chain, resume, error_control, hessian, keep_plan, t_start)
    # a single support over obstacles, and a stair's phases, start from the NLP whatever
    # solver.direct says: the polynomial warm start's motion passes through the obstacles,
    # and its homotopy fails (docs/ocp.md); the polynomial start knows no stairs
    nlp_mode = ((solver.direct == "nlp" or bool(spec.obstacles) or spec.on_stair)
                and (spec.kind == "ssp" or solver.closure == "exact"))
    nlp, verdict = None, None
    from_nlp = None  # the result from a converged NLP whose final stage failed: its solution is the answer then
    if initial is not None and nlp_mode and getattr(initial, "nlp_motion", None) is not None:
        say(f"{spec.name}: the direct NLP from a neighbouring gait's")
        res, nlp, verdict = solve_from_nlp(bip, cfg, spec, say, chain, error_control, hessian, t_start,
                                           guess=initial.nlp_motion, piece_intervals=nlp_piece_intervals)
        if res is not None and (res.success or res.infeasible is not None):
            if res.success:
                res.message = "converged (from a neighbouring gait's direct NLP, no homotopy)"
            return res
        from_nlp = res
        say(f"{spec.name}: the NLP from the neighbour's did not converge ({nlp['message']}); from scratch")
    if nlp_mode:
        res, nlp, verdict = solve_from_nlp(bip, cfg, spec, say, chain, error_control, hessian, t_start,
                                           verdict=verdict, piece_intervals=nlp_piece_intervals)
        if res is not None and (res.success or res.infeasible is not None):
            return res
        from_nlp = res if res is not None else from_nlp
        say(f"{spec.name}: the NLP start did not converge ({nlp['message']})")
    if initial is not None:
        say(f"{spec.name}: from the solution of a neighbouring gait")
        res = resolve_phase(bip, cfg, spec, initial, progress, chain, error_control, label="neighbour",
                            hessian=hessian)
        if res.success:
            res.message = "converged (from a neighbouring gait)"
            res.direct_nlp = nlp
            return res
        say(f"{spec.name}: the neighbour's solution did not converge; solving from the direct stage")
    res = _from_polynomial(bip, cfg, spec, say, chain, error_control, hessian, keep_plan, adapt, t_start)
    res.direct_nlp = nlp
    if not res.success and from_nlp is not None:
        return direct_solution(from_nlp, res)
    return res


def _from_kept_plan(bip, cfg, spec, say, chain, resume: PlanState, error_control, hessian, keep_plan,
                    t_start) -> PhaseResult:
    """The phase from the plan of an earlier solve of the same problem: its error control only."""
    say(f"{spec.name}: the plan of an earlier solve of this phase ({resume.seconds:.1f} s), "
        + ("then the error control" if error_control else "on its mesh"))
    pieces, breaks, x0, x1 = pieces_and_ends(bip, cfg, spec, chain)
    problem = PhaseProblem(pieces, breaks, x0, x1, resume.params, cache=copy.deepcopy(resume.cache),
                           landing=lands_flat(cfg, spec))
    # copies: the plan may serve again (in this process, with one worker)
    out = PlanOutcome(list(resume.stages), True, True, "converged", resume.t.copy(), resume.Y.copy(),
                      resume.params, None, p=None if resume.p is None else np.array(resume.p),
                      inserted=resume.inserted, limited=resume.limited)
    res = finish(bip, cfg, spec, problem, out, say, error_control=error_control, hessian=hessian,
                 seconds_before=resume.seconds + time.perf_counter() - t_start, warm=resume.warm,
                 plan=resume if keep_plan else None)
    res.resumed = True
    return res


def _from_polynomial(bip, cfg, spec, say, chain, error_control, hessian, keep_plan, adapt, t_start) -> PhaseResult:
    """The phase from the polynomial direct stage (:mod:`.warmstart`) and the homotopy plan."""
    solver = cfg.solver
    pieces, breaks, x0, x1 = pieces_and_ends(bip, cfg, spec, chain)
    nq = pieces[0].n
    t, switch = phase_mesh(breaks, solver.nodes)
    say(f"{spec.name}: direct warm start")
    ws = warm_start(bip, pieces, breaks, t, spec.start, spec.end, solver.paper_level, heel_x=spec.heel_x,
                    heel_y=spec.heel_y)
    say(f"{spec.name}: warm start J = {ws.cost:.1f} in {ws.seconds:.1f} s"
        + (f" (largest control-set violation {ws.max_violation:.3g})" if ws.max_violation > 1e-6 else ""))
    x_ws = ws.x
    if spec.kind == "dsp" and solver.closure == "exact":
        x_ws = project_to_closure(pieces, breaks, t, ws.x)
    Y = np.concatenate([x_ws, ws.w], axis=1).T
    ref = CubicSpline(t, x_ws, axis=0)
    tracking = Tracking(ref, np.concatenate([np.full(nq, TRACK_ANGLE_UNIT**-2),
                                             np.full(nq, TRACK_MOMENTUM_UNIT**-2)]))
    todo = homotopy_plan(spec.kind, solver, tracking)
    problem = PhaseProblem(pieces, breaks, x0, x1, todo[0], landing=lands_flat(cfg, spec))
    out = run_plan(problem, todo, t, Y, solver, spec.name, say, adapt)
    warm = (ws.cost, ws.objective, ws.seconds, ws.success, ws.nfev)
    plan = None
    if out.success and out.paper_ok and keep_plan:  # before the error control changes out and the cache
        plan = PlanState(plan_fingerprint(bip, spec, cfg), adapt, out.inserted, out.limited, tuple(out.stages),
                         out.t.copy(), out.Y.copy(), None if out.p is None else np.array(out.p), out.params,
                         copy.deepcopy(problem.cache), warm, time.perf_counter() - t_start)
    if not out.success:
        out.message += binding_note(*out.failed, ws)
    return finish(bip, cfg, spec, problem, out, say, error_control=error_control, hessian=hessian,
                  seconds_before=time.perf_counter() - t_start,
                  last_params=replace(todo[-1], kappa=0.0, tracking=None), warm=warm, plan=plan)
