"""Solving one phase: direct warm start, then the indirect BVP by homotopy.

The direct stage (:mod:`.warmstart`) solves the penalized problem at the
paper's level over polynomial motions, on the mesh the indirect stage uses, and
gives states and estimated costates.  The homotopy plan (docs/ocp.md) is then a list
of immutable stages (:class:`bip_opt.pmp.StageParams`), each a sparse-Newton solve of
the maximum-principle BVP warm-started from the previous stage on the same mesh:

1. ``track``: the penalized problem (r_S = r_h = the paper's level) with a tracking
   term 1/2 kappa |x - x_ws(t)|^2_W that holds the extremal near the direct solution,
   kappa = 1;
2. ``untrack``: kappa lowered to 0, leaving the true penalized problem;
3. ``closure`` (double support): the closure factor r_h alone raised through the
   configured levels.

The continuation adapts its step: when a stage fails, a stage between it and the
last converged one is inserted (from the warm start: ten times more tracking), up to
MAX_INSERTED_STAGES times.  A stage that still fails stops the plan; the phase is
then reported as not converged, with the last converged stage kept for inspection.

The parts, one concept each:

* :mod:`.spec` -- what a phase is: :class:`PhaseSpec`, its pieces and end states;
* :mod:`.result` -- what a solve returns: :class:`PhaseResult`, :class:`Stage`, the kept
  plan :class:`PlanState`;
* :mod:`.solve` -- the entry point :func:`solve_phase` and the choice of the start;
* :mod:`.starts` -- the starts from another gait's solution and from the direct NLP;
* :mod:`.warmstart` -- the polynomial direct stage;
* :mod:`.plan` -- the homotopy plan and its continuation;
* :mod:`.accuracy` -- the error control: what "converged" means;
* :mod:`.finish` -- the one place where a solved plan becomes a :class:`PhaseResult`;
* :mod:`.sensitivity` -- d^2 J* / d(x0, x1)^2 for the outer optimization;
* :mod:`.settings` -- the solver's constants.
"""

from .accuracy import between_closure, check_accuracy, max_closure, project_to_closure
from .plan import homotopy_plan, intermediate_stage
from .result import PhaseResult, PlanState, Stage, plan_fingerprint
from .sensitivity import break_gradient, end_state_hessian, piece_ends
from .settings import (CLOSURE_TOL_M, FAIL_FAST_INSERTED_STAGES, MAX_INSERTED_STAGES, NEWTON_MAX_ITER, NEWTON_XTOL,
                       SCHEMES)
from .solve import solve_phase
from .spec import PhaseSpec, lands_flat, make_pieces, phase_dynamics, piece_end_times, piece_spec, pieces_and_ends
from .starts import direct_solution, mark_infeasible, neighbour_guess, resolve_phase, solve_from_nlp

__all__ = [
    "CLOSURE_TOL_M", "FAIL_FAST_INSERTED_STAGES", "MAX_INSERTED_STAGES", "NEWTON_MAX_ITER", "NEWTON_XTOL", "SCHEMES",
    "PhaseResult", "PhaseSpec", "PlanState", "Stage", "between_closure", "check_accuracy", "direct_solution",
    "break_gradient", "end_state_hessian", "homotopy_plan", "intermediate_stage", "lands_flat", "make_pieces",
    "mark_infeasible", "piece_end_times", "piece_ends",
    "max_closure", "neighbour_guess", "phase_dynamics", "piece_spec", "pieces_and_ends", "plan_fingerprint",
    "project_to_closure", "resolve_phase", "solve_from_nlp", "solve_phase",
]
