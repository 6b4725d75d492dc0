"""Constants of the phase solver: the homotopy's tracking levels, Newton's limits, the
collocation schemes, the inserted smaller steps, the closure and defect tolerances.
"""

from __future__ import annotations

from ...bvp import HermiteSimpson, Trapezoid

TRACK_KAPPA_START = 1.0
TRACK_KAPPA_START_EXACT = 1000.0
TRACK_KAPPA_MAX = 1e5
TRACK_KAPPAS_DOWN = (0.3, 0.1, 0.03, 0.01, 1e-3, 0.0)
NEWTON_MAX_ITER = 25
FIRST_STAGE_MAX_ITER = 25
#: Newton's round-off floor (bvp.solve_collocation ``xtol``): a stage or mesh pass whose
#: whole Newton correction is <= 1e-8 of the iterate, with the residual within 10 Newton
#: tolerances, is converged (docs/ocp.md, "Newton's round-off floor").  1e-8 is 1e-5 of the defect tolerance (1e-3) and of the replay's (1e-3 rad):
#: a correction that small changes neither check.  Measured at such stalls of refined
#: double supports: rel 2e-5 against 1e-5 with corrections 1.6e-11, 2.3e-10 and 1.9e-9
#: (the last at a trial point of the transition search, 2026-12-17, which the first
#: value, 1e-9, failed)
NEWTON_XTOL = 1e-8
SCHEMES = {"hermite-simpson": HermiteSimpson, "trapezoid": Trapezoid}
MAX_INSERTED_STAGES = 8
#: with ``fail_fast`` (trial points of the outer optimization): fewer smaller steps
FAIL_FAST_INSERTED_STAGES = 2
#: path steps of the arclength continuation around a turning point in kappa
ARCLENGTH_MAX_STEPS = 200
#: tracking weights: 1 / (0.01 rad)^2 on angles, 1 / (1 N m s)^2 on momenta
TRACK_ANGLE_UNIT = 0.01
TRACK_MOMENTUM_UNIT = 1.0
CLOSURE_TOL_M = 1e-5  # the exact closure is held to 0.01 mm along the whole double support
MIN_DEFECT_TOL = 1e-7
