"""The value's sensitivity to the end states, d^2 J* / d(x0, x1)^2, for the outer
optimization of the transition states.
"""

from __future__ import annotations

import numpy as np

from ...bvp import boundary_sensitivity
from ...pmp import PhaseProblem


def end_state_hessian(problem: PhaseProblem, t, Y, p, scheme) -> np.ndarray:
    """d^2 J* / d(x0, x1)^2 of a solution (t, Y, p) of the phase's collocation equations.

    J*'s gradient with respect to the end states is (-w(t0), w(t1)) (docs/ocp.md, "Optimized transitions");
    its derivatives are the costates' sensitivities to the boundary conditions
    (:func:`bip_opt.bvp.boundary_sensitivity`, the Newton Jacobian at the solution).

    Returns
    -------
    ndarray, shape (2 nx, 2 nx)
        Rows (dJ*/dx0, dJ*/dx1) = (-w(t0), w(t1)), columns (x0, x1), units of J* per
        unit of (q, p) squared.  Symmetric up to the discretization's accuracy (the
        Hessian of the discrete problem's value is symmetric; tests/test_optimize.py).
    """
    nx, ny = problem.nx, problem.ny
    dbc = np.zeros((ny, 2 * nx))
    dbc[:nx, :nx] = -np.eye(nx)
    if problem.terminal_gauge is None:
        dbc[nx:, nx:] = -np.eye(nx)
    else:  # P (y_b - x1) = 0, G w_b = 0
        P, _ = problem.terminal_gauge
        dbc[nx:nx + P.shape[0], nx:] = -P
    dy, _ = boundary_sensitivity(problem, t, Y, () if p is None else p, dbc, scheme)
    dw0, dw1 = dy[:, nx:, 0].T, dy[:, nx:, -1].T  # (nx, 2 nx): rows w, columns (x0, x1)
    return np.vstack([-dw0, dw1])
