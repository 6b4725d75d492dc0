"""Closure of double support, contact forces, ground reactions and energy.

* :class:`Closure`: C^h(q) of eqs (3)-(5) and its Jacobian Phi (eq. 7), in the
  paper's absolute angles, with the exact Hessian term d(Phi^T lambda)/dq.
* :func:`contact_forces_from_lambda` / :func:`lambda_from_contact_forces`: the mapping
  (29) (lambda_1, lambda_2, lambda_3) = (T_AB6, N_A6 + N_B6, l N_B6).
* :class:`ReactionMap`: the ground reactions on the rear (stance) foot as affine
  functions of u for a given state, r = r0 + R u, with Pinocchio's algorithms (the
  solver uses the closed forms of :mod:`bip_opt.pmp`; this is their independent
  check in the report and the tests).
* :func:`energy`: E = int sum_i |phidot_i tau_i| dt (Section 7.4).

Sign conventions: forces are those the ground exerts on the robot; T along X0
(forward), N along Y0 (up); moments counter-clockwise (about z0).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .errors import ArgumentError, check_shape
from .model import BipModel


def _rot90(v: np.ndarray) -> np.ndarray:
    """z0 x v for planar vectors stored as rows (..., 2)."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


class ClosureData:
    def __init__(self, closure: "Closure"):
        self.pin = closure.model.createData()
        self.C = np.zeros(closure.nh)
        self.Phi = np.zeros((closure.nh, 7))
        self.A6 = np.zeros(2)


class Closure:
    """Front-foot closure constraints of double support.

    C_1 = X(A6) - (L - l),  C_2 = Y(A6) - y_h  (eqs 3-4, heel on the ground; y_h = 0 on
                                                level ground, the stair's rise on a stair)
    C_3 = theta_6 - (alpha - pi)               (eq. 5, foot flat; only if nh = 3)

    Parameters
    ----------
    bip : BipModel
    heel_x : float
        Assigned abscissa of the front heel A6 (m), L - l in eq. (3).
    nh : {2, 3}
        2 during the heel rocker [t^t, t^t + eps], 3 with the foot flat.
    heel_y : float
        Assigned height of the front heel (m): the ground's under the front foot.
    """

    def __init__(self, bip: BipModel, heel_x: float, nh: int = 3, heel_y: float = 0.0):
        if nh not in (2, 3):
            raise ArgumentError(f"closure size nh must be 2 (heel rocker) or 3 (foot flat), got {nh}")
        self.bip = bip
        self.phase = bip.dsp
        self.model = bip.dsp.model
        self.heel_x = float(heel_x)
        self.heel_y = float(heel_y)
        self.nh = nh
        self.fid = self.phase.frame_id("A6")

    def create_data(self) -> ClosureData:
        return ClosureData(self)

    def calc(self, data: ClosureData, q: np.ndarray):
        """Fill ``data.C`` (m, m[, rad]) and ``data.Phi`` (shape (nh, 7)); return C."""
        check_shape("dsp configuration q", q, (7,))
        ph = self.phase
        phi = ph.S_inv @ q
        J = pin.computeFrameJacobian(
            self.model, data.pin, phi, self.fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        pin.updateFramePlacement(self.model, data.pin, self.fid)
        t = data.pin.oMf[self.fid].translation
        data.A6[:] = (t[0], t[2])
        data.C[0] = t[0] - self.heel_x
        data.C[1] = t[2] - self.heel_y
        data.Phi[:2] = J[[0, 2], :] @ ph.S_inv
        if self.nh == 3:
            data.C[2] = q[5] - self.bip.theta6_flat
            data.Phi[2] = 0.0
            data.Phi[2, 5] = 1.0
        return data.C

    def dPhiT_lambda_dq(self, data: ClosureData, lam: np.ndarray) -> np.ndarray:
        """d(Phi^T lambda)/dq (N m/rad), shape (7, 7); ``calc`` must have been called.

        In absolute angles d A6/d theta_k = z0 x s_k, s_k the k-th segment of the path
        to A6, so d2 A6/d theta_k d theta_l = delta_kl z0 x (d A6/d theta_k): the
        Hessian is diagonal and read off Phi exactly.  C_3 is linear.
        """
        check_shape("closure multipliers lambda", lam, (self.nh,))
        d2 = _rot90(data.Phi[:2].T)  # (7, 2): second derivative of (X, Y) wrt theta_k
        return np.diag(d2 @ lam[:2])


def contact_forces_from_lambda(lam: np.ndarray, sole_length: float) -> np.ndarray:
    """(T_AB6, N_A6, N_B6) in N from (lambda_1, lambda_2[, lambda_3]), eq. (29).

    Works on arrays of shape (..., 2) or (..., 3); N_B6 = 0 when lambda_3 is absent.
    """
    lam = np.asarray(lam, dtype=float)
    if lam.shape[-1] not in (2, 3):
        raise ArgumentError(f"lambda: last dimension must be 2 or 3, got shape {lam.shape}")
    nb = lam[..., 2] / sole_length if lam.shape[-1] == 3 else np.zeros(lam.shape[:-1])
    return np.stack([lam[..., 0], lam[..., 1] - nb, nb], axis=-1)


def lambda_from_contact_forces(forces: np.ndarray, sole_length: float) -> np.ndarray:
    """(lambda_1, lambda_2, lambda_3) from (T_AB6, N_A6, N_B6) in N, eq. (29)."""
    forces = np.asarray(forces, dtype=float)
    if forces.shape[-1] != 3:
        raise ArgumentError(f"contact forces: last dimension must be 3, got shape {forces.shape}")
    T, na, nb = forces[..., 0], forces[..., 1], forces[..., 2]
    return np.stack([T, na + nb, sole_length * nb], axis=-1)


class ReactionData:
    def __init__(self, rm: "ReactionMap"):
        self.pin = rm.bip.full.createData()
        self.r0 = np.zeros(rm.nr)
        self.R = np.zeros((rm.nr, rm.nu))


class ReactionMap:
    """Ground reactions on the rear (stance) foot, affine in u at a given state.

    Single support: r = (T_AB1, N_A1, N_B1), the tangential force and the two normal
    forces at the sole ends of the flat stance foot (Figure 4).
    Double support: r = (T_B1, N_B1) at the tip B1 of the rear foot.

    Both follow from the whole robot's momentum balance: the total ground force is
    m (a_G - g) and, in single support, the moment about B1 is the torque the locked
    joint j1 must carry (Pinocchio's RNEA on the seven-joint chain).

    Parameters
    ----------
    dynamics : HamiltonianDynamics
        The phase's state equation.
    """

    def __init__(self, dynamics):
        self.dyn = dynamics
        self.bip = dynamics.bip
        self.kind = dynamics.kind
        self.nu = dynamics.nu
        self.nr = 3 if self.kind == "ssp" else 2
        self.names = ("T_AB1", "N_A1", "N_B1") if self.kind == "ssp" else ("T_B1", "N_B1")

    def create_data(self) -> ReactionData:
        return ReactionData(self)

    def calc(self, data: ReactionData, ddata, x: np.ndarray):
        """Fill ``data.r0`` (N) and ``data.R`` (N per unit of u); r(u) = r0 + R u.

        Parameters
        ----------
        ddata : DynamicsData
            Scratch of the phase dynamics (overwritten).
        x : ndarray, shape (2 nq,)
        """
        dyn = self.dyn
        check_shape(f"{self.kind} state x = (q, p)", x, (dyn.nx,))
        dyn.calc_diff(ddata, x, np.zeros(dyn.nu))
        return self.calc_from_dynamics(data, ddata, x)

    def calc_from_dynamics(self, data: ReactionData, ddata, x: np.ndarray):
        """As :meth:`calc`, with ``ddata`` already filled by ``calc_diff(ddata, x, 0)``."""
        dyn = self.dyn
        n = dyn.nq
        # qddot is affine in u: qddot = a0 + Au u, from F at u = 0 and dF/du
        qdot = ddata.qdot.copy()
        # pdot = d/dt (M qdot) = M qddot + Mdot qdot  ->  qddot = M^-1 (pdot - Mdot qdot)
        Minv = ddata.Minv
        a0 = Minv @ (ddata.f[n:] - ddata.Mdot_qdot)
        Au = Minv @ ddata.df_du[n:]
        full = self.bip.full
        dsp = self.bip.dsp
        theta = self.bip.theta7(self.kind, x[:n])
        if self.kind == "ssp":
            th_dot = np.concatenate([[0.0], qdot])
            th_dd0 = np.concatenate([[0.0], a0])
            th_ddu = np.vstack([np.zeros((1, dyn.nu)), Au])
        else:
            th_dot, th_dd0, th_ddu = qdot, a0, Au
        phi = dsp.S_inv @ theta
        v = dsp.S_inv @ th_dot
        a0_phi = dsp.S_inv @ th_dd0
        au_phi = dsp.S_inv @ th_ddu
        m = self.bip.total_mass
        g = self.bip.gravity_vector  # (0, -g) on level ground
        pin.centerOfMass(full, data.pin, phi, v, a0_phi)
        acom0 = data.pin.acom[0][[0, 2]]
        Jcom = pin.jacobianCenterOfMass(full, data.pin, phi)[[0, 2], :]
        F0 = m * (acom0 - g)
        FR = m * Jcom @ au_phi
        if self.kind == "dsp":
            # subtract the front-foot force (lambda_1, lambda_2) applied at A6
            FR = FR.copy()
            FR[0, 6] -= 1.0
            FR[1, 7] -= 1.0
            data.r0[:] = F0
            data.R[:] = FR
            return data.r0, data.R
        tau0 = pin.rnea(full, data.pin, phi, v, a0_phi)
        Mfull = pin.crba(full, data.pin, phi)
        Mfull = np.triu(Mfull) + np.triu(Mfull, 1).T
        Mz0 = tau0[0]
        MzR = Mfull[0] @ au_phi
        ell = self.bip.foot.sole_length
        # N_A1 at the heel, (-l, 0) from B1: moment -l N_A1
        data.r0[:] = (F0[0], -Mz0 / ell, F0[1] + Mz0 / ell)
        data.R[0] = FR[0]
        data.R[1] = -MzR / ell
        data.R[2] = FR[1] + MzR / ell
        return data.r0, data.R


def energy(t: np.ndarray, joint_rates: np.ndarray, tau: np.ndarray) -> float:
    """E = int sum_i |phidot_i tau_i| dt over the six actuated joints (J), Section 7.4.

    Parameters
    ----------
    t : ndarray, shape (N,)
        s.
    joint_rates : ndarray, shape (N, 6)
        Relative joint rates across the actuators (rad/s).
    tau : ndarray, shape (N, 6)
        Joint torques (N m).

    Notes
    -----
    The paper writes phi_i = theta_i - theta_{i-1}; for the two hip actuators that
    index difference is not the rotation across the joint, so the rates across the
    joints (Pinocchio's) are used: docs/model.md.
    """
    t = np.asarray(t, dtype=float)
    n = t.shape[0]
    check_shape("joint_rates", joint_rates, (n, 6))
    check_shape("tau", tau, (n, 6))
    power = np.abs(joint_rates * tau).sum(axis=1)
    return float(np.trapezoid(power, t))
