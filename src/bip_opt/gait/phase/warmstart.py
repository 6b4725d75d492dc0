"""Direct warm start of a phase, on the phase mesh: the first stage of the solver.

The paper starts its finite-difference stage from a shooting solution of the
unpenalized problem.  Here the first stage is a direct method on the same criterion,
control set and penalties, evaluated at the nodes of the mesh the indirect stage
uses (trapezoidal quadrature, the heel-rocker switch on a node, as in
:class:`bip_opt.pmp.PhaseProblem`):

1. the motion is a polynomial in time that meets the boundary states exactly (cubic
   Hermite part) plus K free modes s^2 (1 - s)^2 P_k(2 s - 1) per coordinate;
   single support: the six absolute angles; double support: the rear-foot angle,
   the trunk angle and the hip position, with the front foot prescribed (rotating
   about its heel during the heel rocker, then flat) and the two legs by inverse
   kinematics, so the closure holds exactly;
2. the controls follow from the planar Lagrange equations, Q = M a - N v^2 + dV/dq
   (:meth:`bip_opt.pmp.Piece.generalized_force`).  In single support tau = B^-1 Q.
   In double support 7 equations hold 6 + nh unknowns: the moment balance about the
   rear tip B1 (1^T (Q - Phi^T lambda) = 0, the unactuated direction) fixes
   lambda_2, the torques follow exactly, and the tangential force lambda_1 (and the
   foot moment lambda_3 once flat) are free variables of the direct problem at
   every node;
3. modes and free forces minimize 1/2 int u^T D u + r_S psi_S plus an exterior
   penalty on any violation of the control set (scipy ``least_squares``, trust
   region reflective), with the exact Jacobian of its residuals (complex step
   through the closed forms: one evaluation per mode and one per free force slot,
   since a node's forces touch only that node's residuals);
4. costates from stationarity B*^T w_p = D u (least squares in double support) and
   the adjoint row of w_p: w_q = M (dqdot/dq w_p - dw_p/dt), dw_p/dt from a cubic
   spline on each piece.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import legendre as npleg
from numpy.polynomial import polynomial as P
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from ..transitions import TransitionState, bip_len, point_velocity

VIOLATION_WEIGHT = 1e4  # residual weight of control-set violations (per N^2, N^2 m^2)
N_MODES = 5
COMPLEX_STEP = 1e-30
TIME_STEP = 1e-4  # s, central differences of the inverse kinematics in time
#: residual evaluations of ``least_squares``: a starting point, not a converged direct
#: solution (the phase's ``warm_converged`` says which; docs/ocp.md)
DIRECT_MAX_NFEV = 200


def _hermite_coeffs(y0, v0, y1, v1):
    """Cubic in s in [0, 1] (ascending coefficients) with y, dy/ds at both ends."""
    return np.array([y0, v0, 3 * (y1 - y0) - 2 * v0 - v1, 2 * (y0 - y1) + v0 + v1])


def _mode_coeffs(K):
    """Ascending coefficients of s^2 (1 - s)^2 P_k(2 s - 1), k < K."""
    bump = P.polymul([0, 0, 1], P.polypow([1, -1], 2))
    out = []
    for k in range(K):
        c = np.zeros(k + 1)
        c[k] = 1.0
        leg = npleg.leg2poly(c)
        comp = np.zeros(1)
        for j, a in enumerate(leg):
            comp = P.polyadd(comp, a * P.polypow([-1, 2], j))
        out.append(P.polymul(bump, comp))
    deg = max(len(c) for c in out)
    return np.array([np.pad(c, (0, deg - len(c))) for c in out])


class PolyPath:
    """Coordinates y_j(s) = Hermite_j(s) + sum_k c_jk mode_k(s), s = t / T (complex-safe)."""

    def __init__(self, y0, v0, y1, v1, T, K):
        self.T = float(T)
        self.K = K
        self.nj = len(y0)
        self.H = np.array([_hermite_coeffs(a, b * T, c, d * T) for a, b, c, d in zip(y0, v0, y1, v1)])
        self.M = _mode_coeffs(K) if K else np.zeros((0, 1))
        self.n_params = self.nj * K

    def coeffs(self, c):
        c = np.asarray(c).reshape(self.nj, self.K)
        deg = max(self.H.shape[1], self.M.shape[1])
        out = np.zeros((self.nj, deg), dtype=np.result_type(c, float))
        out[:, : self.H.shape[1]] += self.H
        if self.K:
            out[:, : self.M.shape[1]] += c @ self.M
        return out

    def basis(self, t, order=0):
        """(H, Phi): the Hermite part (K, nj) and the mode values (K, K_modes) of
        d^order y / dt^order at times t, so that y = H + Phi @ c^T (c shape (nj, K_modes))."""
        s = np.asarray(t, dtype=float) / self.T
        d = (lambda row: P.polyder(row, order)) if order else (lambda row: row)
        H = np.array([P.polyval(s, d(row)) for row in self.H]).T / self.T**order
        Phi = np.array([P.polyval(s, d(row)) for row in self.M]).T / self.T**order if self.K else np.zeros((s.size, 0))
        return H, Phi

    def eval(self, c, t, order=0):
        """d^order y / dt^order at times t, shape (len(t), nj)."""
        C = self.coeffs(c)
        s = np.asarray(t) / self.T
        rows = [P.polyval(s, P.polyder(row, order) if order else row) / self.T**order for row in C]
        return np.array(rows).T


def _atan2(y, x):
    """atan2 with the first-order complex-step extension (exact for Im ~ 1e-30)."""
    yr, xr = np.real(y), np.real(x)
    val = np.arctan2(yr, xr)
    if np.iscomplexobj(y) or np.iscomplexobj(x):
        return val + 1j * (xr * np.imag(y) - yr * np.imag(x)) / (xr * xr + yr * yr)
    return val


def _two_link(base, target, l1, l2, sign):
    """Absolute angles of two links from base to target (knee branch by ``sign``), batched."""
    d = target - base
    D2 = d[..., 0] ** 2 + d[..., 1] ** 2
    D = np.sqrt(D2)
    psi = _atan2(d[..., 1], d[..., 0])
    cos_a = (l1 * l1 + D2 - l2 * l2) / (2 * l1 * D)
    acos = np.arccos(cos_a) if np.iscomplexobj(cos_a) else np.arccos(np.clip(cos_a, -1.0, 1.0))
    a1 = psi + sign * acos
    knee = base + l1 * np.stack([np.cos(a1), np.sin(a1)], axis=-1)
    dd = target - knee
    return a1, _atan2(dd[..., 1], dd[..., 0])


class DSPKinematics:
    """Joint angles of a double support from (theta_1, theta_7, hip) and the front foot."""

    def __init__(self, bip, xt: TransitionState, eps, heel_x, heel_y=0.0):
        self.bip = bip
        self.eps = eps
        self.th6_0 = xt.theta[5]
        self.w6_0 = xt.theta_dot[5]
        self.th6_flat = bip.theta6_flat
        self.heel = np.array([heel_x, heel_y])
        self.l2, self.l3 = bip_len(bip, "j3_knee_rear"), bip_len(bip, "j7_hip_rear")
        self.l4, self.l5 = bip_len(bip, "j5_knee_front"), bip_len(bip, "j6_ankle_front")

    def theta6(self, t):
        """Front-foot angle: quintic to flat over [0, eps] (rate w6_0 -> 0), then flat."""
        e = self.eps
        s = np.clip(t / e, 0.0, 1.0)
        d = self.th6_0 - self.th6_flat
        v = self.w6_0 * e
        a3 = -10 * d - 6 * v
        a4 = 15 * d + 8 * v
        a5 = -6 * d - 3 * v
        return self.th6_flat + d + v * s + a3 * s**3 + a4 * s**4 + a5 * s**5

    def q(self, t, task):
        """All seven angles (K, 7) at times t (K,) from task coordinates (K, 4)."""
        th1, th7, hx, hy = task.T
        f = self.bip.foot
        hip = np.stack([hx, hy], axis=-1)
        ankle_r = f.tip_to_ankle * np.stack([np.cos(th1), np.sin(th1)], axis=-1)
        a2, a3 = _two_link(ankle_r, hip, self.l2, self.l3, -1.0)
        th6 = self.theta6(t)
        ankle_f = self.heel - f.heel_to_ankle * np.stack([np.cos(th6), np.sin(th6)], axis=-1)
        a4, a5 = _two_link(hip, ankle_f, self.l4, self.l5, +1.0)
        return np.stack([th1, a2, a3, a4, a5, th6 + 0 * th1, th7], axis=-1)


@dataclass
class WarmStart:
    """Result of the direct stage on a phase, sampled on the phase mesh.

    Attributes
    ----------
    t : ndarray, shape (m,)
        Mesh (s, phase time).
    x, w : ndarray, shape (m, 2 nq)
        States and estimated costates.
    u : ndarray, shape (m, 9)
        Controls (zero-padded; at a switch node, those of the piece that starts there).
    cost : float
        1/2 int u^T D u dt (the criterion without penalties).
    objective : float
        The direct problem's objective: cost + int r_S psi_S + the exterior penalty
        1/2 VIOLATION_WEIGHT int |violation|^2 of the control set.
    success : bool
    message : str
    nfev : int
    seconds : float
    max_violation : float
        Largest violation of the control set (N or N m) at the evaluation points.
    violations : list of (str, float, float)
        (constraint, largest violation, its time in s) of every violated side, largest
        first.
    """

    t: np.ndarray
    x: np.ndarray
    w: np.ndarray
    u: np.ndarray
    cost: float
    objective: float
    success: bool
    message: str
    nfev: int
    seconds: float
    max_violation: float = 0.0
    violations: list = None


class _Points:
    """Evaluation points of the direct problem on a phase mesh: per piece, its mesh nodes
    and interval midpoints with Simpson weights (the cost integral is fourth-order
    accurate for the smooth polynomial motion); a switch node is evaluated on each side."""

    def __init__(self, pieces, breaks, t):
        self.groups = []
        for k in range(len(pieces)):
            sel = np.flatnonzero((t >= breaks[k] - 1e-12) & (t <= breaks[k + 1] + 1e-12))
            tn = t[sel]
            h = np.diff(tn)
            tk = np.empty(2 * tn.size - 1)
            tk[0::2] = tn
            tk[1::2] = tn[:-1] + 0.5 * h
            wts = np.zeros(tk.size)
            wts[0:-1:2] += h / 6
            wts[1::2] += 4 * h / 6
            wts[2::2] += h / 6
            if k + 1 < len(pieces):  # the interval ending at the switch sees the left piece
                tk[-1] = np.nextafter(tk[-1], -np.inf)
            self.groups.append(_Group(pieces[k], sel, tk, wts))


@dataclass
class _Group:
    piece: object
    nodes: np.ndarray  # mesh indices of the piece's nodes (the even points)
    t: np.ndarray  # evaluation times
    weights: np.ndarray


class _Distribution:
    """The double support's force distribution at a point, given the motion.

    The equations of motion B* u = Q (7 rows) leave the tangential force lambda_1 (and,
    once flat, the foot moment lambda_3) free: the moment balance about the rear tip
    B1 (the unactuated direction, 1^T (Q - Phi^T lambda) = 0) fixes lambda_2 and the
    torques follow exactly, so u = u0 + U1 xi is affine in the free forces xi.  They
    minimize 1/2 u^T D u + 1/2 VIOLATION_WEIGHT sum max(0, a_i u - b_i)^2 over the
    finite sides of the control set (reaction rows, front-foot polytope, box): a
    convex piecewise quadratic in one or two variables, solved by Newton steps on its
    active (violated) sides.  For a fixed set of violated sides the solution is smooth
    in the motion, so the outer least squares sees a differentiable residual."""

    def __init__(self, piece):
        self.piece = piece
        nu = piece.nu
        rows, bound, e_idx, names = [], [], [], []
        e = np.eye(nu)
        for i in range(piece.E.shape[0]):  # E r = E r_const - E[:, :2] (lambda_1, lambda_2)
            a = -piece.E[i, 0] * e[6] - piece.E[i, 1] * e[7]
            for b, sg in ((piece.E_hi[i], 1.0), (piece.E_lo[i], -1.0)):
                if np.isfinite(b):
                    rows.append(sg * a), bound.append(sg * b), e_idx.append(sg * (i + 1))
                    names.append(piece.row_names[i])
        for i in range(piece.A_c.shape[0]):
            for b, sg in ((piece.hi_c[i], 1.0), (piece.lo_c[i], -1.0)):
                if np.isfinite(b):
                    rows.append(sg * piece.A_c[i]), bound.append(sg * b), e_idx.append(0)
                    names.append(piece.row_names[piece.nE + piece.nc + i])
        for j in range(nu):
            for b, sg in ((piece.box_hi[j], 1.0), (piece.box_lo[j], -1.0)):
                if np.isfinite(b):
                    rows.append(sg * e[j]), bound.append(sg * b), e_idx.append(0)
                    names.append(piece.box_names[j])
        self.names = tuple(names)
        self.A = np.array(rows)  # sides: A u <= b (+ the reaction part, point-dependent)
        self.b = np.array(bound)
        self.e_idx = np.array(e_idx, dtype=int)  # +-(i+1): side of reaction row i; 0 otherwise
        self.nl = piece.nh - 1  # free forces: lambda_1[, lambda_3]

    def affine(self, kin, Q):
        """u0 (N, nu) and U1 (N, nu, nl): u = u0 + U1 xi satisfies B* u = Q."""
        piece = self.piece
        Phi = kin.Phi
        arm = Phi.sum(axis=2)  # (N, nh): moment of lambda about B1
        Bp = np.linalg.solve(piece.B_act.T @ piece.B_act, piece.B_act.T)  # (6, n)

        def u_of(lam1, lam3):
            other = arm[:, 0] * lam1 + (arm[:, 2] * lam3 if piece.nh == 3 else 0.0)
            lam2 = (Q.sum(axis=1) - other) / arm[:, 1]
            lam = np.stack([lam1, lam2] + ([lam3] if piece.nh == 3 else []), axis=1)
            tau = (Q - np.einsum("khi,kh->ki", Phi, lam)) @ Bp.T
            return np.concatenate([tau, lam], axis=1)

        zero = np.zeros(Q.shape[0], dtype=Q.dtype)
        u0 = u_of(zero, zero)
        cols = [u_of(zero + 1.0, zero) - u0]
        if piece.nh == 3:
            cols.append(u_of(zero, zero + 1.0) - u0)
        return u0, np.stack(cols, axis=2)

    def bounds(self, Er_const):
        """Right-hand sides b (N, n_sides) of A u <= b at the points."""
        i = np.abs(self.e_idx) - 1
        shift = np.where(self.e_idx != 0, np.sign(self.e_idx) * Er_const[:, np.maximum(i, 0)], 0.0)
        return self.b - shift

    def solve(self, u0, U1, b, active=None, steps: int = 12):
        """(xi, active sides); with ``active`` given and complex data, one solve on it."""
        D, VW = self.piece.D, VIOLATION_WEIGHT
        AU1 = np.einsum("si,kil->ksl", self.A, U1)
        r0 = np.einsum("si,ki->ks", self.A, u0) - b  # side values at xi = 0
        H0 = np.einsum("kil,i,kim->klm", U1, D, U1)
        g0 = np.einsum("kil,i,ki->kl", U1, D, u0)
        fixed = active is not None and np.iscomplexobj(u0)
        act = np.zeros(r0.shape, dtype=bool) if active is None else active.copy()
        for _ in range(1 if fixed else steps):
            Aw = AU1 * act[:, :, None]
            H = H0 + VW * np.einsum("ksl,ksm->klm", Aw, Aw)
            g = g0 + VW * np.einsum("ksl,ks->kl", Aw, r0 * act)
            xi = -np.linalg.solve(H, g[..., None])[..., 0]
            if fixed:
                break
            viol = (r0 + np.einsum("ksl,kl->ks", AU1, xi)).real > 0
            if np.array_equal(viol, act):
                break
            act = viol
        s = r0 + np.einsum("ksl,kl->ks", AU1, xi)
        return xi, act, np.where(act, s, 0.0)


class _Direct:
    """Residuals of the direct problem and their exact Jacobian, batched over variable
    vectors (the complex-step directions) and evaluation points."""

    def __init__(self, kind, points, path, kin, r_S):
        self.kind = kind
        self.points = points
        self.path = path
        self.kin = kin
        self.r_S = r_S
        self.n_vars = path.n_params
        self.dist = [_Distribution(grp.piece) if kind == "dsp" else None for grp in points.groups]
        self.sets = [None] * len(points.groups)  # violated sides of the last evaluation
        # the path at fixed times is linear in its coefficients: precompute the bases
        self.bases = []
        for grp in points.groups:
            if kind == "ssp":
                self.bases.append([path.basis(grp.t, order) for order in range(3)])
            else:
                self.bases.append([path.basis(grp.t + dt, 0) for dt in (-TIME_STEP, 0.0, TIME_STEP)])

    def motion(self, C, g):
        """q, v, a, shapes (B, K, n), for path coefficients C (B, nj, K_modes)."""
        vals = [H + np.einsum("km,bjm->bkj", Phi, C) for H, Phi in self.bases[g]]
        if self.kind == "ssp":
            return tuple(vals)
        grp = self.points.groups[g]
        h = TIME_STEP
        B, K = C.shape[0], grp.t.size
        qs = [self.kin.q(np.tile(grp.t + dt, B), val.reshape(B * K, -1)).reshape(B, K, 7)
              for dt, val in zip((-h, 0.0, h), vals)]
        return qs[1], (qs[2] - qs[0]) / (2 * h), (qs[2] - 2 * qs[1] + qs[0]) / h**2

    def controls(self, g, kin, v, a, B):
        """u (N, nu), reactions (N, nr) and control-set violations (N, *) of the motion."""
        piece = self.points.groups[g].piece
        Q = piece.generalized_force(kin, v, a)
        r_const, dr_da, _ = piece.reaction_terms(kin, v)
        r = r_const + np.einsum("kri,ki->kr", dr_da, a)
        if piece.kind == "ssp":
            u = np.linalg.solve(piece.B_act, Q.T).T
            return u, r, self.violations(piece, u, r)
        dist = self.dist[g]
        u0, U1 = dist.affine(kin, Q)
        bnd = dist.bounds(r @ piece.E.T)
        if np.iscomplexobj(u0):
            xi, _, viol = dist.solve(u0, U1, bnd, np.tile(self.sets[g], (B, 1)))
        else:
            xi, act, viol = dist.solve(u0, U1, bnd, self.sets[g])
            if B == 1:
                self.sets[g] = act
        u = u0 + np.einsum("kil,kl->ki", U1, xi)
        return u, r - u[:, 6:8], viol

    @staticmethod
    def _sides(piece):
        """(values of, lower, upper, names) of the single support's control set."""
        return (((lambda u, r: r @ piece.E.T), piece.E_lo, piece.E_hi, piece.row_names[: piece.nE]),
                ((lambda u, r: u), piece.box_lo, piece.box_hi, piece.box_names))

    @classmethod
    def violations(cls, piece, u, r):
        """Violations (N, *) of the control set's finite sides (0 where satisfied)."""
        parts = []
        for val_of, lo, hi, _ in cls._sides(piece):
            val = val_of(u, r)
            fl, fh = np.isfinite(lo), np.isfinite(hi)
            below = lo[fl] - val[:, fl]
            above = val[:, fh] - hi[fh]
            parts += [np.where(below.real > 0, below, 0.0), np.where(above.real > 0, above, 0.0)]
        return np.concatenate(parts, axis=1)

    def violation_names(self, g):
        """Names of the columns of the violations of group g."""
        if self.dist[g] is not None:
            return self.dist[g].names
        names = []
        for _, lo, hi, nm in self._sides(self.points.groups[g].piece):
            names += [nm[i] for i in np.flatnonzero(np.isfinite(lo))]
            names += [nm[i] for i in np.flatnonzero(np.isfinite(hi))]
        return tuple(names)

    def group(self, V, g):
        """Motion, controls and residual blocks of group g for variable vectors V (B, n_vars)."""
        grp = self.points.groups[g]
        piece = grp.piece
        B, K = V.shape[0], grp.t.size
        C = V.reshape(B, self.path.nj, self.path.K)
        q, v, a = (z.reshape(B * K, -1) for z in self.motion(C, g))
        kin = piece.kinematics(q)
        u, r, viol = self.controls(g, kin, v, a, B)
        sw = np.tile(np.sqrt(grp.weights), B)[:, None]
        blocks = [sw * np.sqrt(piece.D) * u, sw * math.sqrt(VIOLATION_WEIGHT) * viol]
        for factor, pv, _ in piece.penalty_terms(kin, self.r_S, 0.0):
            blocks.append(sw * math.sqrt(factor) * pv)
        res = np.concatenate(blocks, axis=1).reshape(B, K, -1)
        return q, v, a, u, r, viol, res

    def residuals(self, x):
        return np.concatenate([self.group(x[None], g)[-1].ravel() for g in range(len(self.points.groups))])

    def jacobian(self, x):
        """Exact Jacobian (complex step, one batch per group: a direction per path
        coefficient; the distribution QPs keep the active sets of the last evaluation)."""
        h = COMPLEX_STEP
        n = self.n_vars
        blocks = []
        for g in range(len(self.points.groups)):
            V = np.tile(x.astype(complex), (n, 1))
            V[np.arange(n), np.arange(n)] += 1j * h
            d = self.group(V, g)[-1].imag / h  # (n, K, n_res_pt)
            blocks.append(d.reshape(n, -1).T)
        return np.vstack(blocks)


def warm_start(bip, pieces, breaks, t, spec_start: TransitionState, spec_end: TransitionState, r_S,
               heel_x=0.0, K=N_MODES, max_nfev=DIRECT_MAX_NFEV, heel_y=0.0) -> WarmStart:
    """The direct stage of a phase on the mesh t (phase time, s).

    Parameters
    ----------
    bip : BipModel
    pieces : list of Piece
        One (single support) or two (heel rocker, foot flat).
    breaks : sequence of float
        Piece boundaries (s), from 0 to the phase duration.
    t : ndarray, shape (m,)
        The phase mesh (:func:`bip_opt.pmp.phase_mesh`).
    spec_start, spec_end : TransitionState
        Boundary states.
    r_S : float
        Penalty factor of the state constraints in the direct problem.
    heel_x : float
        Front heel abscissa (m), double support.
    K : int
        Free modes per coordinate.
    max_nfev : int
        Function evaluations of ``least_squares``.
    """
    t0 = time.perf_counter()
    kind = pieces[0].kind
    T = breaks[-1]
    points = _Points(pieces, breaks, t)
    if kind == "ssp":
        path = PolyPath(spec_start.phase_q("ssp"), spec_start.phase_qdot("ssp"),
                        spec_end.phase_q("ssp"), spec_end.phase_qdot("ssp"), T, K)
        kin = None
    else:
        path = _dsp_path(bip, spec_start, spec_end, T, K)
        kin = DSPKinematics(bip, spec_start, breaks[1], heel_x, heel_y)
    prob = _Direct(kind, points, path, kin, r_S)
    sol = least_squares(prob.residuals, np.zeros(path.n_params), jac=prob.jacobian, method="trf",
                        x_scale="jac", max_nfev=max_nfev)
    prob.residuals(sol.x)  # the distribution sets of the solution
    return _sample(bip, prob, sol, t, t0)


def _dsp_path(bip, xt: TransitionState, xf: TransitionState, T, K):
    """Task-space path of a double support: (theta_1, theta_7, hip X, hip Y)."""
    P_t = bip.frame_positions(xt.theta, ["hip"])["hip"]
    P_f = bip.frame_positions(xf.theta, ["hip"])["hip"]
    V_t = point_velocity(bip, xt, "hip")
    V_f = point_velocity(bip, xf, "hip")
    y0 = [xt.theta[0], xt.theta[6], P_t[0], P_t[1]]
    v0 = [xt.theta_dot[0], xt.theta_dot[6], V_t[0], V_t[1]]
    y1 = [xf.theta[0], xf.theta[6], P_f[0], P_f[1]]
    v1 = [xf.theta_dot[0], xf.theta_dot[6], V_f[0], V_f[1]]
    return PolyPath(y0, v0, y1, v1, T, K)


def _sample(bip, prob: _Direct, sol, t, t0) -> WarmStart:
    """States, controls and costates of the direct solution at the mesh nodes."""
    m = t.size
    piece0 = prob.points.groups[0].piece
    n = piece0.n
    x = np.zeros((m, 2 * n))
    w_sum = np.zeros((m, 2 * n))
    count = np.zeros(m)
    U = np.zeros((m, 9))
    cost, vmax = 0.0, 0.0
    worst = {}
    for g, grp in enumerate(prob.points.groups):
        piece, sel = grp.piece, grp.nodes
        q, v, a, u, r, viol, _ = prob.group(sol.x[None], g)
        cost += 0.5 * float(np.sum(grp.weights * np.einsum("ku,u,ku->k", u, piece.D, u)))
        vmax = max(vmax, float(viol.max(initial=0.0)))
        for name, col in zip(prob.violation_names(g), viol.T):
            j = int(np.argmax(col))
            if col[j] > 1e-6 and col[j] > worst.get(name, (0.0, 0.0))[0]:
                worst[name] = (float(col[j]), float(grp.t[j]))
        q, v, u = q[0::2], v[0::2], u[0::2]  # the mesh nodes
        kin = piece.kinematics(q)
        p = np.einsum("kij,kj->ki", kin.M, v)
        xg = np.concatenate([q, p], axis=1)
        x[sel] = xg
        U[sel, : piece.nu] = u
        # costates: stationarity, then the w_p row of the adjoint
        st = piece.node_data(np.concatenate([xg, np.zeros_like(xg)], axis=1))
        Bstar = st.Bstar
        wp = np.array([np.linalg.lstsq(Bstar[k].T, piece.D * u[k], rcond=None)[0] for k in range(sel.size)])
        wpd = CubicSpline(t[sel], wp, axis=0)(t[sel], 1)
        wq = np.einsum("kij,kj->ki", kin.M, np.einsum("kij,kj->ki", st.v_q, wp) - wpd)
        w_sum[sel] += np.concatenate([wq, wp], axis=1)
        count[sel] += 1
    w = w_sum / count[:, None]
    violations = sorted(((n, v, tt) for n, (v, tt) in worst.items()), key=lambda e: -e[1])
    return WarmStart(t, x, w, U, cost, float(sol.cost), bool(sol.success), str(sol.message), int(sol.nfev),
                     time.perf_counter() - t0, vmax, violations)
