"""The direct stage as a real NLP: Hermite-Simpson direct collocation solved by IPOPT.

Issue 24's first parts.  The optimal control problem is the one
the indirect stage solves (:mod:`bip_opt.pmp`), written once more in CasADi from the
same numbers (the planar closed forms of :class:`bip_opt.planar.PlanarChain` and the
control set and penalties of a :class:`bip_opt.pmp.Piece`):

* criterion  J = int 1/2 tau^T D tau + r_S psi_S dt,  psi_S the joint-range and
  clearance penalties in their units, r_S = ``solver.paper_level`` (eqs 36-39);
* dynamics in Lagrange form  M(q) a - N(q) (v o v) + dV/dq = B tau  (the
  accelerations a are variables, so no mass matrix is inverted symbolically);
* the torque box |tau_i| <= ``limits.torque_Nm`` as variable bounds, the stance
  foot's reactions N_A1, N_B1 >= N_min and |T_AB1| <= f (N_A1 + N_B1) as hard
  inequalities, at every node and midpoint;
* both end states fixed (the transition states; with a closure, the end along its
  tangent space: :func:`solve_nlp`).

Transcription: Hermite-Simpson in separated form on a uniform mesh of ``intervals``
intervals, states (q, v), torques and accelerations at nodes and midpoints.  CasADi
gives IPOPT the exact sparse Jacobian and Hessian of the Lagrangian.

The multipliers of the collocation equations estimate the costates of the Lagrange
form, which :func:`costates_from_multipliers` maps to the Hamiltonian form (q, p) of
the indirect stage (the covector mapping, Hager 2000; von Stryk and Bulirsch 1992).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import ArgumentError, BipOptError
from ..terrain import sole_line_gap_casadi


@dataclass(frozen=True)
class NLPResult:
    """Outcome of :func:`solve_nlp`.

    Attributes
    ----------
    success : bool
        IPOPT reported a (locally) optimal solution.
    status : str
        IPOPT's return status (``Solve_Succeeded``, ``Infeasible_Problem_Detected``, ...).
    iterations : int
    seconds : float
    cost : float
        J at the solution (Simpson quadrature of the running cost).
    t : ndarray, shape (K,)
        The points (nodes and midpoints) of every piece in turn, a switch twice (s,
        phase time).
    q, v, a : ndarray, shape (K, n)
        Angles (rad), rates (rad/s), accelerations (rad/s^2).
    tau : ndarray, shape (K, 6)
        Torques (N m).
    piece_index : ndarray of int, shape (K,)
    reactions, lam : list of ndarray, one per piece
        The rear (stance) foot's reactions (N), the front foot's forces (lambda, N, N,
        N m; empty in single support), at the piece's points.
    defect_multipliers : list of ndarray, one per piece, shape (N_k, 2, 2 n)
        IPOPT's multipliers of each interval's two collocation equations (midpoint
        interpolation, Simpson quadrature), states ordered (q, v).
    max_constraint_violation : float
    violated : list of dict
        Unsuccessful: the constraints left violated, worst first (:func:`_violations`).
    """

    success: bool
    status: str
    iterations: int
    seconds: float
    cost: float
    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    tau: np.ndarray
    reactions: list
    defect_multipliers: list
    max_constraint_violation: float
    lam: list
    piece_index: np.ndarray
    violated: list = ()
    #: IPOPT's multipliers of the bounds and the constraints at the solution, which warm-start
    #: a neighbour's NLP of the same size (:func:`solve_nlp`'s ``guess``); None when not kept
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None


#: the arrays of an NLPResult that start a neighbour's NLP (:func:`guess_from`), with its
#: front-foot forces and multipliers (:func:`motion_arrays`)
MOTION_ARRAYS = ("t", "q", "v", "a", "tau", "piece_index")


def motion_arrays(res: NLPResult) -> dict:
    """The arrays of ``res`` that a neighbour's start needs (a file's), by name; the
    front foot's forces of piece k as ``lam<k>`` (no columns in single support), IPOPT's
    multipliers ``lam_x``, ``lam_g``."""
    out = {k: getattr(res, k) for k in MOTION_ARRAYS}
    out.update({f"lam{k}": lam for k, lam in enumerate(res.lam)})
    if res.lam_x is not None:
        out.update(lam_x=res.lam_x, lam_g=res.lam_g)
    return out


def motion_from_arrays(z: dict) -> NLPResult:
    """An NLPResult (the motion and IPOPT's multipliers; cost nan) from :func:`motion_arrays`."""
    idx = np.asarray(z["piece_index"])
    duals = {k: np.asarray(z[k]) for k in ("lam_x", "lam_g") if k in z}
    return NLPResult(True, "from a file", 0, 0.0, float("nan"), np.asarray(z["t"]), np.asarray(z["q"]),
                     np.asarray(z["v"]), np.asarray(z["a"]), np.asarray(z["tau"]), [], [], 0.0,
                     [np.asarray(z[f"lam{k}"]) for k in range(int(idx.max()) + 1)], idx, **duals)


def _casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - casadi is a dependency
        raise BipOptError("the direct NLP needs casadi (pip install casadi)") from exc
    return casadi


class PieceExpressions:
    """CasADi expressions of a piece's dynamics, reactions, contact rows, closure and
    penalties, from the same coefficients as the numpy kernels of
    :class:`bip_opt.pmp.Piece` (checked against them in the tests).

    Parameters
    ----------
    piece : bip_opt.pmp.Piece
        A single-support piece, or a double-support piece with the exact closure (the
        heel rocker, nh = 2, or the foot flat, nh = 3).
    r_S : float
        The penalty factor of the joint ranges and the clearance.

    Attributes
    ----------
    dynamics : casadi.Function (q, v, a, u) -> (n,)
        M a - N (v o v) + dV/dq - B tau - Phi^T lambda, u = (tau, lambda).
    reactions : casadi.Function (q, v, a, u) -> (nr,)
        The rear (stance) foot's reactions: (T_AB1, N_A1, N_B1) in single support,
        (T_B1, N_B1) in double support.
    rows : casadi.Function (q, v, a, u) -> (nE + n_front,)
        The contact rows E r and the front foot's rows A_c u, within :attr:`rows_lo`,
        :attr:`rows_hi`.
    closure : casadi.Function (q) -> (nh,) or None
        C(q) of the front foot (m, m[, rad]).
    running_cost : casadi.Function (q, v, a, u) -> ()
        1/2 u^T D u + r_S / 2 |psi_S|^2.
    """

    def __init__(self, piece, r_S: float):
        if piece.kind == "dsp" and not piece.exact_closure:
            raise BipOptError("the direct NLP holds the double support's closure exactly: solver.closure must be "
                              '"exact"')
        ca = _casadi()
        self.piece = piece
        ch = piece.chain
        n, nu, nh = piece.n, piece.nu, piece.nh
        self.n, self.nu, self.nh = n, nu, nh
        q = ca.SX.sym("q", n)
        v = ca.SX.sym("v", n)
        a = ca.SX.sym("a", n)
        u = ca.SX.sym("u", nu)
        theta = [ca.SX(float(x)) for x in piece.theta_fixed]
        for j, i in enumerate(piece.idx):
            theta[i] = q[j]
        c = [ca.cos(x) for x in theta]
        s = [ca.sin(x) for x in theta]
        I = list(piece.idx)
        A, B = ch.A, ch.B
        Cm = [[c[k] * c[l] + s[k] * s[l] for l in range(7)] for k in range(7)]
        Sm = [[s[k] * c[l] - c[k] * s[l] for l in range(7)] for k in range(7)]
        M7 = [[A[k, l] * Cm[k][l] + B[k, l] * Sm[k][l] for l in range(7)] for k in range(7)]
        N7 = [[B[k, l] * Cm[k][l] - A[k, l] * Sm[k][l] for l in range(7)] for k in range(7)]
        M = ca.vertcat(*[ca.horzcat(*[M7[k][l] for l in I]) for k in I])
        N = ca.vertcat(*[ca.horzcat(*[N7[k][l] for l in I]) for k in I])
        m = ch.mass
        Rc = [(c[k] * ch.com[k, 0] - s[k] * ch.com[k, 1], s[k] * ch.com[k, 0] + c[k] * ch.com[k, 1]) for k in range(7)]
        wx, wy = ch.weight  # -m g: (0, m g) on level ground

        def dV(k):  # dV/dtheta_k = wy (R_k com_k)_X - wx (R_k com_k)_Y; no g_X term on level ground
            return wy * Rc[k][0] if wx == 0.0 else wy * Rc[k][0] - wx * Rc[k][1]

        V_q = ca.vertcat(*[dV(k) for k in I])
        v2 = v * v
        Q = ca.mtimes(M, a) - ca.mtimes(N, v2) + V_q
        force = ca.mtimes(ca.DM(piece.B_act), u[:6])
        if nh:
            C = self._closure(ca, piece, ch, c, s, q)
            Phi = ca.jacobian(C, q)
            Cdot = ca.mtimes(Phi, v)
            self.closure = ca.Function("closure", [q], [C])
            self.closure_acceleration = ca.Function("closure_acceleration", [q, v, a],
                                                    [ca.mtimes(Phi, a) + ca.mtimes(ca.jacobian(Cdot, q), v)])
            force = force + ca.mtimes(Phi.T, u[6:])
        else:
            self.closure = self.closure_acceleration = None
        self.dynamics = ca.Function("dynamics", [q, v, a, u], [Q - force])
        # the ground's force on the robot: F = m (a_G - g) (Piece.reaction_terms)
        Fx = -m * sum(Rc[k][0] * v2[j] for j, k in enumerate(I)) + m * sum(-Rc[k][1] * a[j] for j, k in enumerate(I))
        if wx != 0.0:
            Fx = Fx + wx
        Fy = (-m * sum(Rc[k][1] * v2[j] for j, k in enumerate(I)) + wy
              + m * sum(Rc[k][0] * a[j] for j, k in enumerate(I)))
        if piece.kind == "ssp":  # the moment about B1 shared by the sole's ends
            m_row = [sum(M7[i][l] for i in range(7)) for l in I]
            n_row = [sum(N7[i][l] for i in range(7)) for l in I]
            Mz = sum(m_row[j] * a[j] - n_row[j] * v2[j] for j in range(n)) + sum(dV(k) for k in range(7))
            r = ca.vertcat(Fx, -Mz / piece.ell, Fy + Mz / piece.ell)
        else:  # the rear foot on its tip: the whole force less the front foot's (lambda_1, lambda_2)
            r = ca.vertcat(Fx - u[6], Fy - u[7])
        self.reactions = ca.Function("reactions", [q, v, a, u], [r])
        # every row in N: the flat foot's tip row bounds lambda_3 = ell N_B6 (N m), so it is divided by ell
        A_c = np.array(piece.A_c, dtype=float).reshape(-1, nu)
        scale = np.ones(A_c.shape[0])
        if nh == 3:
            tip = [i for i in range(A_c.shape[0]) if np.flatnonzero(A_c[i]).tolist() == [8]]
            scale[tip] = 1.0 / piece.ell
        rows = ca.mtimes(ca.DM(piece.E), r)
        lo, hi = [piece.E_lo], [piece.E_hi]
        if A_c.size:
            rows = ca.vertcat(rows, ca.mtimes(ca.DM(A_c * scale[:, None]), u))
            lo.append(piece.lo_c * scale)
            hi.append(piece.hi_c * scale)
        self.rows = ca.Function("rows", [q, v, a, u], [rows])
        self.rows_lo, self.rows_hi = np.concatenate(lo), np.concatenate(hi)
        # penalties psi_S (Piece.penalty_terms), r_S / 2 |violation / unit|^2
        sp = piece.spec
        pen = 0
        phi = ca.mtimes(ca.DM(piece.J_joint), q) + ca.DM(piece.J_joint_const)
        for i in range(phi.shape[0]):
            for viol in (float(piece.joint_lo[i]) - phi[i], phi[i] - float(piece.joint_hi[i])):
                pen += ca.fmax(viol, 0) ** 2 / sp.joint_unit ** 2
        for name in piece.points:
            X, Y = self._point(ch, name, c, s)
            worst = None
            for zone in piece.curves:  # each violation in its zone's unit, the largest taken
                gap = (zone.profile_casadi(ca, X) - Y) / zone.unit_or(sp.clearance_unit)
                worst = gap if worst is None else ca.fmax(worst, gap)
            if worst is not None:
                pen += ca.fmax(worst, 0) ** 2
        if piece.corners:  # obstacles' top corners under the sole line (bip_opt.terrain)
            heel, tip = self._point(ch, "A6", c, s), self._point(ch, "B6", c, s)
            for corner, unit in piece.corners:
                pen += ca.fmax(sole_line_gap_casadi(ca, corner, heel, tip), 0) ** 2 / unit ** 2
        L = 0.5 * ca.sum1(ca.DM(piece.D) * u * u) + 0.5 * r_S * pen
        self.running_cost = ca.Function("L", [q, v, a, u], [L])

    @staticmethod
    def _point(ch, name, c, s):
        P0, D = ch.points[name]
        return (P0[0] + sum(c[k] * D[k, 0] - s[k] * D[k, 1] for k in range(7)),
                P0[1] + sum(s[k] * D[k, 0] + c[k] * D[k, 1] for k in range(7)))

    def _closure(self, ca, piece, ch, c, s, q):
        """C(q) of Piece.closure: the front heel A6 at (heel_x, heel_y) [, theta_6 flat]."""
        X, Y = self._point(ch, "A6", c, s)
        C = [X - piece.spec.heel_x, Y - piece.spec.heel_y]
        if piece.nh == 3:
            C.append(q[5] - piece.theta6_flat)
        return ca.vertcat(*C)


def _initial_guess(t, q0, v0, q1, v1, T):
    """Cubic Hermite motion between the end states (positions and rates match)."""
    s = (t / T)[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    q = h00 * q0 + h10 * T * v0 + h01 * q1 + h11 * T * v1
    d00, d10, d01, d11 = 6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s
    v = (d00 * q0 + d01 * q1) / T + d10 * v0 + d11 * v1
    e00, e10, e01, e11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
    a = (e00 * q0 + e01 * q1) / T**2 + (e10 * v0 + e11 * v1) / T
    return q, v, a


#: IPOPT's options when a neighbour's solution and multipliers start it: the barrier
#: parameter starts small and decreases monotonically (the default adaptive rule, or a
#: monotone one from mu = 0.1, first pushes the start away from its active bounds; measured
#: in docs/ocp.md), the start and its multipliers pushed off the bounds by 1e-6 only
WARM_OPTIONS = {"ipopt.warm_start_init_point": "yes", "ipopt.mu_strategy": "monotone", "ipopt.mu_init": 1e-6,
                "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
                "ipopt.warm_start_slack_bound_push": 1e-6}


#: IPOPT's iteration cap from a neighbour's solution: the warm starts that converged on the 5 x 5
#: map took 9-232 iterations (docs/ocp.md); one that has not converged by then is not near
#: the solution, and the phase goes on from scratch (or to the feasibility verdict)
WARM_MAX_ITER = 250


def hermite_simpson(X, F, h: float):
    """The collocation rows of separated Hermite-Simpson on a uniform mesh.

    Parameters
    ----------
    X, F : casadi.MX, shape (nx, 2 N + 1)
        States and their rates at the nodes (even columns) and midpoints (odd).
    h : float
        The interval (s).

    Returns
    -------
    casadi.MX, shape (2 nx N,)
        Per interval: nx interpolation rows x_m - (x_k + x_k+1)/2 - h/8 (f_k - f_k+1),
        then nx quadrature rows x_k+1 - x_k - h/6 (f_k + 4 f_m + f_k+1).  At a solution,
        IPOPT's multipliers of the quadrature rows estimate the maximum principle's
        costate at the interval's midpoint (H = w^T f - L maximized), the covector
        mapping :func:`costates_from_multipliers` uses (tested on an LQ problem with an
        analytic costate, tests/test_nlp.py).
    """
    K = X.shape[1]
    k0, km, k1 = np.arange(0, K - 1, 2), np.arange(1, K, 2), np.arange(2, K, 2)
    interp = X[:, km] - 0.5 * (X[:, k0] + X[:, k1]) - h / 8.0 * (F[:, k0] - F[:, k1])
    simpson = X[:, k1] - X[:, k0] - h / 6.0 * (F[:, k0] + 4.0 * F[:, km] + F[:, k1])
    return _casadi().vec(_casadi().vertcat(interp, simpson))


def simpson_weights(K: int) -> np.ndarray:
    """Composite Simpson weights over the K = 2 N + 1 nodes and midpoints, times 6/h."""
    w = np.ones(K)
    w[1::2] = 4.0
    w[2:-1:2] = 2.0
    return w


def guess_from(res: NLPResult, k: int, t) -> tuple:
    """(q, v, a, u) of piece ``k`` of the solution ``res`` at the times ``t`` of this
    problem's piece ``k``: mapped in normalized time, linearly between ``res``'s points,
    the rates and accelerations scaled to the new duration (the same motion, faster or
    slower); u = (tau, lambda)."""
    sel = np.flatnonzero(res.piece_index == k)
    t_old = res.t[sel]
    r = (t_old[-1] - t_old[0]) / (t[-1] - t[0])
    s_old = (t_old - t_old[0]) / (t_old[-1] - t_old[0])
    s_new = (t - t[0]) / (t[-1] - t[0])
    u_old = np.concatenate([res.tau[sel], res.lam[k]], axis=1)
    q, v, a, u = (interp_columns(s_new, s_old, x) for x in (res.q[sel], res.v[sel], res.a[sel], u_old))
    return q, r * v, r**2 * a, u


def interp_columns(t, times, values) -> np.ndarray:
    """Each column of ``values`` (len(times), m), interpolated linearly at ``t``: shape (len(t), m)."""
    return np.stack([np.interp(t, times, values[:, j]) for j in range(values.shape[1])], axis=1)


def piece_intervals(breaks, intervals) -> list[int]:
    """Intervals of each piece: ``intervals`` (int) shared in proportion to the pieces'
    durations, at least 4 each; or ``intervals`` given per piece (a sequence, kept).

    The shares are rounded, so they jump where a duration crosses a rounding edge (the
    free-timing cycle's double support: 18 + 4 intervals at k = 0.12, 17 + 4 at k =
    0.12028), and the discrete J* with them: a difference of J* in a duration must keep
    the counts of its base point (:meth:`bip_opt.gait.optimize.TransitionProblem.evaluate_many`,
    ``mesh_at``)."""
    d = np.diff(np.asarray(breaks, dtype=float))
    if not np.isscalar(intervals):
        if len(intervals) != d.size:
            raise ArgumentError(f"{len(intervals)} interval counts for {d.size} pieces")
        return [int(n) for n in intervals]
    return [max(4, int(round(intervals * dk / d.sum()))) for dk in d]


def solve_nlp(pieces, breaks, x0: tuple, x1: tuple, r_S: float, intervals: int = 20, landing: bool = True,
              tol: float = 1e-8, max_iter: int = 500, print_level: int = 0, elastic: bool = False,
              guess: NLPResult | None = None) -> NLPResult:
    """Solve a phase's optimal control problem by direct collocation and IPOPT.

    Parameters
    ----------
    pieces : list of bip_opt.pmp.Piece
        The single support, or the double support's heel rocker and foot-flat pieces
        (exact closure).
    breaks : sequence of float
        The pieces' boundaries (s, phase time from 0).
    x0, x1 : (q, v) pairs of ndarray, shape (n,)
        The end states: angles (rad) and rates (rad/s).
    r_S : float
        Penalty factor of the joint ranges and the clearance.
    intervals : int or sequence of int
        Mesh intervals of the phase, shared by the pieces, or given per piece
        (:func:`piece_intervals`).
    landing : bool
        Double support: the front foot lands flat and at rest at the switch
        (theta_6 flat and its rate 0 there, as the indirect stage's junction).
    elastic : bool
        Solve instead the feasibility problem: the contact rows and the torque box given
        slacks s >= 0 (N; N m for the torque box), minimize their integral over the phase
        (Simpson: N s), every equation held.  A positive
        minimum is a local certificate that the rows and the box cannot all be met
        between these end states; ``violated`` names those left short, by how much and
        when (:func:`infeasibility`).
    guess : NLPResult, optional
        A solution of a phase of the same kind (another gait's, :func:`guess_from`):
        IPOPT starts from its motion, torques and forces instead of the cubic guess
        (continuation in the gait).

    Returns
    -------
    NLPResult
        On the points of every piece in turn (a switch point twice: the end of one piece
        and the start of the next); ``piece_index`` says whose.

    Notes
    -----
    The closure is held as the indirect stage holds it (docs/ocp.md): d2C/dt2 = 0 at
    every point, C = dC/dt = 0 from the start state, so that the front-foot forces
    lambda are determined at each point by the motion (index one).  At the end only the
    state's components along the closure's tangent space are fixed: the 2 nh others
    follow, to the scheme's accuracy, and fixing them too would over-determine the
    discrete problem.  Held at the position level instead (C(q) = 0 at every point,
    lambda free), the discrete problem is consistent too, but lambda and the torques
    then alternate between nodes and midpoints and dC/dt reaches 4 mm/s (measured on
    the cyclic double support): an index-three transcription, which Hermite-Simpson
    does not damp.
    """
    ca = _casadi()
    if guess is not None and int(guess.piece_index.max()) + 1 != len(pieces):
        raise ArgumentError(f"a guess of {int(guess.piece_index.max()) + 1} pieces for a problem of {len(pieces)}")
    exs = [PieceExpressions(pc, r_S) for pc in pieces]
    n = pieces[0].n
    Ns = piece_intervals(breaks, intervals) if (len(pieces) > 1 or not np.isscalar(intervals)) else [int(intervals)]
    blocks = []  # per piece: symbols, times, step
    for k, (pc, ex, Nk) in enumerate(zip(pieces, exs, Ns)):
        K = 2 * Nk + 1
        blocks.append(dict(K=K, N=Nk, h=(breaks[k + 1] - breaks[k]) / Nk,
                           t=np.linspace(breaks[k], breaks[k + 1], K),
                           Q=ca.MX.sym(f"Q{k}", n, K), V=ca.MX.sym(f"V{k}", n, K), A=ca.MX.sym(f"A{k}", n, K),
                           U=ca.MX.sym(f"U{k}", pc.nu, K)))
    J = J_slack = 0
    g_col, g_eq, g_rows, lo_rows, hi_rows = [], [], [], [], []
    names_col, names_eq, names_rows = [], [], []  # (times, name or names) of each block of g, for a verdict
    last = len(pieces) - 1
    for k, (pc, ex, b) in enumerate(zip(pieces, exs, blocks)):
        K, h = b["K"], b["h"]
        Q, V, A, U = b["Q"], b["V"], b["A"], b["U"]
        w = simpson_weights(K)
        J = J + ca.mtimes(ex.running_cost.map(K)(Q, V, A, U), ca.DM(w * h / 6.0))
        g_col.append(hermite_simpson(ca.vertcat(Q, V), ca.vertcat(V, A), h))
        names_col.append((np.repeat(b["t"][1::2], 4 * n), "collocation (the equations of motion between points)"))
        g_eq.append(ca.vec(ex.dynamics.map(K)(Q, V, A, U)))
        names_eq.append((np.repeat(b["t"], n), "equations of motion at the points"))
        row_names = list(pc.row_names[:pc.nE]) + list(pc.row_names[pc.nE + pc.nc:])
        rows = ex.rows.map(K)(Q, V, A, U)
        if elastic:  # the rows and the torque box with slacks: lo <= rows + s, rows - s <= hi
            row_names += list(pc.box_names[:6])
            rows = ca.vertcat(rows, U[:6, :])
            lo = np.concatenate([ex.rows_lo, pc.box_lo[:6]])
            hi = np.concatenate([ex.rows_hi, pc.box_hi[:6]])
            b["S"] = ca.MX.sym(f"S{k}", len(lo), K)
            # the slacks integrated in time (Simpson): N s (N m s for the torque box), mesh-independent
            J_slack = J_slack + ca.sum1(ca.mtimes(b["S"], ca.DM(w * h / 6.0)))
            g_rows += [ca.vec(rows + b["S"]), ca.vec(rows - b["S"])]
            names_rows += [(np.repeat(b["t"], len(lo)), row_names * K)] * 2
            lo_rows += [np.tile(lo, K), np.full(K * len(lo), -np.inf)]
            hi_rows += [np.full(K * len(lo), np.inf), np.tile(hi, K)]
        else:
            g_rows.append(ca.vec(rows))
            names_rows.append((np.repeat(b["t"], len(row_names)), row_names * K))
            lo_rows.append(np.tile(ex.rows_lo, K))
            hi_rows.append(np.tile(ex.rows_hi, K))
        b["row_names"] = row_names
        if ex.closure is not None:  # d2C/dt2 = 0 at every point (C = dC/dt = 0 from the start state)
            g_eq.append(ca.vec(ex.closure_acceleration.map(K)(Q, V, A)))
            names_eq.append((np.repeat(b["t"], pc.nh), "d2C/dt2 = 0 (closure)"))
        if k > 0:  # the switch: the state continuous; the landing (theta_6 flat, at rest) on the left point
            prev = blocks[k - 1]
            g_eq.append(ca.vec(ca.vertcat(Q[:, 0] - prev["Q"][:, -1], V[:, 0] - prev["V"][:, -1])))
            names_eq.append((np.full(2 * n, b["t"][0]), "the state continuous at the switch"))
            if landing and pc.nh == 3:
                g_eq.append(ca.vertcat(prev["Q"][5, -1] - pc.theta6_flat, prev["V"][5, -1]))
                names_eq.append((np.full(2, b["t"][0]), "the front foot lands flat and at rest (theta_6, its rate)"))
    # the end state of a piece with a closure: only its components along the closure's tangent
    # space (Z^T (x - x_end) = 0, Z a basis of the null space of Phi(q_end)); the normal ones
    # follow from d2C/dt2 = 0 and the start, to the scheme's accuracy: fixing them too would ask
    # the discrete motion for 2 nh more conditions than it can meet
    (q0, v0), (q1, v1) = x0, x1
    if pieces[last].nh:
        Phi = pieces[last].closure(np.asarray(q1, dtype=float)[None])[1][0]
        Zt = ca.DM(np.linalg.svd(Phi)[2][pieces[last].nh:])  # (n - nh, n)
        b = blocks[last]
        g_eq.append(ca.mtimes(Zt, b["Q"][:, -1] - ca.DM(np.asarray(q1, dtype=float))))
        g_eq.append(ca.mtimes(Zt, b["V"][:, -1] - ca.DM(np.asarray(v1, dtype=float))))
        names_eq.append((np.full(2 * Zt.shape[0], b["t"][-1]), "the end state (along the closure)"))
    g = ca.vertcat(*g_col, *g_eq, *g_rows)
    g_time = np.concatenate([t for t, _ in names_col + names_eq + names_rows])
    g_name = np.concatenate([np.broadcast_to(np.asarray(nm, dtype=object), t.shape) if isinstance(nm, str)
                             else np.asarray(nm, dtype=object) for t, nm in names_col + names_eq + names_rows])
    n_col = sum(x.shape[0] for x in g_col)
    n_eq = sum(x.shape[0] for x in g_eq)
    lbg = np.concatenate([np.zeros(n_col + n_eq), *lo_rows])
    ubg = np.concatenate([np.zeros(n_col + n_eq), *hi_rows])
    z, lbz, ubz, z0 = [], [], [], []
    T = breaks[-1] - breaks[0]
    for k, (pc, ex, b) in enumerate(zip(pieces, exs, blocks)):
        K = b["K"]
        inf = np.full((n, K), np.inf)
        lq, uq, lv, uv = -inf.copy(), inf.copy(), -inf.copy(), inf.copy()
        if k == 0:
            lq[:, 0] = uq[:, 0] = q0
            lv[:, 0] = uv[:, 0] = v0
        if k == last and not pc.nh:
            lq[:, -1] = uq[:, -1] = q1
            lv[:, -1] = uv[:, -1] = v1
        lu, uu = np.tile(pc.box_lo[:, None], (1, K)), np.tile(pc.box_hi[:, None], (1, K))
        if elastic:  # the torque box is a row with its slack
            lu[:6], uu[:6] = -np.inf, np.inf
        if guess is None:
            qg, vg, ag = _initial_guess(b["t"] - breaks[0], np.asarray(q0), np.asarray(v0), np.asarray(q1),
                                        np.asarray(v1), T)
        else:
            qg, vg, ag, ug_guess = guess_from(guess, k, b["t"])
        if pc.nh:  # onto the closure (the indirect stage's projection), in (q, p) and back
            from .phase import project_to_closure

            kin = pc.kinematics(qg)
            X = np.concatenate([qg, np.einsum("kij,kj->ki", kin.M, vg)], axis=1)
            X = project_to_closure([pc], np.array([b["t"][0] - 1.0, b["t"][-1] + 1.0]), b["t"], X)
            qg = X[:, :n]
            vg = np.linalg.solve(pc.kinematics(qg).M, X[:, n:, None])[..., 0]
        if guess is None:  # controls of the guess: the generalized force of its motion, least squares over (tau, lambda)
            Qg = np.array(ex.dynamics.map(K)(qg.T, vg.T, ag.T, np.zeros((pc.nu, K)))).T
            if pc.nh:
                Phi = pc.closure(qg)[1]
                Bs = np.concatenate([np.broadcast_to(pc.B_act, (K, n, 6)), np.swapaxes(Phi, 1, 2)], axis=2)
            else:
                Bs = np.broadcast_to(pc.B_act, (K, n, 6))
            ug = np.stack([np.linalg.lstsq(Bs[i], Qg[i], rcond=None)[0] for i in range(K)])
        else:
            ug = ug_guess
        ug = np.clip(ug, pc.box_lo, pc.box_hi)
        for sym, lo_, hi_, start in ((b["Q"], lq, uq, qg.T), (b["V"], lv, uv, vg.T), (b["A"], -inf, inf, ag.T),
                                     (b["U"], lu, uu, ug.T)):
            z.append(ca.vec(sym))
            lbz.append(lo_.ravel(order="F"))
            ubz.append(hi_.ravel(order="F"))
            z0.append(np.asarray(start).ravel(order="F"))
        if elastic:
            nS = b["S"].shape[0]
            z.append(ca.vec(b["S"]))
            lbz.append(np.zeros(nS * K))
            ubz.append(np.full(nS * K, np.inf))
            z0.append(np.zeros(nS * K))
    if elastic:
        J = J_slack
    opts = {"ipopt.tol": tol, "ipopt.max_iter": max_iter, "ipopt.print_level": print_level, "print_time": False,
            "ipopt.sb": "yes", "ipopt.mu_strategy": "adaptive"}
    duals = {}
    nz, ng = sum(x.shape[0] for x in z), g.shape[0]
    if guess is not None and guess.lam_x is not None and guess.lam_x.size == nz and guess.lam_g.size == ng:
        duals = {"lam_x0": guess.lam_x, "lam_g0": guess.lam_g}
        opts.update(WARM_OPTIONS)
    if guess is not None:  # a start near the solution or none: measured 9-232 iterations when it converged
        opts["ipopt.max_iter"] = min(max_iter, WARM_MAX_ITER)
    solver = ca.nlpsol("phase_nlp", "ipopt", {"x": ca.vertcat(*z), "f": J, "g": g}, opts)
    from ..io import interrupts_after

    t0 = time.perf_counter()
    with interrupts_after():  # Ctrl-C inside IPOPT would be swallowed by CasADi: delivered when it returns
        sol = solver(x0=np.concatenate(z0), lbx=np.concatenate(lbz), ubx=np.concatenate(ubz), lbg=lbg, ubg=ubg,
                     **duals)
    seconds = time.perf_counter() - t0
    stats = solver.stats()
    zs = np.array(sol["x"]).ravel()
    gs = np.array(sol["g"]).ravel()
    each = np.maximum(lbg - gs, 0.0) + np.maximum(gs - ubg, 0.0)
    viol = float(each.max())
    violated = _violations(each, g_name, g_time) if not (stats["success"] or elastic) else []
    lam_g = np.array(sol["lam_g"]).ravel()
    out = dict(t=[], q=[], v=[], a=[], u=[], r=[], lam=[], idx=[])
    pos, lpos = 0, 0
    for k, (pc, ex, b) in enumerate(zip(pieces, exs, blocks)):
        K = b["K"]
        parts = []
        for rows in (n, n, n, pc.nu):
            parts.append(zs[pos:pos + rows * K].reshape((rows, K), order="F").T)
            pos += rows * K
        if elastic:  # the slacks follow the piece's Q, V, A, U
            nS = b["S"].shape[0]
            b["S_value"] = zs[pos:pos + nS * K].reshape((nS, K), order="F")
            pos += nS * K
        q, v, a, u = parts
        out["t"].append(b["t"])
        out["q"].append(q)
        out["v"].append(v)
        out["a"].append(a)
        out["u"].append(u)
        out["r"].append(np.array(ex.reactions.map(K)(q.T, v.T, a.T, u.T)).T)
        size = 4 * n * b["N"]
        out["lam"].append(lam_g[lpos:lpos + size].reshape((b["N"], 2, 2 * n)))
        lpos += size
        out["idx"].append(np.full(K, k))
    if elastic:  # what the slacks say: the rows and the box left short at the least violation
        slacks, names, times = [], [], []
        for b in blocks:
            slacks.append(b["S_value"].ravel(order="F"))
            names.append(np.asarray(b["row_names"] * b["K"], dtype=object))
            times.append(np.repeat(b["t"], b["S_value"].shape[0]))
        violated = _violations(np.concatenate(slacks), np.concatenate(names), np.concatenate(times), tol=1e-4)
    return NLPResult(
        success=bool(stats["success"]), status=str(stats["return_status"]), iterations=int(stats["iter_count"]),
        seconds=seconds, cost=float(sol["f"]), t=np.concatenate(out["t"]), q=np.concatenate(out["q"]),
        v=np.concatenate(out["v"]), a=np.concatenate(out["a"]), tau=np.concatenate([u[:, :6] for u in out["u"]]),
        reactions=out["r"], defect_multipliers=out["lam"], max_constraint_violation=viol,
        lam=[u[:, 6:] for u in out["u"]], piece_index=np.concatenate(out["idx"]), violated=violated,
        lam_x=np.array(sol["lam_x"]).ravel(), lam_g=lam_g,
    )


def _violations(each, names, times, tol: float = 1e-6, listed: int = 5) -> list[dict]:
    """The constraints an unsuccessful NLP leaves violated by more than ``tol``, worst first,
    grouped by name: {"constraint", "largest", "points", "first_s", "last_s"} (units of
    the constraint: N for the contact rows, m/s^2 for the closure, ...).  At a point of
    local infeasibility (IPOPT's restoration found none better) these are the constraints
    that cannot be met together."""
    out = {}
    for i in np.flatnonzero(each > tol):
        unit = "N m" if str(names[i]).startswith("|T") else "N"
        d = out.setdefault(names[i], {"constraint": str(names[i]), "largest": 0.0, "unit": unit, "points": 0,
                                      "first_s": float(times[i]), "last_s": float(times[i])})
        d["largest"] = max(d["largest"], float(each[i]))
        d["points"] += 1
        d["first_s"], d["last_s"] = min(d["first_s"], float(times[i])), max(d["last_s"], float(times[i]))
    return sorted(out.values(), key=lambda d: -d["largest"])[:listed]


def solve_ssp_nlp(piece, duration: float, x0: tuple, x1: tuple, r_S: float, intervals: int = 20,
                  **kw) -> NLPResult:
    """:func:`solve_nlp` of a single support (one piece on [0, duration])."""
    return solve_nlp([piece], [0.0, duration], x0, x1, r_S, intervals, **kw)


def hamiltonian_costates(piece, q, v, lam_q, lam_v) -> np.ndarray:
    """Costates w = (w_q, w_p) of the Hamiltonian state (q, p = M(q) v) from those of the
    Lagrange state (q, v), shape (K, 2 n).

    A costate transforms as a covector: with y = (q, M(q) v), lam_x = (dy/dx)^T w, so
    lam_v = M w_p and lam_q = w_q + K^T w_p, K's column j = (dM/dq_j) v.  The sign is
    the maximum principle's (H = w^T F - L maximized, docs/ocp.md): IPOPT's multipliers
    of the Simpson rows x_k+1 - x_k - h/6 (...) = 0 are w itself.
    """
    M = piece.kinematics(q).M
    p = np.einsum("kij,kj->ki", M, v)
    Kmat = piece.node_data(np.concatenate([q, p, np.zeros_like(q), np.zeros_like(q)], axis=1)).Kmat
    w_p = np.linalg.solve(M, lam_v[..., None])[..., 0]
    w_q = lam_q - np.einsum("kji,kj->ki", Kmat, w_p)
    return np.concatenate([w_q, w_p], axis=1)


def costates_from_multipliers(pieces, res: NLPResult) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per piece (t_mid, w): the multipliers of each interval's Simpson row, which estimate
    the costate at the interval's midpoint (covector mapping), in the Hamiltonian form of
    the indirect stage (:func:`hamiltonian_costates`).

    Returns
    -------
    list of (t_mid, w)
        t_mid (N_k,) s, phase time; w (N_k, 2 n).
    """
    out = []
    for k, piece in enumerate(pieces):
        n = piece.n
        sel = np.flatnonzero(res.piece_index == k)[1::2]  # the piece's midpoints
        lam = res.defect_multipliers[k][:, 1]
        out.append((res.t[sel], hamiltonian_costates(piece, res.q[sel], res.v[sel], lam[:, :n], lam[:, n:])))
    return out


def align_gauge(pieces, t, ys, idx, T: float):
    """The double support's costates in the indirect stage's gauge, and its landing
    multipliers: (ys, junction multipliers or None).

    With d2C/dt2 = 0 held, C - (t - t1) dC/dt and dC/dt are conserved along the motion,
    so their gradients solve the homogeneous adjoint: the costate is determined only up
    to sum mu_i grad G_i(x(t)) (and the pointwise QP's controls do not change).  The
    indirect stage fixes the gauge by G w(t1) = 0, G the gradients of (C, dC/dt) at the
    end (``PhaseProblem.terminal_gauge``); the NLP has its own.  The mu that puts the
    NLP's w(t1) in that gauge is applied along the flat piece, its heel part also along
    the heel rocker (the same functions); the rest of the jump at the switch, along the
    gradients of the landing's (C3, dC3/dt), is the junction multiplier pi of
    ``PhaseProblem.junction`` (w_R - w_L = dN^T pi), by least squares.
    """
    from ..pmp import closure_gradients

    last = pieces[-1]
    nh = last.nh
    ys = [y.copy() for y in ys]
    n = last.n
    grads = [np.array([closure_gradients(last, y[:2 * n]) for y in yk]) for yk in ys]  # (K, 2 nh, 2 n)
    G1 = grads[-1][-1]
    w1 = ys[-1][-1, 2 * n:]
    mu = -np.linalg.solve(G1 @ G1.T, G1 @ w1)
    mu_C, mu_D = mu[:nh], mu[nh:]
    keep = [np.arange(nh) if k == len(pieces) - 1 else np.arange(pieces[k].nh) for k in range(len(pieces))]
    for k, (yk, gk) in enumerate(zip(ys, grads)):
        tk = t[idx == k]
        i = keep[k]
        dC, dD = gk[:, :nh], gk[:, nh:]
        shift = (np.einsum("h,khj->kj", mu_C[i], dC[:, i] - (tk - T)[:, None, None] * dD[:, i])
                 + np.einsum("h,khj->kj", mu_D[i], dD[:, i]))
        yk[:, 2 * n:] += shift
    pi = None
    if len(pieces) == 2 and nh == 3:  # the landing at the switch: N = (C3, dC3/dt)
        jump = ys[1][0, 2 * n:] - ys[0][-1, 2 * n:]
        dN = grads[0][-1][[2, 5]]
        pi = np.linalg.lstsq(dN.T, jump, rcond=None)[0]
    return ys, pi


def nlp_seed(spec, pieces, res: NLPResult, landing: bool = True):
    """The NLP's solution as the start of the indirect stage: a
    :class:`bip_opt.gait.phase.PhaseResult` on the NLP's points, states (q, p = M v) and
    the costates of :func:`costates_from_multipliers` interpolated linearly from each
    piece's midpoints (held at its ends: the costates jump at a switch), in the indirect
    stage's gauge with its landing multipliers in a double support (:func:`align_gauge`),
    for :func:`bip_opt.gait.phase.resolve_phase`."""
    from .phase import PhaseResult

    ys = []
    for k, ((t_mid, w_mid), piece) in enumerate(zip(costates_from_multipliers(pieces, res), pieces)):
        sel = res.piece_index == k
        p = np.einsum("kij,kj->ki", piece.kinematics(res.q[sel]).M, res.v[sel])
        w = interp_columns(res.t[sel], t_mid, w_mid)
        ys.append(np.concatenate([res.q[sel], p, w], axis=1))
    pi = None
    if pieces[-1].nh:
        ys, pi = align_gauge(pieces, res.t, ys, res.piece_index, spec.duration)
        if not landing:
            pi = None
    breaks = np.concatenate([[0.0], [res.t[res.piece_index == k][-1] for k in range(len(pieces))]])
    return PhaseResult(spec, True, True, "direct NLP", [], spec.t0 + res.t, np.concatenate(ys), res.piece_index,
                       [], breaks, None, res.cost, res.cost, res.seconds, res.seconds, junction_params=pi)


#: the least slack integral (N s) that counts as a certificate of infeasibility: 1 N short
#: for 1 ms; the feasible cases measured end at 1e-8 (IPOPT's tolerance)
INFEASIBLE_SLACK = 1e-3


def infeasibility(pieces, breaks, x0, x1, r_S: float, intervals: int = 20, landing: bool = True,
                  motion: bool = False):
    """The verdict of the feasibility problem (:func:`solve_nlp` with ``elastic``): can the
    contact rows and the torque box all hold between these end states?

    Returns
    -------
    dict
        ``verdict``: "infeasible" (the least slack integral, a local minimum IPOPT converged
        to, is above :data:`INFEASIBLE_SLACK`: locally, no motion meets them all; the
        problem is not convex, so this is a local certificate, not a global one),
        "feasible" (a motion with no slack exists: the optimal control problem's failure
        is the solver's), or "unknown" (IPOPT did not converge); ``total_slack`` (N s),
        ``status``, ``iterations``, ``seconds``, and ``violated``: the rows left short,
        worst first, by how much (N or N m) and when (s, phase time).
    NLPResult
        With ``motion``: the feasibility problem's solution, the motion that comes
        closest (every equation held, the rows short by its slacks), as a second value.
    """
    res = solve_nlp(pieces, breaks, x0, x1, r_S, intervals, landing=landing, elastic=True)
    if not res.success:
        verdict = "unknown"
    else:
        verdict = "infeasible" if res.cost > INFEASIBLE_SLACK else "feasible"
    out = {"verdict": verdict, "total_slack": res.cost, "status": res.status, "iterations": res.iterations,
           "seconds": res.seconds, "violated": list(res.violated)}
    return (out, res) if motion else out
