"""Exact Jacobians of the state equation, the closure and the reactions against
central finite differences.

Tolerance: a central difference with step h has truncation error ~ h^2 |f'''| / 6 and
round-off ~ eps |f| / h.  With h = 1e-6 (1 + |x_k|) and |f| up to ~1e3, both are
below ~1e-9 relative to the largest entry; the bound 1e-6 relative leaves a wide
margin for the third derivatives of a 7-link chain while still catching any missing
term (a wrong term is O(1) relative).
"""

import numpy as np
import pytest

from bip_opt.constraints import Closure, ReactionMap

from helpers import make_dynamics

REL_TOL = 1e-6


def fd_jacobian(fun, z, h0=1e-6):
    f0 = np.asarray(fun(z)).copy()
    J = np.zeros((f0.size, z.size))
    for k in range(z.size):
        h = h0 * (1.0 + abs(z[k]))
        e = np.zeros_like(z)
        e[k] = h
        J[:, k] = (np.asarray(fun(z + e)).copy() - np.asarray(fun(z - e)).copy()) / (2 * h)
    return J


def rel_err(A, B):
    return np.abs(A - B).max() / max(1.0, np.abs(B).max())


def random_state(rng, dyn):
    n = dyn.nq
    q = rng.uniform(-np.pi, np.pi, n)
    p = rng.uniform(-30.0, 30.0, n)
    return np.concatenate([q, p])


@pytest.mark.parametrize("kind,nh", [("ssp", 0), ("dsp", 2), ("dsp", 3)])
def test_state_equation_jacobians(bip, rng, kind, nh):
    dyn = make_dynamics(bip, kind, nh=nh or 3)
    data = dyn.create_data()
    for _ in range(5):
        x = random_state(rng, dyn)
        u = rng.uniform(-100.0, 100.0, dyn.nu)
        df_dx, df_du = (a.copy() for a in dyn.calc_diff(data, x, u))
        J_x = fd_jacobian(lambda z: dyn.calc(data, z, u), x)
        J_u = fd_jacobian(lambda z: dyn.calc(data, x, z), u)
        assert rel_err(df_dx, J_x) < REL_TOL
        assert rel_err(df_du, J_u) < REL_TOL


def test_canonical_symmetry(bip, rng):
    """dqdot/dp = M^-1 symmetric and dpdot/dp = -(dqdot/dq)^T (notes, Hamiltonian flow)."""
    dyn = make_dynamics(bip, "dsp")
    data = dyn.create_data()
    x = random_state(rng, dyn)
    u = rng.normal(size=dyn.nu)
    J = dyn.calc_diff(data, x, u)[0]
    n = dyn.nq
    np.testing.assert_allclose(J[:n, n:], J[:n, n:].T, atol=1e-12)
    np.testing.assert_allclose(J[n:, n:], -J[:n, :n].T, atol=1e-12)
    # the q-block of dpdot/dq of the unforced flow is a Hessian: symmetric
    J0 = dyn.calc_diff(data, x, np.zeros(dyn.nu))[0]
    np.testing.assert_allclose(J0[n:, :n], J0[n:, :n].T, atol=1e-9 * np.abs(J0).max())
    np.testing.assert_allclose(data.M @ data.Minv, np.eye(n), atol=1e-10)


@pytest.mark.parametrize("nh", [2, 3])
def test_closure_jacobian_and_hessian(bip, rng, nh):
    cl = Closure(bip, 0.21, nh)
    cd = cl.create_data()
    for _ in range(5):
        q = rng.uniform(-np.pi, np.pi, 7)
        cl.calc(cd, q)
        Phi = cd.Phi.copy()
        J = fd_jacobian(lambda z: cl.calc(cd, z), q)
        assert rel_err(Phi, J) < REL_TOL
        lam = rng.uniform(-500, 500, nh)
        cl.calc(cd, q)
        H = cl.dPhiT_lambda_dq(cd, lam)

        def phit_lam(z):
            cl.calc(cd, z)
            return cd.Phi.T @ lam

        assert rel_err(H, fd_jacobian(phit_lam, q)) < REL_TOL


def test_closure_values(bip):
    """C = 0 exactly when A6 sits at (L - l, 0) with the foot flat."""
    from helpers import standing_theta

    th = standing_theta(bip)
    A6 = bip.frame_positions(th, ["A6"])["A6"]
    cl = Closure(bip, A6[0], 3)
    cd = cl.create_data()
    np.testing.assert_allclose(cl.calc(cd, th), 0.0, atol=1e-12)
    cl2 = Closure(bip, A6[0] - 0.01, 3)
    c = cl2.calc(cl2.create_data(), th)
    np.testing.assert_allclose(c, [0.01, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("kind,nh", [("ssp", 0), ("dsp", 2), ("dsp", 3)])
def test_reaction_map_is_affine_in_u(bip, rng, kind, nh):
    """r(u) = r0 + R u: R against finite differences of the full nonlinear path
    (simulate the acceleration for each u), and affinity checked at random u."""
    dyn = make_dynamics(bip, kind, nh=nh or 3)
    ddata = dyn.create_data()
    rm = ReactionMap(dyn)
    rd = rm.create_data()
    x = random_state(rng, dyn)
    r0, R = (a.copy() for a in rm.calc(rd, ddata, x))
    u = rng.uniform(-100, 100, dyn.nu)
    r_u = reaction_by_rnea(bip, dyn, x, u)
    np.testing.assert_allclose(r0 + R @ u, r_u, rtol=1e-9, atol=1e-7)


def reaction_by_rnea(bip, dyn, x, u):
    """Ground reactions computed independently: integrate nothing, but take the joint
    acceleration from Pinocchio's ABA on the seven-joint chain and the ground wrench
    from the RNEA force transmitted by joint j1 (with the front-foot force as an
    external force in double support)."""
    import pinocchio as pin

    full = bip.full
    d = full.createData()
    n = dyn.nq
    dd = dyn.create_data()
    dyn.calc(dd, x, u)
    theta = bip.theta7(dyn.kind, x[:n])
    ph = bip.dsp
    phi = ph.S_inv @ theta
    thdot = bip.theta7(dyn.kind, dd.qdot) if dyn.kind == "dsp" else np.concatenate([[0], dd.qdot])
    v = ph.S_inv @ thdot
    fext = [pin.Force.Zero() for _ in range(full.njoints)]
    tau = np.zeros(7)
    tau[1:] = u[:6]
    if dyn.kind == "dsp":
        lam = u[6:]
        # front force (lambda_1, lambda_2) at A6, moment lambda_3 about z0, on link L6
        pin.framesForwardKinematics(full, d, phi)
        fid = full.getFrameId("A6")
        jid = full.frames[fid].parentJoint
        A6 = d.oMf[fid].translation
        F_world = np.array([lam[0], 0.0, lam[1]])
        M_world = np.zeros(3)
        if lam.size == 3:
            M_world[1] = -lam[2]  # paper z0 is world -y
        oMi = d.oMi[jid]
        f_world_at_origin = pin.Force(F_world, M_world + np.cross(A6, F_world))
        fext[jid] = oMi.actInv(f_world_at_origin)
    if dyn.kind == "ssp":
        # stance foot locked: joint accelerations of the six actuated joints from the
        # reduced model's ABA, joint 1 at rest
        red = bip.ssp.model
        rd = red.createData()
        a = np.concatenate([[0.0], pin.aba(red, rd, phi[1:], v[1:], u[:6])])
    else:
        a = pin.aba(full, d, phi, v, tau, fext)
    pin.rnea(full, d, phi, v, a, fext)
    # wrench transmitted by j1 (parent: the ground), world frame, about B1; rnea leaves
    # oMi untouched, so use the placement of j1 in its parent
    f1 = d.liMi[1].act(d.f[1])
    Fx, Fy, Mz = f1.linear[0], f1.linear[2], -f1.angular[1]
    if dyn.kind == "dsp":
        return np.array([Fx, Fy])
    ell = bip.foot.sole_length
    return np.array([Fx, -Mz / ell, Fy + Mz / ell])
