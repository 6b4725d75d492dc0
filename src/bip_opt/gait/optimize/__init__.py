"""Optimized transition states: the end states of the phases become outputs of the
optimization (Sections 7.4 and 8 of the paper; docs/ocp.md, "Optimized transitions").

The speed and the step length stay fixed; the values of the transition tables (hip
position and velocity, trunk angle and rate, rear-foot lift and rate at toe-off,
front-foot angle at heel-touch, standing postures) and the durations (the double-support
fraction k and the heel rocker of ``gait``, the start's and the stop's, the decelerating
double support's: docs/ocp.md, "Free timing") that have a range ``[low, high]`` with
low < high in the ``<table>_bounds`` tables are free.
Each phase stays the two-point problem it is in the fixed-transition solves (end states
built by :mod:`bip_opt.gait.transitions`, the swap map of eqs (21)-(22) closing the
cycle), so impactless heel-touch, closure and the static checks hold as they do there.

The total criterion J*(pi) = sum of the phases' optimal augmented criteria is minimized
over the free values pi by an outer trust-region Newton method with bounds.  Its
gradient comes from the costates (dJ*/dx1 = w(t1), dJ*/dx0 = -w(t0): the value function's sensitivity to the end states, docs/ocp.md):

    dJ*/dpi = sum over phases of  w(t1)^T dx1/dpi - w(t0)^T dx0/dpi  [+ dJ*/db db/dpi],

where x0(pi), x1(pi) are the phase's end states (q, p) and their derivatives are central
differences of the posture equations (algebraic, solved to 1e-13; no BVP is
differentiated numerically); b are the pieces' end times of a phase, whose gradient
dJ*/db is the Hamiltonian's (:func:`bip_opt.gait.phase.break_gradient`).  Each trial point is solved from the direct stage with
the error control (:func:`bip_opt.gait.sequence.solve_phases`): Newton from the last
accepted solution fails at the penalties' switches (docs/design.md).  Its Hessian comes from the costates'
sensitivities to the end states (:meth:`TransitionProblem.hessian`): the Newton
Jacobian of each converged phase, factorized once more.

The posture conditions (legs' reach, holding torques, static balance:
:func:`bip_opt.gait.transitions.posture_margins`) are constraints c(pi) >= 0 of the
search: linearized in each step, trial points moved back onto them
(:func:`onto_conditions`), their curvature in the model's Lagrangian, and the stopping
test the first-order (KKT) one, the gradient projected on the feasible cone
(:func:`stationarity`; docs/ocp.md, "Posture conditions in the steps").

The parts: :mod:`.settings` (constants), :mod:`.values` (the free values and their bounds),
:mod:`.problem` (J* and its derivatives), :mod:`.steps` (the step and the KKT criterion),
:mod:`.search` (the trust-region search), :mod:`.checks` (the checks at the optimum),
:mod:`.run` (the step's and the walk's optimizations).
"""

from __future__ import annotations

from .checks import check_spares, optimality_checks
from .problem import Evaluation, TransitionProblem, solve_options, timing_margins
from .run import (CYCLIC_SECTIONS, END_PHASES, END_SECTIONS, decel_toe_off_from_cyclic, optimized_step,
                  optimized_walk, optimized_toml)
from .search import OptimizationResult, minimize, optimize_transitions, presolve_and_search
from .settings import (ACTIVE_MARGIN, ARMIJO, CURVATURE_FD_STEP, FEASIBILITY_TOL, FREE_KEYS, MIN_FOOT_FLAT_S, MIN_STEP, NOISE,
                       STATE_FD_STEP, TIMING_KEYS)
from .steps import box_step, criterion, linearized_rows, onto_conditions, projected_gradient, qp_step, stationarity
from .values import (FreeParameter, bounds_arrays, current_values, free_parameters, on_bounds, scaled_values,
                     start_config, with_values)

__all__ = [
    "ACTIVE_MARGIN", "ARMIJO", "CURVATURE_FD_STEP", "CYCLIC_SECTIONS", "END_PHASES", "END_SECTIONS", "Evaluation",
    "FEASIBILITY_TOL", "FREE_KEYS", "FreeParameter", "MIN_FOOT_FLAT_S", "MIN_STEP", "NOISE", "OptimizationResult", "STATE_FD_STEP", "TIMING_KEYS",
    "TransitionProblem", "bounds_arrays", "box_step", "check_spares", "criterion", "current_values",
    "decel_toe_off_from_cyclic", "free_parameters", "linearized_rows", "minimize", "on_bounds", "onto_conditions",
    "optimality_checks", "optimize_transitions", "optimized_step", "optimized_toml", "optimized_walk",
    "presolve_and_search", "projected_gradient", "qp_step", "scaled_values", "solve_options", "start_config", "stationarity", "timing_margins",
    "with_values",
]
