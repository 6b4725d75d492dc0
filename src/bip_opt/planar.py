"""Closed-form planar dynamics of the BIP chain, batched over mesh nodes.

Why
---
Pinocchio's C++ algorithms cost 2-10 us per call, but a node of the maximum-principle
system needs dozens of them plus numpy glue, one node at a time, and Pinocchio's
Python API has no second-order derivatives.  In the paper's *absolute* angles a
planar chain has closed forms that numpy evaluates for every mesh node in one call,
and whose derivatives of any order are short expressions (docs/dynamics.md):

* every point P fixed on the chain is  P(theta) = P0 + sum_k R(theta_k) d_Pk;
* the mass matrix is  M_kl = A_kl cos(theta_k - theta_l) + B_kl sin(theta_k - theta_l)
  (+ I_k on the diagonal), A symmetric, B antisymmetric;
* the potential is  V = -m g.G(theta), G from the centre-of-mass coefficients and
  g = (g_X, g_Y) the gravity vector of the ground's frame (m g Y_G on level ground).

The coefficients are read from the Pinocchio model built from the URDF (masses,
centres of mass, inertias, frame Jacobians at theta = 0), so the URDF stays the only
description of the robot, and :meth:`PlanarChain.check_against` compares M, G and
the points with Pinocchio's CRBA, generalized gravity and frame placements at
random configurations when the chain is built (a non-planar or otherwise unexpected
model raises :class:`~bip_opt.errors.ModelError`).

Every kernel accepts real or complex arrays with any leading batch shape: the
complex-step derivative (Im f(x + i h e) / h, exact to round-off) of any function
written with them is how :mod:`bip_opt.pmp` obtains the second-order terms of the
Newton Jacobian.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .errors import ModelError


def rot90(v: np.ndarray) -> np.ndarray:
    """z0 x v for planar vectors stored along the last axis (..., 2)."""
    return np.stack([-v[..., 1], v[..., 0]], axis=-1)


class PlanarChain:
    """The seven-link chain in absolute angles theta_1..theta_7 (rad), immutable.

    Attributes
    ----------
    n : int
        7.
    mass : float
        Total mass (kg).
    gravity : float
        m/s^2, the magnitude.
    weight : ndarray, shape (2,)
        -m g (N): the weight's opposite in the ground's frame, (0, m g) on level ground.
    A, B : ndarray, shape (7, 7)
        Mass-matrix coefficients (kg m^2): A symmetric (its diagonal includes the
        rotational inertias), B antisymmetric.
    com : ndarray, shape (7, 2)
        Centre-of-mass coefficients (m): G = sum_k R(theta_k) com_k.
    points : dict
        name -> (P0 shape (2,), D shape (7, 2)) of each named frame (m).
    """

    def __init__(self, bip, point_names=("A6", "B6", "M6", "hip", "A1", "B1")):
        full = bip.full
        data = full.createData()
        ph = bip.dsp  # theta = S phi (no offset)
        n = full.nq
        self.n = n
        self.gravity = bip.gravity
        theta0 = np.zeros(n)
        phi0 = ph.phi_from_theta(theta0)
        pin.forwardKinematics(full, data, phi0)
        pin.computeJointJacobians(full, data, phi0)
        pin.updateFramePlacements(full, data)
        # body k (paper index) -> mass, centre-of-mass coefficients, inertia about G
        from .model import JOINT_TO_PAPER

        masses = np.zeros(n)
        inertia = np.zeros(n)
        dG = np.zeros((n, n, 2))  # body, link, xy
        for j in range(1, full.njoints):
            b = JOINT_TO_PAPER[full.names[j]]
            Y = full.inertias[j]
            masses[b] = Y.mass
            inertia[b] = Y.inertia[1, 1]
            oMi = data.oMi[j]
            c_world = oMi.act(Y.lever)
            Jj = pin.getJointJacobian(full, data, j, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            r = c_world - oMi.translation
            Jp = Jj[:3] - pin.skew(r) @ Jj[3:]  # velocity of the centre of mass
            dG[b] = self._coefficients(np.array([c_world[0], c_world[2]]), Jp[[0, 2]] @ ph.S_inv)[1]
        self.masses = masses
        self.mass = float(masses.sum())
        gx, gy = bip.gravity_vector
        self.weight = np.array([-self.mass * gx, -self.mass * gy]) + 0.0  # + 0.0: no -0.0 on level ground
        self.weight.setflags(write=False)
        self.A = np.einsum("b,bki,bli->kl", masses, dG, dG) + np.diag(inertia)
        cross = dG[:, :, None, 0] * dG[:, None, :, 1] - dG[:, :, None, 1] * dG[:, None, :, 0]
        self.B = np.einsum("b,bkl->kl", masses, cross)
        self.com = np.einsum("b,bki->ki", masses, dG) / self.mass
        self.points = {}
        for name in point_names:
            fid = full.getFrameId(name)
            t = data.oMf[fid].translation
            J = pin.getFrameJacobian(full, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            self.points[name] = self._coefficients(np.array([t[0], t[2]]), J[[0, 2]] @ ph.S_inv)
        for arr in (self.A, self.B, self.com, self.masses):
            arr.setflags(write=False)
        self.check_against(bip)

    @staticmethod
    def _coefficients(P_at_zero, J_at_zero):
        """(P0, D) from a point and its absolute-angle Jacobian (2, n) at theta = 0.

        dP/dtheta_k = z0 x R(theta_k) d_k, so d_k = -z0 x (dP/dtheta_k) at theta = 0.
        """
        D = -rot90(J_at_zero.T)  # (n, 2)
        return P_at_zero - D.sum(axis=0), D

    # --- kernels ------------------------------------------------------------------------
    @staticmethod
    def trig(theta):
        return np.cos(theta), np.sin(theta)

    def mass_terms(self, c, s):
        """M, N = dM_kl/dtheta_k (antisymmetric) and Mo (M off its diagonal), shape (..., 7, 7).

        With cos(t_k - t_l) = c_k c_l + s_k s_l and sin(t_k - t_l) = s_k c_l - c_k s_l:
        M_kl = A C + B S, N_kl = -A S + B C, dN_kl/dtheta_k = -Mo_kl.
        """
        C = c[..., :, None] * c[..., None, :] + s[..., :, None] * s[..., None, :]
        S = s[..., :, None] * c[..., None, :] - c[..., :, None] * s[..., None, :]
        M = self.A * C + self.B * S
        N = self.B * C - self.A * S
        Mo = M - self.A * np.eye(self.n)  # C_kk = 1, S_kk = 0: the diagonal of M is A_kk
        return M, N, Mo

    def point(self, name, c, s):
        """Position (..., 2) of a named point (m)."""
        P0, D = self.points[name]
        return P0 + _rotate_sum(D, c, s)

    def point_jacobian(self, name, c, s):
        """dP/dtheta (..., 2, 7); the second derivative is diagonal: d2P/dtheta_k^2 = -R_k d_k."""
        _, D = self.points[name]
        return _rotated(D, c, s, quarter=1)

    def point_second(self, name, c, s):
        """d2P/dtheta_k^2 (..., 2, 7) (the mixed ones vanish)."""
        _, D = self.points[name]
        return -_rotated(D, c, s, quarter=0)

    def potential_gradient(self, c, s):
        """dV/dtheta (..., 7) (N m) and the diagonal of its Hessian (..., 7).

        V = w.G with w = -m g: dG/dtheta_k = z0 x R_k com_k, d2G/dtheta_k^2 = -R_k com_k."""
        wx, wy = self.weight
        R = _rotated(self.com, c, s, quarter=0)  # (..., 2, 7): R_k com_k
        if wx == 0.0:  # level ground: the terms of g_X vanish
            return wy * R[..., 0, :], -wy * R[..., 1, :]
        return wy * R[..., 0, :] - wx * R[..., 1, :], -wx * R[..., 0, :] - wy * R[..., 1, :]

    def potential(self, c, s):
        G = self.com_position(c, s)
        wx, wy = self.weight
        if wx == 0.0:
            return wy * G[..., 1]
        return wx * G[..., 0] + wy * G[..., 1]

    def com_position(self, c, s):
        return _rotate_sum(self.com, c, s)

    # --- check --------------------------------------------------------------------------
    def check_against(self, bip, n_samples: int = 5, tol: float = 1e-10):
        """Compare M, G and the points with Pinocchio at random configurations."""
        rng = np.random.default_rng(12345)
        full = bip.full
        data = full.createData()
        ph = bip.dsp
        worst = 0.0
        for _ in range(n_samples):
            theta = rng.uniform(-np.pi, np.pi, self.n)
            phi = ph.phi_from_theta(theta)
            M_pin = ph.S_inv.T @ pin.crba(full, data, phi) @ ph.S_inv
            M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
            G_pin = ph.S_inv.T @ pin.computeGeneralizedGravity(full, data, phi)
            c, s = self.trig(theta)
            M, _, _ = self.mass_terms(c, s)
            G, _ = self.potential_gradient(c, s)
            worst = max(worst, np.abs(M - M_pin).max() / np.abs(M_pin).max(),
                        np.abs(G - G_pin).max() / max(1.0, np.abs(G_pin).max()))
            pin.framesForwardKinematics(full, data, phi)
            for name in self.points:
                t = data.oMf[full.getFrameId(name)].translation
                worst = max(worst, np.abs(self.point(name, c, s) - t[[0, 2]]).max())
        if not worst <= tol:
            raise ModelError(
                f"the closed-form planar model differs from Pinocchio's by {worst:.2e} (relative) "
                f"at random configurations (limit {tol:.0e}): the URDF is not the planar chain "
                f"in absolute angles that bip_opt.planar assumes"
            )
        return worst


def _rotated(D, c, s, quarter):
    """R(theta_k) d_k (quarter = 0) or z0 x R(theta_k) d_k (quarter = 1), shape (..., 2, n)."""
    x = c * D[:, 0] - s * D[:, 1]
    y = s * D[:, 0] + c * D[:, 1]
    if quarter:
        x, y = -y, x
    return np.stack([x, y], axis=-2)


def _rotate_sum(D, c, s):
    R = _rotated(D, c, s, quarter=0)
    return R.sum(axis=-1)
