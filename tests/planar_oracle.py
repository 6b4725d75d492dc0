"""Hand-derived Lagrangian of a planar tree of rigid bodies in ABSOLUTE angles.

Independent oracle for the dynamics tests: pure numpy, no Pinocchio, no bip_opt
kinematics or dynamics.

Model
-----
Body k has an absolute angle theta_k (from the world X axis to its x_k axis,
counter-clockwise), a parent p(k) (None: fixed ground), the position of its origin
O_k relative to O_p(k) as a vector d_k fixed in the parent frame, its centre of mass
at c_k = (u_k, w_k) in its own frame, mass m_k and inertia I_k about its centre of
mass (axis normal to the plane).  With R(theta) the planar rotation, any point of
body k fixed at local vector r is

    P = P_root + sum_j R(theta_j) v_j ,

the sum running over the chain root..k: v_j = d_{child of j on the path} for the
ancestors j, v_k = r.  With J the rotation by +90 deg (J commutes with R),

    Pdot = sum_j thetadot_j R(theta_j) J v_j ,
    Pdot . Pdot = sum_ij thetadot_i thetadot_j v_i^T R(theta_j - theta_i) v_j ,

and v_i^T R(phi) v_j = cos(phi) v_i.v_j + sin(phi) v_i^T J v_j, v_i^T J v_j =
-(v_i x v_j).  Hence the mass matrix

    M_ij = c_ij cos(theta_i - theta_j) + s_ij sin(theta_i - theta_j),
    c_ij = sum_k m_k v_ki . v_kj + delta_ij I_i ,   s_ij = sum_k m_k (v_ki x v_kj),

(v_ki = 0 if i is not on the chain of body k's centre of mass), c symmetric, s
antisymmetric.  Its derivative is analytic,

    dM_ij/dtheta_l = (delta_il - delta_jl) D_ij ,
    D_ij = -c_ij sin(theta_i - theta_j) + s_ij cos(theta_i - theta_j),

the Christoffel symbols of the first kind Gamma_ijl = 1/2 (dM_ij/dtheta_l +
dM_il/dtheta_j - dM_jl/dtheta_i), the Coriolis/centrifugal force
h_i = sum_jl Gamma_ijl thetadot_j thetadot_l and C_ij = sum_l Gamma_ijl thetadot_l.
The potential is V = g sum_k m_k Y(G_k) (gravity along -Y), so

    G_j = dV/dtheta_j = g (cos(theta_j) e_jx - sin(theta_j) e_jy),
    e_j = sum_k m_k v_kj .
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def cross2(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Body:
    """One rigid body of a planar tree (SI units)."""

    name: str
    parent: int | None  # index of the parent body, None = fixed ground
    offset: tuple  # O_k - O_parent in the parent frame (at the root: in the world)
    com: tuple  # centre of mass (u, w) in the body frame
    mass: float
    inertia_com: float  # about the centre of mass, axis normal to the plane


class PlanarTree:
    """Lagrangian quantities of a planar tree of rigid bodies in absolute angles."""

    def __init__(self, bodies, gravity: float):
        self.bodies = tuple(bodies)
        self.n = len(self.bodies)
        self.g = float(gravity)
        n = self.n
        for k, b in enumerate(self.bodies):
            if b.parent is not None and not 0 <= b.parent < n:
                raise ValueError(f"body {b.name}: bad parent {b.parent}")
        # v[k, j] = vector (frame j) of the CoM of body k, coefficient of R(theta_j)
        self.v = np.zeros((n, n, 2))
        for k, b in enumerate(self.bodies):
            self.v[k] = self.point_vectors(k, b.com)
        m = np.array([b.mass for b in self.bodies])
        self.c = np.einsum("k,kia,kja->ij", m, self.v, self.v) + np.diag(
            [b.inertia_com for b in self.bodies]
        )
        self.s = np.zeros((n, n))
        for k in range(n):
            for i in range(n):
                for j in range(n):
                    self.s[i, j] += m[k] * cross2(self.v[k, i], self.v[k, j])
        self.e = np.einsum("k,kja->ja", m, self.v)

    # --- kinematics -------------------------------------------------------------------
    def chain(self, k: int) -> list:
        """Bodies from the root to k (inclusive)."""
        out = [k]
        seen = {k}
        while self.bodies[out[-1]].parent is not None:
            p = self.bodies[out[-1]].parent
            if p in seen:
                raise ValueError("the parent relation has a cycle")
            seen.add(p)
            out.append(p)
        return out[::-1]

    def point_vectors(self, k: int, local) -> np.ndarray:
        """(n, 2): point = root offset + sum_j R(theta_j) out[j], local point of body k."""
        out = np.zeros((self.n, 2))
        ch = self.chain(k)
        for j, child in zip(ch[:-1], ch[1:]):
            out[j] += np.asarray(self.bodies[child].offset, dtype=float)
        out[k] += np.asarray(local, dtype=float)
        return out

    def point(self, theta, k: int, local) -> np.ndarray:
        """World position of the point ``local`` (body-k frame) of body k."""
        root = self.chain(k)[0]
        vec = self.point_vectors(k, local)
        return np.asarray(self.bodies[root].offset, dtype=float) + sum(
            rot(theta[j]) @ vec[j] for j in range(self.n)
        )

    def com(self, theta, k: int) -> np.ndarray:
        return self.point(theta, k, self.bodies[k].com)

    # --- dynamics ---------------------------------------------------------------------
    def _diff(self, theta):
        theta = np.asarray(theta, dtype=float)
        return theta[:, None] - theta[None, :]

    def mass_matrix(self, theta) -> np.ndarray:
        d = self._diff(theta)
        return self.c * np.cos(d) + self.s * np.sin(d)

    def dmass(self, theta) -> np.ndarray:
        """dM[i, j, l] = dM_ij / dtheta_l, analytic."""
        d = self._diff(theta)
        D = -self.c * np.sin(d) + self.s * np.cos(d)
        eye = np.eye(self.n)
        return D[:, :, None] * (eye[:, None, :] - eye[None, :, :])

    def christoffel(self, theta) -> np.ndarray:
        """Gamma[i, j, l] of the first kind."""
        dM = self.dmass(theta)
        return 0.5 * (dM + dM.transpose(0, 2, 1) - dM.transpose(2, 0, 1))

    def coriolis_matrix(self, theta, thetadot) -> np.ndarray:
        return np.einsum("ijl,l->ij", self.christoffel(theta), thetadot)

    def coriolis(self, theta, thetadot) -> np.ndarray:
        """h = C(theta, thetadot) thetadot, the Coriolis/centrifugal force."""
        return self.coriolis_matrix(theta, thetadot) @ np.asarray(thetadot, dtype=float)

    def mass_matrix_dot(self, theta, thetadot) -> np.ndarray:
        return np.einsum("ijl,l->ij", self.dmass(theta), thetadot)

    def potential(self, theta) -> float:
        theta = np.asarray(theta, dtype=float)
        return self.g * float(np.sum(np.sin(theta) * self.e[:, 0] + np.cos(theta) * self.e[:, 1]))

    def gravity(self, theta) -> np.ndarray:
        theta = np.asarray(theta, dtype=float)
        return self.g * (np.cos(theta) * self.e[:, 0] - np.sin(theta) * self.e[:, 1])

    def kinetic_energy_direct(self, theta, thetadot) -> float:
        """T from the CoM velocities summed body by body (a second route to M)."""
        theta = np.asarray(theta, dtype=float)
        J = np.array([[0.0, -1.0], [1.0, 0.0]])
        T = 0.0
        for k, b in enumerate(self.bodies):
            vel = sum(thetadot[j] * rot(theta[j]) @ J @ self.v[k, j] for j in range(self.n))
            T += 0.5 * b.mass * float(vel @ vel) + 0.5 * b.inertia_com * thetadot[k] ** 2
        return T
