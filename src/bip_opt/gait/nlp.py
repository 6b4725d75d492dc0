"""The direct stage as a real NLP: Hermite-Simpson direct collocation solved by IPOPT.

Issue 24's first part, for the single support (the double support's closure and
front-foot forces are not transcribed yet).  The optimal control problem is the one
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
* both end states fixed (the transition states).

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

from ..errors import BipOptError


@dataclass(frozen=True)
class NLPResult:
    """Outcome of :func:`solve_ssp_nlp`.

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
    t : ndarray, shape (2 N + 1,)
        Nodes and midpoints (s, phase time).
    q, v, a, tau : ndarray, shape (2 N + 1, n) / (2 N + 1, 6)
        Angles (rad), rates (rad/s), accelerations (rad/s^2), torques (N m).
    reactions : ndarray, shape (2 N + 1, 3)
        (T_AB1, N_A1, N_B1) (N).
    defect_multipliers : ndarray, shape (N, 2, 2 n)
        IPOPT's multipliers of each interval's two collocation equations (midpoint
        interpolation, Simpson quadrature), states ordered (q, v).
    max_constraint_violation : float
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
    reactions: np.ndarray
    defect_multipliers: np.ndarray
    max_constraint_violation: float


def _casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - casadi is a dependency
        raise BipOptError("the direct NLP needs casadi (pip install casadi)") from exc
    return casadi


class PieceExpressions:
    """CasADi expressions of a piece's dynamics, reactions and penalties, from the same
    coefficients as the numpy kernels of :class:`bip_opt.pmp.Piece` (checked against
    them in the tests).

    Parameters
    ----------
    piece : bip_opt.pmp.Piece
        A single-support piece.
    r_S : float
        The penalty factor of the joint ranges and the clearance.
    """

    def __init__(self, piece, r_S: float):
        if piece.kind != "ssp":
            raise BipOptError("the direct NLP transcribes the single support only so far")
        ca = _casadi()
        self.piece = piece
        ch = piece.chain
        n = piece.n
        self.n = n
        q = ca.SX.sym("q", n)
        v = ca.SX.sym("v", n)
        a = ca.SX.sym("a", n)
        tau = ca.SX.sym("tau", 6)
        theta = [ca.SX(float(x)) for x in piece.theta_fixed]
        for j, i in enumerate(piece.idx):
            theta[i] = q[j]
        c = [ca.cos(x) for x in theta]
        s = [ca.sin(x) for x in theta]
        I = list(piece.idx)
        A, B = ch.A, ch.B
        M = ca.SX(n, n)
        N = ca.SX(n, n)
        for ii, k in enumerate(I):
            for jj, l in enumerate(I):
                C = c[k] * c[l] + s[k] * s[l]
                S = s[k] * c[l] - c[k] * s[l]
                M[ii, jj] = A[k, l] * C + B[k, l] * S
                N[ii, jj] = B[k, l] * C - A[k, l] * S
        m, g = ch.mass, ch.gravity
        Rc = [(c[k] * ch.com[k, 0] - s[k] * ch.com[k, 1], s[k] * ch.com[k, 0] + c[k] * ch.com[k, 1]) for k in range(7)]
        V_q = ca.vertcat(*[m * g * Rc[k][0] for k in I])
        v2 = v * v
        Q = ca.mtimes(M, a) - ca.mtimes(N, v2) + V_q
        self.dynamics = ca.Function("dynamics", [q, v, a, tau], [Q - ca.mtimes(ca.DM(piece.B_act), tau)])
        # reactions of the stance foot (Piece.reaction_terms): F = m (a_G + g), moment about B1
        F0x = -m * sum(Rc[k][0] * v2[j] for j, k in enumerate(I))
        F0y = -m * sum(Rc[k][1] * v2[j] for j, k in enumerate(I)) + m * g
        Fx = F0x + m * sum(-Rc[k][1] * a[j] for j, k in enumerate(I))
        Fy = F0y + m * sum(Rc[k][0] * a[j] for j, k in enumerate(I))
        # full 7 x 7 row sums for the angular momentum about B1 (the fixed angle's row included)
        M7 = [[A[k, l] * (c[k] * c[l] + s[k] * s[l]) + B[k, l] * (s[k] * c[l] - c[k] * s[l]) for l in range(7)]
              for k in range(7)]
        N7 = [[B[k, l] * (c[k] * c[l] + s[k] * s[l]) - A[k, l] * (s[k] * c[l] - c[k] * s[l]) for l in range(7)]
              for k in range(7)]
        m_row = [sum(M7[i][l] for i in range(7)) for l in I]
        n_row = [sum(N7[i][l] for i in range(7)) for l in I]
        Vq7 = sum(m * g * Rc[k][0] for k in range(7))
        Mz = sum(m_row[j] * a[j] - n_row[j] * v2[j] for j in range(n)) + Vq7
        ell = piece.ell
        r = ca.vertcat(Fx, -Mz / ell, Fy + Mz / ell)
        self.reactions = ca.Function("reactions", [q, v, a], [r])
        # contact rows E r within [E_lo, E_hi]
        self.rows = ca.Function("rows", [q, v, a], [ca.mtimes(ca.DM(piece.E), r)])
        # penalties psi_S (Piece.penalty_terms), r_S / 2 |violation / unit|^2
        sp = piece.spec
        pen = 0
        phi = ca.mtimes(ca.DM(piece.J_joint), q) + ca.DM(piece.J_joint_const)
        for i in range(phi.shape[0]):
            lo, hi = float(piece.joint_lo[i]), float(piece.joint_hi[i])
            for viol in (lo - phi[i], phi[i] - hi):
                pen += ca.fmax(viol, 0) ** 2 / sp.joint_unit ** 2
        for name in piece.points:
            P0, D = ch.points[name]
            X = P0[0] + sum(c[k] * D[k, 0] - s[k] * D[k, 1] for k in range(7))
            Y = P0[1] + sum(s[k] * D[k, 0] + c[k] * D[k, 1] for k in range(7))
            worst = None
            for lo_x, hi_x, h in piece.curves:
                sb = (X - lo_x) * (hi_x - X) / (0.5 * (hi_x - lo_x)) ** 2
                f = ca.if_else(ca.logic_and(X > lo_x, X < hi_x), h * sb * sb, 0)
                viol = f - Y
                worst = viol if worst is None else ca.fmax(worst, viol)
            if worst is not None:
                pen += ca.fmax(worst, 0) ** 2 / sp.clearance_unit ** 2
        D_tau = ca.DM(piece.D[:6])
        L = 0.5 * ca.sum1(D_tau * tau * tau) + 0.5 * r_S * pen
        self.running_cost = ca.Function("L", [q, v, a, tau], [L])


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


def solve_ssp_nlp(piece, duration: float, x0: tuple, x1: tuple, r_S: float, intervals: int = 40,
                  tol: float = 1e-8, max_iter: int = 500, print_level: int = 0) -> NLPResult:
    """Solve a single support's optimal control problem by direct collocation and IPOPT.

    Parameters
    ----------
    piece : bip_opt.pmp.Piece
        The single-support piece (its control set, penalties and model).
    duration : float
        T (s).
    x0, x1 : (q, v) pairs of ndarray, shape (n,)
        The end states: angles (rad) and rates (rad/s).
    r_S : float
        Penalty factor of the joint ranges and the clearance.
    intervals : int
        Mesh intervals (uniform).
    tol : float
        IPOPT's ``tol``.

    Returns
    -------
    NLPResult
    """
    ca = _casadi()
    ex = PieceExpressions(piece, r_S)
    n, N = piece.n, int(intervals)
    K = 2 * N + 1
    h = duration / N
    t = np.linspace(0.0, duration, K)
    Q = ca.MX.sym("Q", n, K)
    V = ca.MX.sym("V", n, K)
    Acc = ca.MX.sym("A", n, K)
    U = ca.MX.sym("U", 6, K)
    dyn = ex.dynamics.map(K)
    rows = ex.rows.map(K)
    Lmap = ex.running_cost.map(K)
    g_dyn = ca.vec(dyn(Q, V, Acc, U))
    g_rows = ca.vec(rows(Q, V, Acc))
    L = Lmap(Q, V, Acc, U)
    w = np.tile([1.0, 4.0], N)
    w = np.append(w, 1.0)
    w[0] = 1.0
    w[2:-1:2] = 2.0  # composite Simpson over the nodes (even) and midpoints (odd)
    J = ca.mtimes(L, ca.DM(w * h / 6.0))
    X = ca.vertcat(Q, V)
    F = ca.vertcat(V, Acc)
    k0, km, k1 = np.arange(0, K - 1, 2), np.arange(1, K, 2), np.arange(2, K, 2)
    interp = X[:, km] - 0.5 * (X[:, k0] + X[:, k1]) - h / 8.0 * (F[:, k0] - F[:, k1])
    simpson = X[:, k1] - X[:, k0] - h / 6.0 * (F[:, k0] + 4.0 * F[:, km] + F[:, k1])
    g_col = ca.vec(ca.vertcat(interp, simpson))  # per interval: 2 n interpolation rows, then 2 n quadrature rows
    z = ca.vertcat(ca.vec(Q), ca.vec(V), ca.vec(Acc), ca.vec(U))
    g = ca.vertcat(g_col, g_dyn, g_rows)
    n_col, n_dyn = g_col.shape[0], g_dyn.shape[0]
    lbg = np.concatenate([np.zeros(n_col + n_dyn), np.tile(piece.E_lo, K)])
    ubg = np.concatenate([np.zeros(n_col + n_dyn), np.tile(piece.E_hi, K)])
    inf = np.inf
    lb = {"Q": np.full((n, K), -inf), "V": np.full((n, K), -inf), "A": np.full((n, K), -inf),
          "U": np.tile(piece.box_lo[:6, None], (1, K))}
    ub = {"Q": np.full((n, K), inf), "V": np.full((n, K), inf), "A": np.full((n, K), inf),
          "U": np.tile(piece.box_hi[:6, None], (1, K))}
    (q0, v0), (q1, v1) = x0, x1
    for key, (end, val) in {"Q0": (0, q0), "Q1": (K - 1, q1), "V0": (0, v0), "V1": (K - 1, v1)}.items():
        lb[key[0]][:, end] = val
        ub[key[0]][:, end] = val
    order = ("Q", "V", "A", "U")
    flat = lambda d: np.concatenate([d[k].ravel(order="F") for k in order])  # noqa: E731 (column-major, as ca.vec)
    qg, vg, ag = _initial_guess(t, np.asarray(q0), np.asarray(v0), np.asarray(q1), np.asarray(v1), duration)
    # torques of the guess: B tau = the generalized force of the motion (least squares)
    Qg = np.array(ex.dynamics.map(K)(qg.T, vg.T, ag.T, np.zeros((6, K)))).T
    ug = np.linalg.lstsq(piece.B_act, Qg.T, rcond=None)[0].T
    ug = np.clip(ug, piece.box_lo[:6], piece.box_hi[:6])
    guess = {"Q": qg.T, "V": vg.T, "A": ag.T, "U": ug.T}
    opts = {"ipopt.tol": tol, "ipopt.max_iter": max_iter, "ipopt.print_level": print_level, "print_time": False,
            "ipopt.sb": "yes", "ipopt.mu_strategy": "adaptive"}
    solver = ca.nlpsol("ssp_nlp", "ipopt", {"x": z, "f": J, "g": g}, opts)
    t0 = time.perf_counter()
    sol = solver(x0=flat(guess), lbx=flat(lb), ubx=flat(ub), lbg=lbg, ubg=ubg)
    seconds = time.perf_counter() - t0
    stats = solver.stats()
    zs = np.array(sol["x"]).ravel()
    sizes = [n * K, n * K, n * K, 6 * K]
    parts = np.split(zs, np.cumsum(sizes)[:-1])
    q, v, a, tau = (p.reshape((-1, K), order="F").T for p in parts)
    gs = np.array(sol["g"]).ravel()
    viol = float(np.max(np.maximum(lbg - gs, 0.0) + np.maximum(gs - ubg, 0.0)))
    # ca.vec of the (4 n, N) collocation block: one column per interval, interpolation rows first
    lam = np.array(sol["lam_g"]).ravel()[:n_col].reshape((N, 2, 2 * n))
    r = np.array(ex.reactions.map(K)(q.T, v.T, a.T)).T
    return NLPResult(
        success=bool(stats["success"]), status=str(stats["return_status"]), iterations=int(stats["iter_count"]),
        seconds=seconds, cost=float(sol["f"]), t=t, q=q, v=v, a=a, tau=tau, reactions=r,
        defect_multipliers=lam, max_constraint_violation=viol,
    )


def hamiltonian_costates(piece, q, v, lam_q, lam_v) -> np.ndarray:
    """Costates w = (w_q, w_p) of the Hamiltonian state (q, p = M(q) v) from those of the
    Lagrange state (q, v), shape (K, 2 n).

    A costate transforms as a covector: with y = (q, M(q) v), lam_x = (dy/dx)^T w, so
    lam_v = M w_p and lam_q = w_q + K^T w_p, K's column j = (dM/dq_j) v.  The sign is
    the maximum principle's (H = w^T F - L maximized, docs/ocp.md): IPOPT's multipliers
    of the Simpson rows x_k+1 - x_k - h/6 (...) = 0 are w itself.
    """
    kin = piece.kinematics(q)
    M, N = kin["M"], kin["N"]
    n = piece.n
    Nv = np.einsum("kij,kj->ki", N, v)
    Kmat = np.einsum("ki,ij->kij", Nv, np.eye(n)) - N * v[:, None, :]  # as Piece._state
    w_p = np.linalg.solve(M, lam_v[..., None])[..., 0]
    w_q = lam_q - np.einsum("kji,kj->ki", Kmat, w_p)
    return np.concatenate([w_q, w_p], axis=1)


def costates_from_multipliers(piece, res: NLPResult) -> tuple[np.ndarray, np.ndarray]:
    """(t_mid, w) of the NLP: the multipliers of each interval's Simpson row, which
    estimate the costate at the interval's midpoint (covector mapping), in the
    Hamiltonian form of the indirect stage (:func:`hamiltonian_costates`).

    Returns
    -------
    t_mid : ndarray, shape (N,)
        s, phase time.
    w : ndarray, shape (N, 2 n)
    """
    n = piece.n
    lam = res.defect_multipliers[:, 1]
    return res.t[1::2], hamiltonian_costates(piece, res.q[1::2], res.v[1::2], lam[:, :n], lam[:, n:])


def nlp_seed(spec, piece, res: NLPResult):
    """The NLP's solution as the start of the indirect stage: a
    :class:`bip_opt.gait.phase.PhaseResult` on the NLP's nodes and midpoints, states
    (q, p = M v) and the costates of :func:`costates_from_multipliers` interpolated
    linearly from the midpoints (held at the ends), for
    :func:`bip_opt.gait.phase.resolve_phase`."""
    from .phase import PhaseResult

    kin = piece.kinematics(res.q)
    p = np.einsum("kij,kj->ki", kin["M"], res.v)
    t_mid, w_mid = costates_from_multipliers(piece, res)
    w = np.stack([np.interp(res.t, t_mid, w_mid[:, j]) for j in range(w_mid.shape[1])], axis=1)
    y = np.concatenate([res.q, p, w], axis=1)
    t = spec.t0 + res.t
    return PhaseResult(spec, True, True, "direct NLP", [], t, y, np.zeros(t.size, dtype=int), [],
                       np.array([0.0, spec.duration]), None, res.cost, res.cost, res.seconds, res.seconds)
