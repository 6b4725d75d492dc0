"""An independent feasibility check of a double support: can any motion meet its rows?

A second transcription of the double support, sharing nothing with the solver's
expressions (bip_opt.planar, bip_opt.gait.nlp, CasADi, IPOPT) but the configuration's
numbers and the transition states:

* dynamics by Pinocchio's RNEA on the seven-joint chain rooted at the rear tip B1, in
  Pinocchio's joint angles phi, with the accelerations as unknowns:
  ``rnea(phi, phidot, a) = B tau + J_A6^T (lambda_1, lambda_2) + dtheta6/dphi lambda_3``,
  j1 unactuated;
* the front foot held by Pinocchio's classical acceleration of A6 at every node (and the
  sole's angular acceleration once flat), its angle and rate set where it lands flat;
  the heel's drift from its place is reported;
* trapezoidal collocation of (phi, phidot) on a uniform mesh per piece, the switch node
  with its controls on both sides;
* the rows the NLP's verdict names: every normal force >= gait.min_normal_force_N, the
  friction cones, the torque box (|tau| <= limits.torque_Nm); the rear reaction from the
  robot's momentum (Pinocchio's centre-of-mass acceleration);
* solved by SciPy's SLSQP (a sequential least-squares QP, not an interior point) with
  finite-difference Jacobians, node by node, from the cubic interpolation of the end
  states, minimizing 1e-6 of the controls' squares (a feasibility problem).

``check(bip, cfg)`` returns the solver's status and the largest violation of the
equality and inequality rows at its end.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
from scipy.optimize import minimize

from bip_opt.gait.sequence import cyclic_step_specs


class DSPCheck:
    """The transcription of one double support (see the module docstring)."""

    def __init__(self, bip, cfg, n_rocker: int = 5, n_flat: int = 12, closure_level: str = "acceleration"):
        if closure_level not in ("acceleration", "position"):
            raise ValueError(f"closure_level must be 'acceleration' or 'position', got {closure_level!r}")
        self.closure_level = closure_level
        spec = cyclic_step_specs(bip, cfg)[0]
        self.bip, self.cfg = bip, cfg
        self.model = bip.full
        self.data = self.model.createData()
        self.fid = self.model.getFrameId("A6")
        self.S6 = np.array(bip.dsp.S[5])  # dtheta6/dphi
        self.B = np.array(bip.dsp.B_phi)
        self.heel_x = spec.heel_x
        self.theta6_flat = bip.theta6_flat
        self.ell = bip.foot.sole_length
        g = cfg.gait
        self.mu, self.nmin, self.tmax = g.friction_coefficient, g.min_normal_force_N, cfg.limits.torque_Nm
        self.mass, self.g = bip.total_mass, bip.gravity
        eps, T = spec.heel_rocker, spec.duration
        self.t = np.concatenate([np.linspace(0, eps, n_rocker + 1), np.linspace(eps, T, n_flat + 1)[1:]])
        self.n_nodes = self.t.size
        self.k_switch = n_rocker
        # controls (a 7, tau 6, lambda 3) per node, twice at the switch (left: rocker, right: flat)
        self.n_ctrl = self.n_nodes + 1
        ph = bip.dsp
        self.x0 = np.concatenate([ph.phi_from_theta(spec.start.theta), ph.phidot_from_thetadot(spec.start.theta_dot)])
        self.x1 = np.concatenate([ph.phi_from_theta(spec.end.theta), ph.phidot_from_thetadot(spec.end.theta_dot)])
        self.nx, self.nu = 14, 16
        self.n = self.n_nodes * self.nx + self.n_ctrl * self.nu

    # -- layout --------------------------------------------------------------------------
    def split(self, z):
        X = z[: self.n_nodes * 14].reshape(self.n_nodes, 14)
        U = z[self.n_nodes * 14:].reshape(self.n_ctrl, 16)
        return X, U

    def ctrl_of(self, k: int, side: str = "left") -> int:
        """Control row of node k (at the switch: "left" the rocker's, "right" the flat's)."""
        if k < self.k_switch or (k == self.k_switch and side == "left"):
            return k
        return k + 1

    def nh_of(self, c: int) -> int:
        return 2 if c <= self.k_switch else 3

    # -- node residuals --------------------------------------------------------------------
    def node_eq(self, x, u, nh: int, closure: int = 1):
        """Dynamics (7) and the closure rows at one node.

        ``closure``: 0 none; 1 the closure at acceleration level (the heel's classical
        acceleration, and the sole's angular acceleration once flat), so that the
        contact forces are those of the constrained motion at every node; 2 also the
        sole's angle and rate (imposed once, where it lands flat: the heel's position and
        velocity hold from the start state on).  Positions at every node would make
        redundant rows with the trapezoid (exactly so for the sole's linear row).  With
        ``closure_level = "position"`` the rows are the heel's place and the sole's angle
        at the node instead (and the sole's rate once)."""
        q, v = x[:7], x[7:]
        a, tau, lam = u[:7], u[7:13], u[13:16]
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        J = pin.getFrameJacobian(m, d, self.fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[[0, 2]]
        Q = self.B @ tau + J.T @ lam[:2] + (self.S6 * lam[2] if nh == 3 else 0.0)
        out = [pin.rnea(m, d, q, v, a) - Q]
        if closure and self.closure_level == "position":
            # the weaker transcription: the heel's place (and the sole's angle) at the node,
            # the sole's rate once; the node accelerations then need not be the constrained ones
            p = d.oMf[self.fid].translation[[0, 2]]
            rows = [p[0] - self.heel_x, p[1]] + ([self.S6 @ q - self.theta6_flat] if nh == 3 else [])
            if closure == 2:
                rows.append(self.S6 @ v)
            out.append(np.array(rows))
        elif closure:
            pin.forwardKinematics(m, d, q, v, a)
            acc = pin.getFrameClassicalAcceleration(m, d, self.fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            rows = list(acc.linear[[0, 2]])
            if nh == 3:
                rows.append(self.S6 @ a)
            if closure == 2:
                rows += [self.S6 @ q - self.theta6_flat, self.S6 @ v]
            out.append(np.array(rows))
        if nh == 2:
            out.append(np.array([lam[2]]))  # no moment during the heel rocker
        return np.concatenate(out)

    def heel_drift(self, z) -> float:
        """Largest distance (m) of the heel from its place over the nodes."""
        X, _ = self.split(z)
        worst = 0.0
        for x in X:
            pin.framesForwardKinematics(self.model, self.data, x[:7])
            p = self.data.oMf[self.fid].translation[[0, 2]]
            worst = max(worst, float(np.hypot(p[0] - self.heel_x, p[1])))
        return worst

    def node_ineq(self, x, u, nh: int):
        q, v = x[:7], x[7:]
        a, lam = u[:7], u[13:16]
        pin.centerOfMass(self.model, self.data, q, v, a)
        acom = self.data.acom[0][[0, 2]]
        T_rear = self.mass * acom[0] - lam[0]
        N_rear = self.mass * (acom[1] + self.g) - lam[1]
        mu, nmin = self.mu, self.nmin
        rows = [N_rear - nmin, mu * N_rear - T_rear, mu * N_rear + T_rear,
                mu * lam[1] - lam[0], mu * lam[1] + lam[0]]
        if nh == 3:
            nb = lam[2] / self.ell
            rows += [lam[1] - nb - nmin, nb - nmin]
        else:
            rows += [lam[1] - nmin]
        return np.array(rows)

    # -- whole problem -------------------------------------------------------------------
    def pairs(self):
        """(node k, control row c, nh, closure rows?) of every node evaluation."""
        out = []
        for k in range(self.n_nodes):
            if k == self.k_switch:  # both sides' accelerations (the heel's place once); the sole's angle and rate once
                out.append((k, self.ctrl_of(k, "left"), 2, 0 if self.closure_level == "position" else 1))
                out.append((k, self.ctrl_of(k, "right"), 3, 2))
            else:  # the end states carry their closure: rows there would repeat the others'
                c = self.ctrl_of(k)
                last = k == self.n_nodes - 1 or (k == 0 and self.closure_level == "position")
                out.append((k, c, self.nh_of(c), 0 if last else 1))
        return out

    def eq(self, z):
        X, U = self.split(z)
        res = [X[0] - self.x0, X[-1] - self.x1]
        for k, c, nh, cl in self.pairs():
            res.append(self.node_eq(X[k], U[c], nh, cl))
        for k in range(self.n_nodes - 1):
            h = self.t[k + 1] - self.t[k]
            cl, cr = self.ctrl_of(k, "right"), self.ctrl_of(k + 1, "left")
            res.append(X[k + 1, :7] - X[k, :7] - 0.5 * h * (X[k, 7:] + X[k + 1, 7:]))
            res.append(X[k + 1, 7:] - X[k, 7:] - 0.5 * h * (U[cl, :7] + U[cr, :7]))
        return np.concatenate(res)

    def ineq(self, z):
        X, U = self.split(z)
        return np.concatenate([self.node_ineq(X[k], U[c], nh) for k, c, nh, _ in self.pairs()])

    def _fd_jac(self, fun_node, z):
        """Jacobian by forward differences, node by node (each row block depends on its
        node's state and control only), plus the exact linear parts."""
        X, U = self.split(z)
        blocks = []
        for k, c, nh, cl in self.pairs():
            x, u = X[k].copy(), U[c].copy()
            f0 = fun_node(x, u, nh, cl)
            Jx, Ju = np.zeros((f0.size, 14)), np.zeros((f0.size, 16))
            for i in range(14):
                s = 1e-7 * max(1.0, abs(x[i]))
                x[i] += s
                Jx[:, i] = (fun_node(x, u, nh, cl) - f0) / s
                x[i] -= s
            for i in range(16):
                s = 1e-7 * max(1.0, abs(u[i]))
                u[i] += s
                Ju[:, i] = (fun_node(x, u, nh, cl) - f0) / s
                u[i] -= s
            blocks.append((k, c, Jx, Ju))
        return blocks

    def eq_jac(self, z):
        n_nodes = self.n_nodes
        nxs = n_nodes * 14
        rows = []
        top = np.zeros((28, self.n))
        top[:14, :14] = np.eye(14)
        top[14:, nxs - 14:nxs] = np.eye(14)
        rows.append(top)
        for k, c, Jx, Ju in self._fd_jac(self.node_eq, z):
            R = np.zeros((Jx.shape[0], self.n))
            R[:, 14 * k:14 * k + 14] = Jx
            R[:, nxs + 16 * c:nxs + 16 * c + 16] = Ju
            rows.append(R)
        for k in range(n_nodes - 1):
            h = self.t[k + 1] - self.t[k]
            cl, cr = self.ctrl_of(k, "right"), self.ctrl_of(k + 1, "left")
            R = np.zeros((14, self.n))
            I7 = np.eye(7)
            R[:7, 14 * (k + 1):14 * (k + 1) + 7] = I7
            R[:7, 14 * k:14 * k + 7] = -I7
            R[:7, 14 * k + 7:14 * k + 14] = -0.5 * h * I7
            R[:7, 14 * (k + 1) + 7:14 * (k + 1) + 14] = -0.5 * h * I7
            R[7:, 14 * (k + 1) + 7:14 * (k + 1) + 14] = I7
            R[7:, 14 * k + 7:14 * k + 14] = -I7
            R[7:, nxs + 16 * cl:nxs + 16 * cl + 7] += -0.5 * h * I7
            R[7:, nxs + 16 * cr:nxs + 16 * cr + 7] += -0.5 * h * I7
            rows.append(R)
        return np.vstack(rows)

    def ineq_jac(self, z):
        nxs = self.n_nodes * 14
        rows = []
        for k, c, Jx, Ju in self._fd_jac(lambda x, u, nh, cl: self.node_ineq(x, u, nh), z):
            R = np.zeros((Jx.shape[0], self.n))
            R[:, 14 * k:14 * k + 14] = Jx
            R[:, nxs + 16 * c:nxs + 16 * c + 16] = Ju
            rows.append(R)
        return np.vstack(rows)

    def guess(self):
        """Cubic Hermite interpolation of the end states; controls from inverse dynamics
        with the weight shared between the feet."""
        T = self.t[-1]
        s = self.t / T
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        q0, v0, q1, v1 = self.x0[:7], self.x0[7:], self.x1[:7], self.x1[7:]
        Q = np.outer(h00, q0) + np.outer(h10, T * v0) + np.outer(h01, q1) + np.outer(h11, T * v1)
        d00, d10, d01, d11 = (6 * s**2 - 6 * s) / T, 3 * s**2 - 4 * s + 1, (-6 * s**2 + 6 * s) / T, 3 * s**2 - 2 * s
        V = np.outer(d00, q0) + np.outer(d10, v0) + np.outer(d01, q1) + np.outer(d11, v1)
        A = np.gradient(V, self.t, axis=0)
        X = np.hstack([Q, V])
        U = np.zeros((self.n_ctrl, 16))
        w = self.mass * self.g
        for k, c, nh, _ in self.pairs():
            lam = np.array([0.0, 0.5 * w, 0.25 * w * self.ell if nh == 3 else 0.0])
            U[c, :7], U[c, 13:] = A[k], lam
            m, d = self.model, self.data
            pin.computeJointJacobians(m, d, Q[k])
            pin.updateFramePlacements(m, d)
            J = pin.getFrameJacobian(m, d, self.fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[[0, 2]]
            r = pin.rnea(m, d, Q[k], V[k], A[k]) - J.T @ lam[:2] - (self.S6 * lam[2] if nh == 3 else 0.0)
            U[c, 7:13] = np.clip(r[1:], -self.tmax, self.tmax)
        return np.concatenate([X.ravel(), U.ravel()])


def check(bip, cfg, maxiter: int = 300, weight: float = 0.0, **options) -> dict:
    """Solve the feasibility problem; the status and the rows' largest violations."""
    pr = DSPCheck(bip, cfg, **options)
    z0 = pr.guess()
    nxs = pr.n_nodes * 14
    bounds = [(None, None)] * nxs
    for _ in range(pr.n_ctrl):
        bounds += [(None, None)] * 7 + [(-pr.tmax, pr.tmax)] * 6 + [(None, None)] * 3
    w = np.zeros(pr.n)
    for c in range(pr.n_ctrl):
        w[nxs + 16 * c + 7:nxs + 16 * c + 16] = weight

    def f(z):
        return 0.5 * float(np.sum(w * z * z))

    def df(z):
        return w * z

    t0 = time.perf_counter()
    sol = minimize(f, z0, jac=df, method="SLSQP", bounds=bounds,
                   constraints=[{"type": "eq", "fun": pr.eq, "jac": pr.eq_jac},
                                {"type": "ineq", "fun": pr.ineq, "jac": pr.ineq_jac}],
                   options={"maxiter": maxiter, "ftol": 1e-10})
    eq, ineq = pr.eq(sol.x), pr.ineq(sol.x)
    X, U = pr.split(sol.x)
    return {"success": bool(sol.success), "status": int(sol.status), "message": str(sol.message),
            "iterations": int(sol.nit), "seconds": time.perf_counter() - t0,
            "max_equality_violation": float(np.abs(eq).max()),
            "max_inequality_violation_N": float(max(0.0, -ineq.min())),
            "max_abs_torque_Nm": float(np.abs(U[:, 7:13]).max()),
            "max_heel_drift_m": pr.heel_drift(sol.x),
            "nodes": pr.n_nodes, "variables": pr.n, "feasible": bool(np.abs(eq).max() < 1e-6
                                                                    and -ineq.min() < 1e-6)}


__all__ = ["DSPCheck", "check"]
