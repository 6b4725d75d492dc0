"""Hamiltonian state equation of a phase, eqs (9), (12), (13), with exact Jacobians.

State x = (q, p): q the paper's absolute angles of the phase (rad), p = M(q) qdot the
conjugate momenta (N m s).  Control u = tau (six joint torques, N m) in single
support, u = (tau, lambda) in double support, lambda the front-foot closure
multipliers (N, N, N m; eq. 29).

    qdot = dH_m/dp = M^-1 p
    pdot = -dH_m/dq + B tau + Phi^T lambda

Derivatives
-----------
Everything comes from Pinocchio's first-order analytic algorithms except the
q-Hessian of the kinetic energy at fixed momentum, which Pinocchio's Python API does
not bind.  It is closed-form here: in absolute planar angles every entry of the mass
matrix is c cos(theta_l - theta_k) + s sin(theta_l - theta_k) (or a constant on the
diagonal), so the Hessian of T = 1/2 w^T M(theta) w at fixed rates w is

    d2T/dtheta2 = (w w^T) o M - diag(w o (M w))      (o: elementwise product)

and, with A = dqdot/dq at fixed p (ABA derivatives of a gravity-free copy, v = 0,
tau = p),

    dpdot/dq = d2T/dtheta2 - A^T M A - dG/dq + d(Phi^T lambda)/dq.

No finite difference enters F or its Jacobians; ``docs/dynamics.md`` has the
derivation and tests/test_derivatives.py the check.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .errors import ArgumentError, check_shape
from .model import BipModel, PhaseModel


def _sym(M) -> np.ndarray:
    # pin >= 3 fills both triangles of crba's M and of ABA's M^-1 (checked in the tests)
    return np.asarray(M)


class DynamicsData:
    """Scratch buffers of :class:`HamiltonianDynamics`.

    Attributes
    ----------
    f : ndarray, shape (2 nq,)
        xdot = F(x, u).
    df_dx : ndarray, shape (2 nq, 2 nq)
    df_du : ndarray, shape (2 nq, nu)
    qdot : ndarray, shape (nq,)
        rad/s.
    M, Minv : ndarray, shape (nq, nq)
        Mass matrix in paper coordinates (kg m^2) and its inverse.
    """

    def __init__(self, dyn: "HamiltonianDynamics"):
        ph = dyn.phase
        n = ph.nq
        self.pin = ph.model.createData()
        self.pin0 = ph.model0.createData()
        self.closure = dyn.closure.create_data() if dyn.closure is not None else None
        self.f = np.zeros(2 * n)
        self.df_dx = np.zeros((2 * n, 2 * n))
        self.df_du = np.zeros((2 * n, dyn.nu))
        self.qdot = np.zeros(n)
        self.M = np.zeros((n, n))
        self.Minv = np.zeros((n, n))
        self.dqdot_dq = np.zeros((n, n))
        self.Mdot_qdot = np.zeros(n)  # (C + C^T) qdot in paper coordinates (N m)


class HamiltonianDynamics:
    """xdot = F(x, u) of one phase, with ``calc`` and ``calc_diff``.

    Parameters
    ----------
    bip : BipModel
    kind : {"ssp", "dsp"}
    closure : bip_opt.constraints.Closure, optional
        Required in double support: the closure whose multipliers are controls.
    """

    def __init__(self, bip: BipModel, kind: str, closure=None):
        self.bip = bip
        self.phase: PhaseModel = bip.phase(kind)
        self.kind = kind
        if kind == "dsp" and closure is None:
            raise ArgumentError("double-support dynamics need a Closure (its multipliers are controls)")
        if kind == "ssp" and closure is not None:
            raise ArgumentError("single-support dynamics take no closure")
        self.closure = closure
        self.nq = self.phase.nq
        self.nx = 2 * self.nq
        self.n_lambda = 0 if closure is None else closure.nh
        self.nu = 6 + self.n_lambda

    def create_data(self) -> DynamicsData:
        return DynamicsData(self)

    def _check(self, x, u):
        check_shape(f"{self.kind} state x = (q, p)", x, (self.nx,))
        check_shape(f"{self.kind} control u", u, (self.nu,))

    def _generalized_force_phi(self, data, q, u):
        """Pinocchio-coordinate generalized force B tau + Phi^T lambda (N m)."""
        ph = self.phase
        tau_phi = ph.B_phi @ u[:6]
        if self.closure is not None:
            self.closure.calc(data.closure, q)
            # Phi_theta^T lambda in theta coordinates -> S^T (.) in phi coordinates
            tau_phi = tau_phi + ph.S.T @ (data.closure.Phi.T @ u[6:])
        return tau_phi

    def calc(self, data: DynamicsData, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Fill ``data.f`` with F(x, u) and return it.

        Parameters
        ----------
        x : ndarray, shape (2 nq,)
            (q in rad, p in N m s).
        u : ndarray, shape (nu,)
            (tau in N m[, lambda in N, N, N m]).
        """
        self._check(x, u)
        ph = self.phase
        n = self.nq
        q, p = x[:n], x[n:]
        phi = ph.S_inv @ (q - ph.offset)
        p_phi = ph.S.T @ p
        v_phi = pin.aba(ph.model0, data.pin0, phi, np.zeros(n), p_phi)
        C = pin.computeCoriolisMatrix(ph.model, data.pin, phi, v_phi)
        G = pin.computeGeneralizedGravity(ph.model, data.pin, phi)
        pdot_phi = C.T @ v_phi - G + self._generalized_force_phi(data, q, u)
        data.Mdot_qdot[:] = ph.S_inv.T @ ((C + C.T) @ v_phi)
        data.qdot[:] = ph.S @ v_phi
        data.f[:n] = data.qdot
        data.f[n:] = ph.S_inv.T @ pdot_phi
        return data.f

    def calc_diff(self, data: DynamicsData, x: np.ndarray, u: np.ndarray):
        """Fill ``data.f``, ``data.df_dx`` and ``data.df_du``; return (df_dx, df_du)."""
        self.calc(data, x, u)
        ph = self.phase
        n = self.nq
        q, p = x[:n], x[n:]
        S, Si = ph.S, ph.S_inv
        phi = Si @ (q - ph.offset)
        p_phi = S.T @ p
        ddq_dq, _, Minv_phi = pin.computeABADerivatives(
            ph.model0, data.pin0, phi, np.zeros(n), p_phi
        )
        Minv_phi = _sym(np.array(Minv_phi))
        M_phi = _sym(pin.crba(ph.model, data.pin, phi))
        dG_dphi = pin.computeGeneralizedGravityDerivatives(ph.model, data.pin, phi)
        A = S @ ddq_dq @ Si  # dqdot/dq at fixed p
        M = Si.T @ M_phi @ Si
        w = data.qdot
        d2T_dq2 = np.outer(w, w) * M - np.diag(w * (M @ w))
        dpdot_dq = d2T_dq2 - A.T @ M @ A - Si.T @ dG_dphi @ Si
        data.df_du[:] = 0.0
        data.df_du[n:, :6] = ph.B
        if self.closure is not None:
            dpdot_dq += self.closure.dPhiT_lambda_dq(data.closure, u[6:])
            data.df_du[n:, 6:] = data.closure.Phi.T
        data.M[:] = M
        data.Minv[:] = S @ Minv_phi @ S.T
        data.dqdot_dq[:] = A
        data.df_dx[:n, :n] = A
        data.df_dx[:n, n:] = data.Minv
        data.df_dx[n:, :n] = dpdot_dq
        data.df_dx[n:, n:] = -A.T
        return data.df_dx, data.df_du

    # --- Lagrangian quantities in paper coordinates ----------------------------------
    def mass_matrix(self, data: DynamicsData, q: np.ndarray) -> np.ndarray:
        """M(q) (kg m^2), shape (nq, nq), in paper coordinates."""
        ph = self.phase
        check_shape(f"{self.kind} configuration q", q, (self.nq,))
        M_phi = _sym(pin.crba(ph.model, data.pin, ph.S_inv @ (q - ph.offset)))
        return ph.S_inv.T @ M_phi @ ph.S_inv

    def coriolis_matrix(self, data: DynamicsData, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """C(q, qdot) (kg m^2/s), shape (nq, nq): Coriolis force C @ qdot, Mdot = C + C^T."""
        ph = self.phase
        check_shape(f"{self.kind} configuration q", q, (self.nq,))
        check_shape(f"{self.kind} velocity qdot", qdot, (self.nq,))
        C_phi = pin.computeCoriolisMatrix(
            ph.model, data.pin, ph.S_inv @ (q - ph.offset), ph.S_inv @ qdot
        )
        return ph.S_inv.T @ C_phi @ ph.S_inv

    def gravity(self, data: DynamicsData, q: np.ndarray) -> np.ndarray:
        """G(q) = dV/dq (N m), shape (nq,)."""
        ph = self.phase
        check_shape(f"{self.kind} configuration q", q, (self.nq,))
        return ph.S_inv.T @ pin.computeGeneralizedGravity(
            ph.model, data.pin, ph.S_inv @ (q - ph.offset)
        )

    def momentum(self, data: DynamicsData, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """p = M(q) qdot (N m s)."""
        return self.mass_matrix(data, q) @ qdot

    def hamiltonian(self, data: DynamicsData, x: np.ndarray) -> float:
        """Mechanical energy H_m = 1/2 p^T M^-1 p + V(q) (J)."""
        ph = self.phase
        check_shape(f"{self.kind} state x = (q, p)", x, (self.nx,))
        n = self.nq
        q, p = x[:n], x[n:]
        phi = ph.S_inv @ (q - ph.offset)
        v_phi = pin.aba(ph.model0, data.pin0, phi, np.zeros(n), ph.S.T @ p)
        return 0.5 * float(p @ (ph.S @ v_phi)) + float(
            pin.computePotentialEnergy(ph.model, data.pin, phi)
        )
