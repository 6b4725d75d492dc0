"""The optimal-control problem of a phase and its maximum-principle system, Sections 5-6.

A phase is made of smooth pieces (:class:`Subphase`): the single support, or the
double support's heel rocker [t^t, t^t + eps] (closure C1, C2, contact (32)) and
foot-flat part (C1..C3, contact (33)).  At a node, with state x = (q, p) and costate
w = (w_q, w_p):

* the control is u* = argmax_{u in U(t, x)} H(x, u, w), a ProxSuite QP
  (:class:`bip_opt.control.PointwiseQP`): torque box (28), front-foot polytope
  (32)-(33), and the rear/stance-foot reactions r(x, u) = r0(x) + R(x) u kept
  unilateral (N >= N_min) and non-sliding (|T| <= f N);
* xdot = F(x, u*) and the adjoint
      wdot = -(dF/dx)^T w + dL/dx + (dc/dx)^T mu,
  L = 1/2 u^T D u + r_S psi_S + r_h psi_h, mu the QP multipliers in the form
  "maximize H s.t. c(x, u) <= 0".  Only the reaction rows depend on x; their term is
  d/dx [rho^T r(x, u*)] with rho = E^T z (E: the rows' combination of reactions), a
  central difference of the exact reaction map (docs/ocp.md gives its accuracy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .constraints import BellCurve, Closure, ReactionMap, StatePenalty
from .control import PointwiseQP, QPFailure, kkt_residual
from .dynamics import HamiltonianDynamics
from .model import BipModel

INF = np.inf
RHO_L1 = 1e6  # exact-penalty weight of the elastic reaction rows (per N)
SLACK_QUADRATIC = 1e-6  # keeps the QP Hessian positive definite


@dataclass
class NodeOutput:
    """What a node evaluation gives besides ydot (for diagnostics and output files)."""

    u: np.ndarray
    z_rows: np.ndarray
    z_box: np.ndarray
    reactions: np.ndarray
    penalty: float
    hamiltonian: float
    slack: float  # largest elastic slack of the reaction rows (N); 0 at a true solution


class Subphase:
    """One smooth piece of a phase, with its pointwise QP and adjoint.

    Parameters
    ----------
    bip : BipModel
    kind : {"ssp", "dsp"}
    cfg : dict
        Gait configuration (:mod:`bip_opt.gait.config`).
    nh : int
        Closure size in double support (2 heel rocker, 3 foot flat).
    heel_x : float
        Assigned abscissa of the front heel (m), double support.
    curves : sequence of BellCurve
        Clearance curves for the swing foot, single support.
    """

    def __init__(self, bip: BipModel, kind: str, cfg: dict, *, nh: int = 3, heel_x: float = 0.0,
                 curves=(), name: str = ""):
        self.bip = bip
        self.kind = kind
        self.name = name or kind
        closure = Closure(bip, heel_x, nh) if kind == "dsp" else None
        self.closure = closure
        self.dyn = HamiltonianDynamics(bip, kind, closure)
        self.react = ReactionMap(self.dyn)
        self.n = self.dyn.nq
        self.nx = self.dyn.nx
        self.ny = 2 * self.nx
        self.nu = self.dyn.nu
        self.nh = 0 if closure is None else nh
        w = cfg["weights"]
        self.D = np.array([w["D_tau"]] * 6 + [w["D_lambda"]] * self.nh)
        g = cfg["gait"]
        self.f = g["friction_coefficient"]
        self.n_min = g["min_normal_force_N"]
        lim = cfg["limits"]
        tmax = lim["torque_Nm"]
        box_lo = np.full(self.nu, -INF)
        box_hi = np.full(self.nu, INF)
        box_lo[:6], box_hi[:6] = -tmax, tmax
        ell = bip.foot.sole_length
        f, nmin = self.f, self.n_min
        # reaction rows: E r in [lo, hi]
        if kind == "ssp":  # r = (T_AB1, N_A1, N_B1)
            E = [[0, 1, 0], [0, 0, 1], [1, -f, -f], [-1, -f, -f]]
            E_lo, E_hi = [nmin, nmin, -INF, -INF], [INF, INF, 0.0, 0.0]
        else:  # r = (T_B1, N_B1)
            E = [[0, 1], [1, -f], [-1, -f]]
            E_lo, E_hi = [nmin, -INF, -INF], [INF, 0.0, 0.0]
        self.E = np.array(E, dtype=float)
        self.E_lo, self.E_hi = np.array(E_lo), np.array(E_hi)
        # constant rows on u (front foot, eqs 32-33)
        A_c, lo_c, hi_c = [], [], []
        if kind == "dsp":
            e = np.eye(self.nu)
            A_c += [e[6] - f * e[7], -e[6] - f * e[7]]
            lo_c += [-INF, -INF]
            hi_c += [0.0, 0.0]
            if nh == 2:
                box_lo[7] = nmin  # N_A6 = lambda_2
            else:
                box_lo[8] = ell * nmin  # N_B6 = lambda_3 / l
                A_c.append(e[7] - e[8] / ell)  # N_A6 = lambda_2 - lambda_3 / l
                lo_c.append(nmin)
                hi_c.append(INF)
        self.A_c = np.array(A_c).reshape(-1, self.nu)
        self.lo_c, self.hi_c = np.array(lo_c), np.array(hi_c)
        self.n_in = self.E.shape[0] + self.A_c.shape[0]
        self.box_lo, self.box_hi = box_lo, box_hi
        # Elastic reaction rows: E r + s >= lo (or - s <= hi), s >= 0, cost RHO_L1 s.  The
        # exact L1 penalty leaves the QP's solution unchanged wherever the rows can be met
        # with multipliers below RHO_L1, and keeps it defined at the states a Newton
        # iterate visits where they cannot; a converged phase must have s = 0 everywhere.
        nE = self.E.shape[0]
        self.nE = nE
        self.slack_sign = np.where(np.isfinite(self.E_lo), 1.0, -1.0)
        D_ext = np.concatenate([self.D, np.full(nE, SLACK_QUADRATIC)])
        self.qp = PointwiseQP(self.nu + nE, self.n_in, D_ext,
                              box_lower=np.concatenate([box_lo, np.zeros(nE)]),
                              box_upper=np.concatenate([box_hi, np.full(nE, INF)]),
                              polish=False)
        bounds = {
            1: (0.0, math.radians(lim["rear_knee_max_deg"])),
            4: (math.radians(lim["front_knee_min_deg"]), 0.0),
            5: (-bip.foot.gamma, 0.0),
        }
        wts = cfg["weights"]
        units = {
            "joint": math.radians(wts["joint_unit_deg"]),
            "clearance": 1e-3 * wts["clearance_unit_mm"],
            "closure": 1e-3 * wts["closure_unit_mm"],
        }
        points = ["A6", "B6"] + (["M6"] if cfg["clearance"]["mid_sole"] else []) if curves else []
        self.pen = StatePenalty(bip, kind, bounds, curves, points, closure, units)
        self.ddata = self.dyn.create_data()
        self.ddata_fd = self.dyn.create_data()
        self.rdata = self.react.create_data()
        self.rdata_fd = self.react.create_data()
        self.pdata = self.pen.create_data()

    # --- pieces ------------------------------------------------------------------------
    def rows(self, r0: np.ndarray, R: np.ndarray):
        """General QP rows at a node: A (n_in, nu), lower, upper."""
        A = np.vstack([self.E @ R, self.A_c])
        shift = self.E @ r0
        lower = np.concatenate([self.E_lo - shift, self.lo_c])
        upper = np.concatenate([self.E_hi - shift, self.hi_c])
        return A, lower, upper

    def reactions(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Rear/stance reactions r(x, u) (N), recomputed from scratch."""
        return self.react.value(self.rdata_fd, x, u)

    def _mixed_term(self, x, u, rho, h0=1e-6):
        """d/dx [rho^T r(x, u)] at fixed u by central differences (N m per unit of x)."""
        g = np.zeros(self.nx)
        for k in range(self.nx):
            h = h0 * (1.0 + abs(x[k]))
            e = np.zeros(self.nx)
            e[k] = h
            g[k] = rho @ (self.reactions(x + e, u) - self.reactions(x - e, u)) / (2 * h)
        return g

    def qp_data(self, x: np.ndarray, w: np.ndarray):
        """The pointwise QP at (x, w), elastic slacks included; fills the dynamics data at u = 0.

        Returns
        -------
        g : ndarray, shape (nu + nE,)
            Linear term (B*(x)^T w_p, then -RHO_L1 for the slacks).
        A, lower, upper : ndarray, shapes (n_in, nu + nE), (n_in,), (n_in,)
        r0, R : ndarray
            The reaction map at x.
        """
        dd = self.ddata
        self.dyn.calc_diff(dd, x, np.zeros(self.nu))
        r0, R = self.react.calc_from_dynamics(self.rdata, dd, x)
        g = np.concatenate([dd.df_du.T @ w, np.full(self.nE, -RHO_L1)])
        A, lo, hi = self.rows(r0, R)
        A_ext = np.zeros((self.n_in, self.nu + self.nE))
        A_ext[:, : self.nu] = A
        A_ext[np.arange(self.nE), self.nu + np.arange(self.nE)] = self.slack_sign
        return g, A_ext, lo, hi, r0, R

    def control(self, x: np.ndarray, w: np.ndarray):
        """u* (with the slacks) and the QP result at (x, w); fills the dynamics data at u = 0."""
        g, A_ext, lo, hi, r0, R = self.qp_data(x, w)
        try:
            res = self.qp.solve(g, A_ext, lo, hi)
        except QPFailure:
            # the solver restarted cold; one more try before giving up on this node
            res = self.qp.solve(g, A_ext, lo, hi)
        return res, r0, R

    def kkt_residual(self, x: np.ndarray, w: np.ndarray) -> float:
        """Scaled KKT residual of the pointwise QP's solution at (x, w) (control.kkt_residual)."""
        res, _, _ = self.control(x, w)
        g, A_ext, lo, hi, _, _ = self.qp_data(x, w)
        q = self.qp
        return kkt_residual(q.D, g, A_ext, lo, hi, q.box_lower, q.box_upper, res)

    def node(self, y: np.ndarray, r_S: float, r_h: float, out: bool = False):
        """ydot = (F(x, u*), wdot) at one node; with ``out`` also a NodeOutput."""
        n, nx = self.n, self.nx
        x, w = y[:nx], y[nx:]
        res, r0, R = self.control(x, w)
        u = res.u[: self.nu]
        slack = res.u[self.nu:]
        dd = self.ddata
        f = dd.f + dd.df_du @ u
        Fx = dd.df_dx
        if self.closure is not None:
            Fx = Fx.copy()
            Fx[n:, :n] += self.closure.dPhiT_lambda_dq(dd.closure, u[6:])
        pval, pgrad, _ = self.pen.calc(self.pdata, x[:n], r_S, r_h)
        wdot = -Fx.T @ w
        wdot[:n] += pgrad
        nE = self.E.shape[0]
        rho = self.E.T @ res.z_rows[:nE]
        if np.any(rho != 0.0):
            wdot += self._mixed_term(x, u, rho)
        ydot = np.concatenate([f, wdot])
        if not out:
            return ydot
        H = float(w @ f - 0.5 * u @ (self.D * u) - pval)
        return ydot, NodeOutput(u.copy(), res.z_rows.copy(), res.z_box[: self.nu].copy(), r0 + R @ u,
                                pval, H, float(slack.max(initial=0.0)))

    def rhs(self, Y: np.ndarray, r_S: float, r_h: float) -> np.ndarray:
        """Vectorized node evaluation: Y (ny, m) -> Ydot (ny, m) (per second).

        A node whose pointwise QP cannot be solved (a Newton trial far from any
        solution) gets NaN, which the BVP solvers treat as a rejected step.
        """
        out = np.empty_like(Y)
        for k in range(Y.shape[1]):
            try:
                out[:, k] = self.node(Y[:, k], r_S, r_h)
            except QPFailure:
                out[:, k] = np.nan
        return out

    def outputs(self, Y: np.ndarray, r_S: float, r_h: float):
        """NodeOutputs at the columns of Y."""
        return [self.node(Y[:, k], r_S, r_h, out=True)[1] for k in range(Y.shape[1])]


def clearance_curves(cfg: dict, bip: BipModel):
    """Bell curve between the toe-off tip B6^i (-L) and the heel-touch heel A6^t (L - l)."""
    L = cfg["gait"]["step_length_m"]
    h = cfg["clearance"]["height_m"]
    if h <= 0:
        return []
    return [BellCurve(-L, L - bip.foot.sole_length, h)]


class PhaseBVP:
    """The two-point (or, with the heel-rocker switch, stacked multipoint) BVP of a phase.

    Time is normalized on each piece: s in [0, 1], t = t_k + s T_k; the unknown is the
    stack of the pieces' y = (x, w), with x fixed at both phase ends and y continuous
    at the switch.  ny = 4 nq per piece (24 in SSP, 2 x 28 in DSP).

    Parameters
    ----------
    pieces : list of (Subphase, duration in s)
    x0, x1 : ndarray, shape (2 nq,)
        Phase end states.
    """

    def __init__(self, pieces, x0, x1):
        self.pieces = pieces
        self.x0, self.x1 = np.asarray(x0, float), np.asarray(x1, float)
        self.ny1 = pieces[0][0].ny
        self.ny = self.ny1 * len(pieces)
        self.nx = pieces[0][0].nx
        self.r_S = 0.0
        self.r_h = 0.0
        # homotopy term 1/2 kappa |x - x_ref(s)|^2_W added to L (see set_tracking)
        self.kappa = 0.0
        self.x_ref = None
        self.W = None

    def set_tracking(self, x_ref, W):
        """Reference states for the tracking homotopy.

        Parameters
        ----------
        x_ref : list of callables
            One per piece, s -> x_ref (nx, len(s)).
        W : ndarray, shape (nx,)
            Weights (1 / unit^2) of the state components.
        """
        self.x_ref = x_ref
        self.W = np.asarray(W, float)

    def piece_fun(self, k, s, Yk):
        """dy/ds of piece k at normalized times s; Yk (ny1, m)."""
        sp, T = self.pieces[k]
        out = T * sp.rhs(Yk, self.r_S, self.r_h)
        if self.kappa > 0.0:
            nx = self.nx
            out[nx:] += T * self.kappa * self.W[:, None] * (Yk[:nx] - self.x_ref[k](s))
        return out

    def fun(self, s, Y):
        out = np.empty_like(Y)
        for k in range(len(self.pieces)):
            sl = slice(k * self.ny1, (k + 1) * self.ny1)
            out[sl] = self.piece_fun(k, s, Y[sl])
        return out

    def jac(self, s, Y, h0=1e-6):
        """Forward-difference Jacobian of ``fun`` (ny, ny, m), piece-block-diagonal."""
        m = Y.shape[1]
        J = np.zeros((self.ny, self.ny, m))
        F0 = self.fun(s, Y)
        for k in range(len(self.pieces)):
            sl = slice(k * self.ny1, (k + 1) * self.ny1)
            Yk = Y[sl]
            for i in range(self.ny1):
                h = h0 * (1.0 + np.abs(Yk[i]))
                Yp = Yk.copy()
                Yp[i] += h
                J[sl, k * self.ny1 + i] = (self.piece_fun(k, s, Yp) - F0[sl]) / h
        return J

    def bc(self, ya, yb):
        nx, ny1 = self.nx, self.ny1
        res = [ya[:nx] - self.x0]
        for k in range(len(self.pieces) - 1):
            res.append(yb[k * ny1:(k + 1) * ny1] - ya[(k + 1) * ny1:(k + 2) * ny1])
        res.append(yb[-ny1:-ny1 + nx] - self.x1)
        return np.concatenate(res)

    def bc_jac(self, ya, yb):
        nx, ny1, ny = self.nx, self.ny1, self.ny
        Ja = np.zeros((ny, ny))
        Jb = np.zeros((ny, ny))
        Ja[:nx, :nx] = np.eye(nx)
        row = nx
        for k in range(len(self.pieces) - 1):
            Jb[row:row + ny1, k * ny1:(k + 1) * ny1] = np.eye(ny1)
            Ja[row:row + ny1, (k + 1) * ny1:(k + 2) * ny1] = -np.eye(ny1)
            row += ny1
        Jb[row:row + nx, ny - ny1:ny - ny1 + nx] = np.eye(nx)
        return Ja, Jb


__all__ = ["Subphase", "PhaseBVP", "NodeOutput", "clearance_curves", "QPFailure"]
