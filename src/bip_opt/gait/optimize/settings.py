"""The optimization's constants: the free values of each table, steps of the central
differences, the decrease test and the stopping test's margins."""

from __future__ import annotations

import dataclasses

from ..config import BOUND_TABLES, TABLES
from ..config import TIMING_KEYS as _TIMING_KEYS

#: the free values of each transition table: the keys of its ``<table>_bounds`` table
FREE_KEYS = {table: tuple(f.name for f in dataclasses.fields(TABLES[bounds])) for bounds, table in BOUND_TABLES.items()}
#: the free values that are durations (docs/ocp.md, "Free timing"): they move the phases'
#: pieces' end times, whose gradient is the Hamiltonian's (-H(t1) at an end); defined with
#: the tables they belong to (bip_opt.gait.config), whose load checks their ranges
TIMING_KEYS = _TIMING_KEYS
#: the shortest foot-flat part of a double support the search may reach where its duration
#: or the heel rocker epsilon is free (:func:`~bip_opt.gait.optimize.problem.timing_margins`):
#: the foot-flat part is a piece of the mesh (solver.nodes nodes); 5 ms is 3 % of the
#: default double support, a choice (docs/ocp.md, "Free timing")
MIN_FOOT_FLAT_S = 0.005
#: relative step of the central differences of the end states (fraction of each range)
STATE_FD_STEP = 1e-6
#: Armijo's sufficient-decrease factor
ARMIJO = 1e-4
#: allowance (relative to J*) in the decrease test: two error-controlled solves end on
#: different refined meshes; a choice, below the 3.5e-4 spread of J over initial meshes
#: of the mesh study (docs/results.md)
NOISE = 1e-5
#: smallest step bound (fraction of the ranges) before the search stops
MIN_STEP = 1e-4
#: relative step (fraction of each range) of the central differences of the end states'
#: Jacobians that give the posture maps' curvature in the Hessian
CURVATURE_FD_STEP = 1e-4
#: scaled posture margin (:func:`bip_opt.gait.transitions.posture_margins`) at or below
#: which a posture condition is taken as active in the stopping test: the steps end on a
#: condition they follow to round-off (after :func:`onto_conditions`), and a condition
#: held this close can lower J* by at most its multiplier times 1e-6 (0.8 micrometre of a
#: leg's reach, 2.5e-4 N m of a 250 N m bound, 1e-3 N of a sole's force)
ACTIVE_MARGIN = 1e-6
#: the most negative posture margin at a point the search may call converged (a point
#: within the reach reserve, left by a step's linearization error, is restored first)
FEASIBILITY_TOL = 1e-9
