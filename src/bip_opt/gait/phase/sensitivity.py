"""The value's sensitivity to the end states and to the pieces' end times, for the outer
optimization of the transition states and of the timing: d^2 J* / d(x0, x1)^2
(:func:`end_state_hessian`), dJ*/d(breaks) from the Hamiltonian (:func:`break_gradient`).
"""

from __future__ import annotations

import numpy as np

from ...bvp import boundary_sensitivity
from ...pmp import PhaseProblem


#: relative step (of the phase's duration) of the central differences of the collocation
#: residual in its pieces' end times (algebraic: one residual evaluation per side)
BREAK_FD_STEP = 1e-6


def end_state_hessian(problem: PhaseProblem, t, Y, p, scheme, breaks: bool = False) -> np.ndarray:
    """d^2 J* / d(x0, x1)^2 of a solution (t, Y, p) of the phase's collocation equations,
    and with ``breaks`` d^2 J* / d(x0, x1, b)^2, b the pieces' end times.

    J*'s gradient with respect to the end states is (-w(t0), w(t1)) (docs/ocp.md, "Optimized
    transitions"), with respect to b :func:`break_gradient`; the derivatives of the first
    are the costates' sensitivities to the boundary conditions and to the mesh's times
    (:func:`bip_opt.bvp.boundary_sensitivity`, the Newton Jacobian at the solution; the
    residual's derivative in a b_j is a central difference of the algebraic collocation
    residual on the mesh whose pieces j and j + 1 are stretched affinely, step
    BREAK_FD_STEP of the duration).  Those of the second follow from the variation of
    the maximized Hamiltonian at a node, dH = xdot^T dw - wdot^T dx (dH/dw = F; dH/dx =
    dL/dx = -wdot, the envelope theorem with the multipliers of the mixed constraints).

    Parameters
    ----------
    t : ndarray, shape (m,)
        The mesh, phase time from 0 (its switch copies included), s.
    Y : ndarray, shape (ny, m)

    Returns
    -------
    ndarray, shape (2 nx, 2 nx) or (2 nx + n_b, 2 nx + n_b)
        Rows (dJ*/dx0, dJ*/dx1[, dJ*/db]) = (-w(t0), w(t1)[, break_gradient]), columns
        (x0, x1[, b]), units of J* per unit of (q, p[, s]) squared.  Symmetric up to the
        discretization's accuracy (the Hessian of the discrete problem's value is
        symmetric; tests/test_optimize.py).
    """
    nx, ny = problem.nx, problem.ny
    dbc = np.zeros((ny, 2 * nx))
    dbc[:nx, :nx] = -np.eye(nx)
    if problem.terminal_gauge is None:
        dbc[nx:, nx:] = -np.eye(nx)
    else:  # P (y_b - x1) = 0, G w_b = 0
        P, _ = problem.terminal_gauge
        dbc[nx:nx + P.shape[0], nx:] = -P
    dR = _break_residual_derivatives(problem, t, Y, p, scheme) if breaks else None
    dy, _ = boundary_sensitivity(problem, t, Y, () if p is None else p, dbc, scheme, dR_dtheta=dR)
    dw0, dw1 = dy[:, nx:, 0].T, dy[:, nx:, -1].T  # (nx, k): rows w, columns (x0, x1[, b])
    rows = [-dw0, dw1]
    if breaks:
        ends = piece_ends(t)
        nodes = np.unique(np.concatenate([ends, ends[:-1] + 1]))
        tt = t[nodes].copy()
        left = np.isin(nodes, ends[:-1])
        tt[left] = np.nextafter(tt[left], -np.inf)  # a piece's last node, one-sided
        F = problem.rhs(tt, Y[:, nodes])[0]  # (ny, len(nodes))
        dH = np.einsum("ik,cik->kc", np.vstack([-F[nx:], F[:nx]]), dy[:, :, nodes])  # (nodes, k)
        at = {int(n): dH[i] for i, n in enumerate(nodes)}
        rows.append(np.array([at[int(e) + 1] - at[int(e)] for e in ends[:-1]] + [-at[int(ends[-1])]]))
    return np.vstack(rows)


def _break_residual_derivatives(problem: PhaseProblem, t, Y, p, scheme) -> np.ndarray:
    """dR/db (n_Z, n_b) of the collocation residual at (Y, p) in each end time b_j of the
    pieces, b_j moved alone (piece j + 1, if any, shorter by as much): central
    differences, step BREAK_FD_STEP of the duration, on meshes stretched piece by piece."""
    from ...bvp import junction_intervals

    t = np.asarray(t, dtype=float)
    b = problem.breaks
    ends = piece_ends(t)
    piece = np.searchsorted(ends, np.arange(t.size))  # piece of each node (a switch's left copy: the left)
    params = np.asarray(() if p is None else p, dtype=float)
    j_params = list(problem.junction_params)
    h = BREAK_FD_STEP * (b[-1] - b[0])
    cols = []
    for j in range(1, b.size):
        sides = []
        for sign in (1.0, -1.0):
            nb = b.copy()
            nb[j] += sign * h
            scale = np.diff(nb) / np.diff(b)
            tn = nb[piece] + (t - b[piece]) * scale[piece]
            tn[0], tn[-1] = nb[0], nb[-1]
            tn[ends[:-1]] = np.nextafter(nb[1:-1], -np.inf)  # the switch copies t_s^-, t_s
            tn[ends[:-1] + 1] = nb[1:-1]
            moved = problem.with_breaks(nb)
            system = scheme(tn, problem.ny, (), junction_intervals(tn, moved.junction_times), j_params)
            sides.append(system.residual(moved, Y, params)[0])
        cols.append((sides[0] - sides[1]) / (2 * h))
    return np.stack(cols, axis=1)


def piece_ends(t) -> np.ndarray:
    """Indices of the last node of each piece of a phase's mesh ``t`` (m,): the left copies
    of its switch nodes (two nodes at one time, or one ulp apart: t_s^- and t_s), then the
    last node."""
    t = np.asarray(t, dtype=float)
    copies = np.diff(t) <= 1e-12 * np.maximum(1.0, np.abs(t[1:]))
    return np.concatenate([np.flatnonzero(copies), [t.size - 1]])


def break_gradient(t, hamiltonian) -> np.ndarray:
    """dJ*/db (m,) of a phase whose pieces end at the times b_1 < ... < b_m (phase time
    from its start; the last is its duration), each b_j moved alone (piece j + 1, if any,
    shorter by as much; the end states fixed).

    With H = w^T F - L the maximized Hamiltonian, an end time's sensitivity is
    dJ*/dt1 = -H(t1) and a start time's dJ*/dt0 = +H(t0) (../shared/notes,
    docs/ocp.md, "Free timing"); a switch b_j (j < m) is the end of piece j and the start
    of piece j + 1, so

        dJ*/db_j = H(b_j^+) - H(b_j^-)  (j < m),      dJ*/db_m = -H(b_m^-).

    The problem is autonomous (no datum of a piece depends on time), so H is constant
    on each piece of an extremal and dJ*/d(duration of piece j) = -H on piece j.  The
    node values are the discrete solution's (its one-sided values at a switch).

    Parameters
    ----------
    t : ndarray, shape (K,)
        The mesh (its switch copies included), s.
    hamiltonian : ndarray, shape (K,)
        H at the nodes (:func:`bip_opt.gait.report.node_outputs`), J/s.

    Returns
    -------
    ndarray, shape (m,)
        J/s.
    """
    H = np.asarray(hamiltonian, dtype=float)
    ends = piece_ends(t)
    out = np.empty(ends.size)
    out[:-1] = H[ends[:-1] + 1] - H[ends[:-1]]
    out[-1] = -H[ends[-1]]
    return out
