"""One place where a solved plan becomes a :class:`PhaseResult`: the error control (or
none), the end-state Hessian, the nodes unstacked per piece."""

from __future__ import annotations

import math
import time

from ...pmp import PhaseProblem
from .accuracy import check_accuracy
from .result import PhaseResult, PlanOutcome, PlanState, unstack
from .sensitivity import end_state_hessian
from .settings import SCHEMES
from .spec import PhaseSpec


def finish(bip, cfg, spec: PhaseSpec, problem: PhaseProblem, out: PlanOutcome, say, *, error_control: bool,
           hessian: bool, seconds_before: float, last_params=None, warm: tuple | None = None,
           plan: PlanState | None = None) -> PhaseResult:
    """The PhaseResult of the plan ``out`` run on ``problem``.

    Parameters
    ----------
    out : PlanOutcome
        The plan's outcome (its stages, the last converged iterate).
    error_control : bool
        Refine and check (:func:`check_accuracy`); without it a converged plan is the
        solution of the discrete equations on its mesh (``accuracy`` None).
    hessian : bool or "breaks"
        Compute d^2 J* / d(x0, x1)^2 of a converged solution (:func:`end_state_hessian`);
        "breaks": d^2 J* / d(x0, x1, b)^2, b the pieces' end times (free timing).
    seconds_before : float
        Seconds (wall) spent before, the plan's; the result's ``seconds`` add this call's.
    last_params : StageParams, optional
        Stand for the stage of a plan that converged none.
    warm : tuple, optional
        (J, objective, seconds, converged, evaluations) of the direct stage; none: nan, nan,
        0, None, 0.
    plan : PlanState, optional
        The converged plan kept for a later solve (``keep_plan``).
    """
    t_start = time.perf_counter()
    solver = cfg.solver
    success, message, acc = out.success, out.message, None
    if success and not out.paper_ok:
        success = False
        message = "the plan ended below the paper's penalty level"
    elif success and not error_control:
        message = "converged on the fixed mesh (no error control)"
    elif success:
        success, message, acc = check_accuracy(bip, problem, out, solver, spec.name, say)
    params = out.params if out.params is not None else last_params
    hess = None
    if hessian and success:
        hess = end_state_hessian(problem.with_params(params), out.t, out.Y, out.p, SCHEMES[solver.scheme],
                                 breaks=hessian == "breaks")
    t_abs, y, idx = unstack(spec, problem.breaks, out.t, out.Y)
    w_cost, w_objective, w_seconds, w_converged, w_evaluations = warm or (math.nan, math.nan, 0.0, None, 0)
    return PhaseResult(spec=spec, success=success, paper_level_converged=out.paper_ok, message=message,
                       stages=out.stages, t=t_abs, y=y, piece_index=idx, pieces=problem.pieces, breaks=problem.breaks,
                       params=params, warm_cost=w_cost, warm_objective=w_objective, warm_seconds=w_seconds,
                       seconds=seconds_before + time.perf_counter() - t_start, accuracy=acc, junction_params=out.p,
                       end_state_hessian=hess, warm_converged=w_converged, warm_evaluations=w_evaluations, plan=plan)
