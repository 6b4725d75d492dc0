"""Open-loop replay of a solved phase: is the gait a trajectory of the dynamics?

The controls of a collocation solution are defined at its collocation points: the
pointwise QP's u* at the nodes (and, for Hermite–Simpson, at the interval midpoints,
where the collocation polynomial is evaluated).  Between them the scheme's own
interpolation applies: linear for the trapezoid, the quadratic through (u_k, u_mid,
u_k+1) for Hermite–Simpson.  The replay integrates xdot = F(x, u(t)) with Pinocchio's
dynamics (independent of the closed forms the solver used) from the phase's start
state through all its pieces (DOP853, rtol = atol = 1e-10, restarted at every node,
where the interpolant has kinks), and reports the largest deviation of the angles
from the solution at the nodes.  The open loop is unstable (single support
especially), so the drift measures the solution's accuracy as seen by a robot that
plays the torques; :func:`segmented_drift` measures that amplification and replays in
segments where it bounds it (docs/ocp.md, "The replay check").
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from ..bvp import HermiteSimpson, interval_index
from ..constraints import Closure
from ..dynamics import HamiltonianDynamics

RTOL = ATOL = 1e-10


def scheme_controls(problem, t, Y, scheme):
    """Per piece: (node times, controls at the nodes, controls at the midpoints or None).

    Parameters
    ----------
    problem : PhaseProblem
        At the solution's stage parameters.
    t : ndarray, shape (m,)
        Phase mesh (junction copies included).
    Y : ndarray, shape (ny, m)
    scheme : class
        The collocation scheme of the solution (bvp.Trapezoid or bvp.HermiteSimpson).
    """
    k_of = problem.piece_of(t)
    F, _ = problem.rhs(t, Y)
    out = []
    for k, piece in enumerate(problem.pieces):
        sel = np.flatnonzero(k_of == k)
        tk, yk = t[sel], Y[:, sel]
        u_nodes = problem.evaluate_piece(k, tk, yk.T).u
        u_mid = None
        if scheme is HermiteSimpson and sel.size > 1:
            h = np.diff(tk)
            tm = tk[:-1] + 0.5 * h
            fk = F[:, sel]
            ym = HermiteSimpson.midpoint_state(yk[:, :-1], yk[:, 1:], fk[:, :-1], fk[:, 1:], h)
            u_mid = problem.evaluate_piece(k, tm, ym.T).u
        out.append((tk, u_nodes, u_mid))
    return out


def _interpolator(tk, u_nodes, u_mid):
    """u(tau): linear between nodes, or the quadratic through (u_k, u_mid, u_k+1)."""

    def u(tau):
        k = int(interval_index(tk, tau))
        s = (tau - tk[k]) / (tk[k + 1] - tk[k])
        if u_mid is None:
            return (1 - s) * u_nodes[k] + s * u_nodes[k + 1]
        return HermiteSimpson.control(s, u_nodes[k], u_mid[k], u_nodes[k + 1])

    return u


def _across(rhs, tk, x, i, j):
    """Integrate ``rhs`` from node i (state ``x``) to node j, one interval at a time.

    The controls' interpolant is smooth within an interval and only continuous at the
    nodes; an integrator run across the nodes meets those kinks inside its steps, and its
    error estimate does not see them (on the default cyclic single support: 5.7e-7 rad
    of drift instead of 3.3e-7, the value at rtol 1e-10 and 1e-12 alike node to node).

    Returns the states at nodes i..j, shape (j - i + 1, len(x)), or the integrator's
    message (str) on failure.
    """
    out = [np.asarray(x, dtype=float)]
    for k in range(i, j):
        sol = solve_ivp(rhs, (tk[k], tk[k + 1]), out[-1], method="DOP853", rtol=RTOL, atol=ATOL)
        if not sol.success:
            return str(sol.message)
        out.append(sol.y[:, -1].copy())
    return np.array(out)


def _piece_dynamics(bip, kind, piece):
    closure = Closure(bip, piece.spec.heel_x, piece.nh, piece.spec.heel_y) if kind == "dsp" else None
    dyn = HamiltonianDynamics(bip, kind, closure)
    return dyn, dyn.create_data()


def forward_drift(bip, problem, t, Y, scheme) -> dict:
    """Replay the phase open loop from its start state; the angles' largest deviation.

    Returns
    -------
    dict
        ``max_angle_deviation_rad`` (or ``failed`` with the integrator's message),
        ``per_piece``, ``integrator``, ``controls``.
    """
    kind = problem.pieces[0].kind
    n = problem.pieces[0].n
    nx = 2 * n
    controls = scheme_controls(problem, t, Y, scheme)
    label = ("quadratic through the nodes and midpoints" if scheme is HermiteSimpson
             else "linear between the nodes")
    out = {"integrator": f"DOP853 rtol={RTOL:g} atol={ATOL:g} from the phase's start state, through its pieces, "
                         "restarted at every node (the controls' kinks)",
           "controls": f"the pointwise QP's u* at the collocation points, {label}"}
    x = Y[:nx, 0].copy()
    k_of = problem.piece_of(t)
    worst, per_piece = 0.0, []
    for k, (piece, (tk, u_nodes, u_mid)) in enumerate(zip(problem.pieces, controls)):
        dyn, data = _piece_dynamics(bip, kind, piece)
        u_of = _interpolator(tk, u_nodes, u_mid)

        def rhs(tau, xx, dyn=dyn, data=data, u_of=u_of):
            return dyn.calc(data, xx, u_of(tau)).copy()

        X = _across(rhs, tk, x, 0, tk.size - 1)
        if isinstance(X, str):
            out["failed"] = X
            return out
        dev = float(np.abs(X[:, :n] - Y[:n, k_of == k].T).max())
        per_piece.append(dev)
        worst = max(worst, dev)
        x = X[-1].copy()
    out["max_angle_deviation_rad"] = worst
    out["per_piece"] = per_piece
    return out


def checked_drift(drift: dict) -> float:
    """The drift the error control checked (rad): the open loop's, or the segments' where
    the open loop's amplification ended the tolerance ladder (``check == "segments"``)."""
    if drift.get("check") == "segments":
        return drift["segmented"].get("max_angle_deviation_rad", np.inf)
    return drift.get("max_angle_deviation_rad", np.inf)  # inf: the integration failed


#: a segment of :func:`segmented_drift` ends where an angle error at its start has grown this much
SEGMENT_GAIN = 10.0
#: the angle perturbation (rad) whose growth measures the open loop's amplification
GAIN_PERTURBATION_RAD = 1e-8


def segmented_drift(bip, problem, t, Y, scheme, gain_limit: float = SEGMENT_GAIN) -> dict:
    """Replay in segments of bounded open-loop amplification, and measure that amplification.

    The open-loop replay of :func:`forward_drift` multiplies the solution's own error by
    the open loop's amplification, which grows exponentially in an unstable single
    support (about 1e6 over a 0.75 s start, docs/ocp.md, "The replay check").  Here the
    replay restarts from the solution's state at the last node before an angle error at
    the segment's start has grown more than ``gain_limit`` times (each angle perturbed
    by ``GAIN_PERTURBATION_RAD`` in a copy of the replay, integrated with it), so a
    segment's drift is at most about ``gain_limit`` times the solution's consistency with
    the dynamics over it.  An interval that alone grows an error more is one segment.
    Each piece starts from the solution's state at its start (a double support's
    foot-flat piece too), and its amplification is measured from there.

    Parameters
    ----------
    bip : BipModel
    problem : PhaseProblem
        At the solution's stage parameters.
    t : ndarray, shape (m,)
    Y : ndarray, shape (ny, m)
    scheme : class
        The collocation scheme of the solution.
    gain_limit : float
        Largest growth of an angle error within a segment.

    Returns
    -------
    dict
        ``max_angle_deviation_rad`` over the segments' nodes, ``segments`` (count),
        ``gain_limit``, ``amplification`` (per piece: the largest growth of an angle error
        from the piece's start to any of its nodes), or ``failed``.
    """
    kind = problem.pieces[0].kind
    n = problem.pieces[0].n
    nx = 2 * n
    eps = GAIN_PERTURBATION_RAD
    controls = scheme_controls(problem, t, Y, scheme)
    k_of = problem.piece_of(t)

    def copies(x0):
        return np.concatenate([x0, (x0[None, :] + eps * np.eye(nx)[:n]).ravel()])

    def gain(z):
        Z = z.reshape(-1, nx)
        return float(np.abs(Z[1:, :n] - Z[0, :n]).max() / eps)

    worst, segments, amplification = 0.0, 0, []
    for k, (piece, (tk, u_nodes, u_mid)) in enumerate(zip(problem.pieces, controls)):
        dyn, data = _piece_dynamics(bip, kind, piece)
        u_of = _interpolator(tk, u_nodes, u_mid)

        def rhs(tau, z, dyn=dyn, data=data, u_of=u_of):
            u = u_of(tau)
            return np.concatenate([dyn.calc(data, zz, u).copy() for zz in z.reshape(-1, nx)])

        Yk = Y[:nx, k_of == k]
        Z = _across(rhs, tk, copies(Yk[:, 0]), 0, tk.size - 1)
        if isinstance(Z, str):
            return {"failed": Z}
        amplification.append(max(gain(z) for z in Z))
        i = 0
        while i < tk.size - 1:
            z, j = copies(Yk[:, i]), i
            while j < tk.size - 1:
                step = _across(rhs, tk, z, j, j + 1)
                if isinstance(step, str):
                    return {"failed": step}
                if gain(step[-1]) > gain_limit and j > i:
                    break  # the segment ends at node j; the next restarts there
                j, z = j + 1, step[-1]
                worst = max(worst, float(np.abs(z[:n] - Yk[:n, j]).max()))
            segments += 1
            i = j
    return {"max_angle_deviation_rad": worst, "segments": segments, "gain_limit": gain_limit,
            "amplification": amplification}


def replay_samples(bip, arrays: dict, t, tau, contact_front) -> dict:
    """Replay a phase file with torques (and front-foot forces) linear between samples.

    What a user of ``bip-opt export`` does: the phase is integrated open loop from its
    start state with Pinocchio's dynamics (DOP853, rtol = atol = 1e-10), the torques
    ``tau`` and, in double support, the front foot's (T, N_A, N_B) interpolated
    linearly between the sample times ``t`` (held at the ends), the front foot held by
    its closure (heel on the ground during the heel rocker, the sole flat after
    ``switch_time``).

    Parameters
    ----------
    bip : BipModel
    arrays : dict
        A phase file's arrays (:mod:`bip_opt.io`).
    t : ndarray, shape (m,)
        Sample times within the phase (s).
    tau : ndarray, shape (m, 6)
        N m.
    contact_front : ndarray, shape (m, 3)
        N (ignored in single support).

    Returns
    -------
    dict
        ``max_angle_deviation_rad`` from the phase's nodes, or ``failed``.
    """
    from ..constraints import lambda_from_contact_forces

    kind = str(arrays["kind"])
    tn = np.asarray(arrays["t"], dtype=float)
    q_nodes = np.asarray(arrays["q"], dtype=float)
    n = q_nodes.shape[1]
    x = np.concatenate([q_nodes[0], np.asarray(arrays["p"], dtype=float)[0]])
    t = np.asarray(t, dtype=float)
    lam = lambda_from_contact_forces(np.asarray(contact_front, dtype=float), bip.foot.sole_length)
    if kind == "dsp":
        ts = float(arrays["switch_time"])
        heel_x, heel_y = bip.frame_positions(np.asarray(arrays["theta"])[0], ("A6",))["A6"]
        pieces = [(tn[0], ts, Closure(bip, heel_x, 2, heel_y)), (ts, tn[-1], Closure(bip, heel_x, 3, heel_y))]
    else:
        pieces = [(tn[0], tn[-1], None)]
    worst = 0.0
    for a, b, closure in pieces:
        dyn = HamiltonianDynamics(bip, kind, closure)
        data = dyn.create_data()
        nh = closure.nh if closure is not None else 0

        def rhs(tau_, xx, dyn=dyn, data=data, nh=nh):
            u = np.array([np.interp(tau_, t, tau[:, i]) for i in range(6)])
            if nh:
                u = np.concatenate([u, [np.interp(tau_, t, lam[:, i]) for i in range(nh)]])
            return dyn.calc(data, xx, u).copy()

        sel = (tn >= a) & (tn <= b)
        sol = solve_ivp(rhs, (a, b), x, method="DOP853", t_eval=np.unique(tn[sel]), rtol=RTOL, atol=ATOL)
        if not sol.success:
            return {"failed": str(sol.message)}
        ref = np.array([q_nodes[np.flatnonzero(tn == s)[0]] for s in sol.t])
        worst = max(worst, float(np.abs(sol.y[:n].T - ref).max()))
        x = sol.y[:, -1].copy()
    return {"max_angle_deviation_rad": worst}
