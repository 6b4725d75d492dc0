"""Direct warm start of a phase: the first stage of the solver (docs/ocp.md).

The paper starts its finite-difference stage from a shooting solution of the
unpenalized problem.  Here the first stage is a direct method on the same criterion
and control set:

1. the motion is a polynomial in time that meets the boundary states exactly (cubic
   Hermite part) plus K free modes s^2 (1 - s)^2 P_k(2 s - 1) per coordinate;
   single support: the six joint angles; double support: the rear-foot angle, the
   trunk angle and the hip position, with the front foot prescribed (rotating about
   its heel during the heel rocker, then flat) and the two legs by inverse kinematics,
   so the closure holds exactly;
2. the controls follow from inverse dynamics: in single support tau = B^-1 (M qddot +
   C qdot + G); in double support the force distribution at given q(t) is the
   ProxSuite QP min 1/2 u^T D u s.t. B* u = M qddot + C qdot + G and the contact rows;
3. the modes minimize 1/2 int u^T D u + r_S psi_S plus an exterior penalty on any
   violation of the control set (scipy.optimize.least_squares);
4. costates from stationarity B*^T w_p = D u (least squares in double support) and
   the adjoint row of w_p: w_q = M (A w_p - dw_p/dt), A = dqdot/dq, dw_p/dt from a
   cubic spline.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.polynomial import legendre as npleg
from numpy.polynomial import polynomial as P
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from .control import PointwiseQP, QPFailure
from .gait.transitions import TransitionState, _two_link, bip_len, point_velocity

VIOLATION_WEIGHT = 1e4  # N^-2 ... residual weight of control-set violations (per N, N m)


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
        # P_k(2 s - 1)
        comp = np.zeros(1)
        for j, a in enumerate(leg):
            comp = P.polyadd(comp, a * P.polypow([-1, 2], j))
        out.append(P.polymul(bump, comp))
    deg = max(len(c) for c in out)
    return np.array([np.pad(c, (0, deg - len(c))) for c in out])


class PolyPath:
    """Coordinates y_j(s) = Hermite_j(s) + sum_k c_jk mode_k(s), s = t / T."""

    def __init__(self, y0, v0, y1, v1, T, K):
        self.T = float(T)
        self.K = K
        self.nj = len(y0)
        self.H = np.array([_hermite_coeffs(a, b * T, c, d * T) for a, b, c, d in zip(y0, v0, y1, v1)])
        self.M = _mode_coeffs(K) if K else np.zeros((0, 1))

    def coeffs(self, c):
        c = np.asarray(c).reshape(self.nj, self.K)
        deg = max(self.H.shape[1], self.M.shape[1])
        out = np.zeros((self.nj, deg))
        out[:, : self.H.shape[1]] += self.H
        if self.K:
            out[:, : self.M.shape[1]] += c @ self.M
        return out

    def eval(self, c, t, order=0):
        """d^order y / dt^order at times t (shape (len(t), nj))."""
        C = self.coeffs(c)
        s = np.asarray(t) / self.T
        out = []
        for row in C:
            d = P.polyder(row, order) if order else row
            out.append(P.polyval(s, d) / self.T**order)
        return np.array(out).T


@dataclass
class WarmStart:
    """Result of the direct stage on a phase.

    Attributes
    ----------
    t : ndarray, shape (m,)
        s.
    x : ndarray, shape (m, 2 nq)
    u : ndarray, shape (m, nu)
    w : ndarray, shape (m, 2 nq)
        Estimated costates.
    cost : float
        1/2 int u^T D u dt (J), the criterion without penalties.
    success : bool
    message : str
    nfev : int
    seconds : float
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    w: np.ndarray
    cost: float
    success: bool
    message: str
    nfev: int
    seconds: float
    max_violation: float = 0.0


class _Evaluator:
    """Inverse dynamics and control-set violations along a path, for one subphase."""

    def __init__(self, sp, r_S):
        self.sp = sp
        self.r_S = r_S
        nu = sp.nu
        n_eq = sp.n
        self.qp = PointwiseQP(nu, sp.n_in + n_eq, sp.D, box_lower=sp.box_lo, box_upper=sp.box_hi,
                              polish=False, max_iter=200, warm_start=False)  # deterministic residuals
        self.pin_phase = sp.dyn.phase.model.createData()
        self.pin_full = sp.bip.full.createData()
        self.cdata = sp.closure.create_data() if sp.closure is not None else None

    def controls(self, q, qd, qdd):
        """u (nu,), control-set violations (>= 0), x and the penalty, at one node.

        Inverse dynamics by Pinocchio's RNEA in joint coordinates; the ground reactions
        follow from the motion (momentum balance), affine in lambda in double support.
        """
        sp = self.sp
        ph = sp.dyn.phase
        bip = sp.bip
        phi, v, a = ph.S_inv @ (q - ph.offset), ph.S_inv @ qd, ph.S_inv @ qdd
        tau_phi = pin.rnea(ph.model, self.pin_phase, phi, v, a)
        if sp.kind == "ssp":
            phi_f = np.concatenate([[bip.theta1_flat], phi])
            v_f, a_f = np.concatenate([[0.0], v]), np.concatenate([[0.0], a])
        else:
            phi_f, v_f, a_f = phi, v, a
        full = bip.full
        pin.centerOfMass(full, self.pin_full, phi_f, v_f, a_f)
        F = bip.total_mass * (self.pin_full.acom[0][[0, 2]] + np.array([0.0, bip.gravity]))
        nu = sp.nu
        if sp.kind == "ssp":
            u = tau_phi.copy()  # B_phi = I
            Mz = pin.rnea(full, self.pin_full, phi_f, v_f, a_f)[0]
            ell = bip.foot.sole_length
            r0 = np.array([F[0], -Mz / ell, F[1] + Mz / ell])
            R = np.zeros((3, nu))
        else:
            cd = self.cdata
            sp.closure.calc(cd, q)
            # B_phi tau + S^T Phi^T lambda = rnea  <=>  B* u = S^-T rnea (paper coordinates)
            Bstar = np.hstack([ph.B, cd.Phi.T])
            Q = ph.S_inv.T @ tau_phi
            r0 = F
            R = np.zeros((2, nu))
            R[0, 6] = R[1, 7] = -1.0
            A, lo, hi = sp.rows(r0, R)
            try:
                u = self.qp.solve(np.zeros(nu), np.vstack([A, Bstar]),
                                  np.concatenate([lo, Q]), np.concatenate([hi, Q])).u
            except QPFailure:
                # infeasible: weighted least-norm distribution, violations penalized below
                Dh = 1.0 / np.sqrt(sp.D)
                u = Dh * np.linalg.lstsq(Bstar * Dh, Q, rcond=None)[0]
        A, lo, hi = sp.rows(r0, R)
        Au = A @ u
        viol = np.concatenate([
            np.maximum(0, lo - Au), np.maximum(0, Au - hi),
            np.maximum(0, sp.box_lo - u), np.maximum(0, u - sp.box_hi),
        ])
        viol[~np.isfinite(viol)] = 0.0
        pen, _, _ = sp.pen.calc(sp.pdata, q, self.r_S, 0.0)
        return u, viol, pen

    def state(self, q, qd):
        sp = self.sp
        return np.concatenate([q, sp.dyn.momentum(sp.ddata, q, qd)])


def _gauss(n):
    s, w = npleg.leggauss(n)
    return 0.5 * (s + 1), 0.5 * w


def ssp_warm_start(sp, xi: TransitionState, xt: TransitionState, T, r_S, K=5, n_gauss=30,
                   n_out=41) -> WarmStart:
    """Direct stage of a single support from x^i to x^t (duration T s)."""
    t0 = time.perf_counter()
    path = PolyPath(xi.phase_q("ssp"), xi.phase_qdot("ssp"), xt.phase_q("ssp"), xt.phase_qdot("ssp"), T, K)
    ev = _Evaluator(sp, r_S)
    sg, wg = _gauss(n_gauss)
    tg = sg * T
    sqrtD = np.sqrt(sp.D)

    def residuals(c):
        q, qd, qdd = (path.eval(c, tg, k) for k in range(3))
        res = []
        for j in range(len(tg)):
            u, viol, pen = ev.controls(q[j], qd[j], qdd[j])
            sw = math.sqrt(wg[j] * T)
            res.append(sw * sqrtD * u)
            res.append(sw * math.sqrt(VIOLATION_WEIGHT) * viol)
            res.append([sw * math.sqrt(2 * pen)])
        return np.concatenate(res)

    sol = least_squares(residuals, np.zeros(6 * K), method="trf", x_scale=0.1, max_nfev=200)
    return _finish(sp, path, sol.x, n_out, sol, t0)


def dsp_paths(bip, xt: TransitionState, xf: TransitionState, T, K):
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


class DSPKinematics:
    """Joint angles of a double support from (theta_1, theta_7, hip) and the front foot."""

    def __init__(self, bip, xt: TransitionState, eps, heel_x):
        self.bip = bip
        self.eps = eps
        self.th6_0 = xt.theta[5]
        self.w6_0 = xt.theta_dot[5]
        self.th6_flat = bip.theta6_flat
        self.heel = np.array([heel_x, 0.0])
        self.l2, self.l3 = bip_len(bip, "j3_knee_rear"), bip_len(bip, "j7_hip_rear")
        self.l4, self.l5 = bip_len(bip, "j5_knee_front"), bip_len(bip, "j6_ankle_front")

    def theta6(self, t):
        """Front-foot angle: quintic to flat over [0, eps] (rate w6_0 -> 0), then flat."""
        e = self.eps
        s = min(max(t / e, 0.0), 1.0)
        d = self.th6_0 - self.th6_flat
        # y(s) with y(0) = d, y'(0) = w6_0 e, y(1) = y'(1) = y''(1) = 0, y''(0) = 0
        v = self.w6_0 * e
        a3 = -10 * d - 6 * v
        a4 = 15 * d + 8 * v
        a5 = -6 * d - 3 * v
        return self.th6_flat + d + v * s + a3 * s**3 + a4 * s**4 + a5 * s**5

    def q(self, t, task):
        th1, th7, hx, hy = task
        f = self.bip.foot
        hip = np.array([hx, hy])
        ankle_r = f.tip_to_ankle * np.array([math.cos(th1), math.sin(th1)])
        a2, a3 = _two_link(ankle_r, hip, self.l2, self.l3, -1.0, "double support warm start", "hip")
        th6 = self.theta6(t)
        ankle_f = self.heel - f.heel_to_ankle * np.array([math.cos(th6), math.sin(th6)])
        a4, a5 = _two_link(hip, ankle_f, self.l4, self.l5, +1.0, "double support warm start", "hip")
        return np.array([th1, a2, a3, a4, a5, th6, th7])


def dsp_warm_start(sp_heel, sp_flat, bip, xt, xf, T, eps, heel_x, r_S, K=5, n_gauss=30,
                   n_out=41) -> WarmStart:
    """Direct stage of a double support from x^t to x^f (duration T s, rocker eps s)."""
    t0 = time.perf_counter()
    path = dsp_paths(bip, xt, xf, T, K)
    kin = DSPKinematics(bip, xt, eps, heel_x)
    evs = (_Evaluator(sp_heel, r_S), _Evaluator(sp_flat, r_S))
    # quadrature on each piece so that the kink of theta_6'' at eps is a node boundary
    sa, wa = _gauss(max(6, n_gauss // 3))
    sb, wb = _gauss(n_gauss)
    tg = np.concatenate([sa * eps, eps + sb * (T - eps)])
    wg = np.concatenate([wa * eps, wb * (T - eps)])
    piece = np.concatenate([np.zeros(len(sa), int), np.ones(len(sb), int)])
    sqrtDs = [np.sqrt(sp_heel.D), np.sqrt(sp_flat.D)]
    h = 1e-4

    def joint_path(c, t):
        tasks = path.eval(c, np.array([t - h, t, t + h]))
        qs = [kin.q(tt, tk) for tt, tk in zip((t - h, t, t + h), tasks)]
        return qs[1], (qs[2] - qs[0]) / (2 * h), (qs[2] - 2 * qs[1] + qs[0]) / h**2

    def residuals(c):
        res = []
        for j, t in enumerate(tg):
            try:
                q, qd, qdd = joint_path(c, t)
            except Exception:
                return np.full(n_res, 1e6)
            u, viol, pen = evs[piece[j]].controls(q, qd, qdd)
            sw = math.sqrt(wg[j])
            res.append(sw * sqrtDs[piece[j]] * u)
            if piece[j] == 0:
                res.append([0.0])  # same length for both pieces
            res.append(sw * math.sqrt(VIOLATION_WEIGHT) * viol)
            res.append([sw * math.sqrt(2 * pen)])
        return np.concatenate(res)

    n_res = 0
    n_res = residuals(np.zeros(4 * K)).size
    sol = least_squares(residuals, np.zeros(4 * K), method="trf", x_scale=0.05, max_nfev=200)
    return _finish_dsp(sp_heel, sp_flat, kin, joint_path, sol, T, eps, n_out, evs, t0)


def _costates(sp, t, x, u):
    """w from stationarity and the adjoint row of w_p (see module docstring)."""
    n = sp.n
    dd = sp.ddata
    wp = np.zeros((len(t), n))
    A = np.zeros((len(t), n, n))
    M = np.zeros((len(t), n, n))
    for j in range(len(t)):
        sp.dyn.calc_diff(dd, x[j], u[j])
        Bstar = dd.df_du[n:]
        wp[j] = np.linalg.lstsq(Bstar.T, sp.D * u[j], rcond=None)[0]
        A[j] = dd.dqdot_dq
        M[j] = dd.M
    wpd = CubicSpline(t, wp, axis=0)(t, 1)
    wq = np.einsum("kij,kj->ki", M, np.einsum("kij,kj->ki", A, wp) - wpd)
    return np.concatenate([wq, wp], axis=1)


def _cost(t, u, D):
    return 0.5 * float(np.trapezoid(np.einsum("ki,i,ki->k", u, D, u), t))


def _finish(sp, path, c, n_out, sol, t0):
    T = path.T
    t = np.linspace(0.0, T, n_out)
    q, qd, qdd = (path.eval(c, t, k) for k in range(3))
    ev = _Evaluator(sp, 0.0)
    us, xs, vmax = [], [], 0.0
    for j in range(n_out):
        u, viol, _ = ev.controls(q[j], qd[j], qdd[j])
        us.append(u)
        xs.append(ev.state(q[j], qd[j]))
        vmax = max(vmax, float(viol.max(initial=0.0)))
    u, x = np.array(us), np.array(xs)
    w = _costates(sp, t, x, u)
    return WarmStart(t, x, u, w, _cost(t, u, sp.D), bool(sol.success), str(sol.message), int(sol.nfev),
                     time.perf_counter() - t0, vmax)


def _finish_dsp(sp_heel, sp_flat, kin, joint_path, sol, T, eps, n_out, evs, t0):
    """Warm start sampled on the two pieces' meshes (same s grid on each)."""
    s = np.linspace(0.0, 1.0, n_out)
    out = []
    for k, (sp, ta, dur) in enumerate(((sp_heel, 0.0, eps), (sp_flat, eps, T - eps))):
        t = ta + s * dur
        # at the switch the heel piece ends just before eps, the flat piece starts at eps
        t_eval = t.copy()
        if k == 0:
            t_eval[-1] = np.nextafter(eps, -np.inf)
        us, xs, vmax = [], [], 0.0
        for tt in t_eval:
            q, qd, qdd = joint_path(sol.x, tt)
            u, viol, _ = evs[k].controls(q, qd, qdd)
            us.append(u)
            xs.append(evs[k].state(q, qd))
            vmax = max(vmax, float(viol.max(initial=0.0)))
        u, x = np.array(us), np.array(xs)
        w = _costates(sp, t, x, u)
        out.append((t, x, u, w, _cost(t, u, sp.D), vmax))
    return [
        WarmStart(t, x, u, w, c, bool(sol.success), str(sol.message), int(sol.nfev), time.perf_counter() - t0, v)
        for (t, x, u, w, c, v) in out
    ]
