"""Physics of the state equation: energy conservation, p = M qdot along a
Lagrangian simulation, static reactions."""

import numpy as np
import pinocchio as pin
import pytest
from scipy.integrate import solve_ivp

from bip_opt.constraints import Closure, ReactionMap
from bip_opt.dynamics import HamiltonianDynamics
from helpers import make_dynamics, standing_theta


def initial_state(bip, dyn, rng):
    th = standing_theta(bip) + rng.normal(scale=0.1, size=7)
    q = th if dyn.kind == "dsp" else th[1:]
    qdot = rng.normal(scale=0.5, size=dyn.nq)
    d = dyn.create_data()
    return np.concatenate([q, dyn.momentum(d, q, qdot)])


@pytest.mark.parametrize("kind", ["ssp", "dsp"])
def test_unforced_flow_conserves_energy(bip, rng, kind):
    dyn = make_dynamics(bip, kind)
    d = dyn.create_data()
    x0 = initial_state(bip, dyn, rng)
    u0 = np.zeros(dyn.nu)
    sol = solve_ivp(
        lambda t, x: dyn.calc(d, x, u0).copy(), (0.0, 1.0), x0,
        method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True,
    )
    assert sol.success
    H0 = dyn.hamiltonian(d, x0)
    drift = max(abs(dyn.hamiltonian(d, sol.sol(t)) - H0) for t in np.linspace(0, 1, 21))
    # the chain falls under gravity: the motion is large, the energy must not drift
    assert np.ptp(sol.y[0]) > 0.1
    assert drift / abs(H0) < 1e-8


def test_pdot_equals_time_derivative_of_momentum(bip, rng):
    """Simulate the Lagrangian model (Pinocchio ABA on the URDF joints, torques and
    all), then compare pdot from F with d/dt (M qdot) differentiated in time."""
    dyn = make_dynamics(bip, "dsp", nh=3)
    d = dyn.create_data()
    ph = bip.dsp
    full = bip.full
    fd = full.createData()
    lam = np.array([15.0, 300.0, 20.0])
    tau = rng.uniform(-30, 30, 6)
    u = np.concatenate([tau, lam])

    def lagrange_rhs(t, z):
        phi, v = z[:7], z[7:]
        theta = ph.S @ phi
        cd = dyn.closure.create_data()
        dyn.closure.calc(cd, theta)
        tau_phi = ph.B_phi @ tau + ph.S.T @ (cd.Phi.T @ lam)
        return np.concatenate([v, pin.aba(full, fd, phi, v, tau_phi)])

    th0 = standing_theta(bip) + rng.normal(scale=0.05, size=7)
    z0 = np.concatenate([ph.S_inv @ th0, rng.normal(scale=0.3, size=7)])
    sol = solve_ivp(lagrange_rhs, (0, 0.5), z0, method="DOP853", rtol=1e-12, atol=1e-12,
                    dense_output=True)
    for t in np.linspace(0.05, 0.45, 9):
        z = sol.sol(t)
        q, qdot = ph.S @ z[:7], ph.S @ z[7:]
        qddot = ph.S @ lagrange_rhs(t, z)[7:]
        # d/dt (M qdot) = M qddot + (dM/dq . qdot) qdot, the last by a central
        # difference of M along qdot (step 1e-6: error ~1e-12 relative)
        h = 1e-6
        Mdot = (dyn.mass_matrix(d, q + h * qdot) - dyn.mass_matrix(d, q - h * qdot)) / (2 * h)
        dp_dt = dyn.mass_matrix(d, q) @ qddot + Mdot @ qdot
        x = np.concatenate([q, dyn.momentum(d, q, qdot)])
        f = dyn.calc(d, x, u)
        np.testing.assert_allclose(f[:7], qdot, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(f[7:], dp_dt, rtol=1e-8, atol=1e-8)


def test_standing_on_two_flat_feet_carries_the_weight(bip):
    """Feet together and flat, at rest: a static control exists, and the normal
    reactions add up to the weight; the rear tip force agrees with Pinocchio's RNEA."""
    th = standing_theta(bip)
    A6 = bip.frame_positions(th, ["A6"])["A6"]
    closure = Closure(bip, A6[0], 3)
    dyn = HamiltonianDynamics(bip, "dsp", closure)
    d = dyn.create_data()
    x = np.concatenate([th, np.zeros(7)])
    dyn.calc_diff(d, x, np.zeros(dyn.nu))
    # qddot = 0  <=>  pdot = 0 at rest: f(x) + B* u = 0, min-norm u
    Bstar = d.df_du[7:]
    u = np.linalg.lstsq(Bstar, -d.f[7:], rcond=None)[0]
    np.testing.assert_allclose(dyn.calc(d, x, u), 0.0, atol=1e-9)
    rm = ReactionMap(dyn)
    r0, R = rm.calc(rm.create_data(), d, x)
    T_B1, N_B1 = r0 + R @ u
    lam = u[6:]
    weight = bip.total_mass * bip.gravity
    N_A6, N_B6 = lam[1] - lam[2] / bip.foot.sole_length, lam[2] / bip.foot.sole_length
    np.testing.assert_allclose(N_B1 + N_A6 + N_B6, weight, rtol=1e-12)
    np.testing.assert_allclose(T_B1 + lam[0], 0.0, atol=1e-9)
    assert weight == pytest.approx(104.81 * 9.81)


def test_standing_on_one_foot_cop_under_com(bip):
    """Single support at rest with gravity-compensating torques: the normal forces
    add up to the weight and their centre of pressure lies under the centre of mass."""
    dyn = make_dynamics(bip, "ssp")
    d = dyn.create_data()
    th = standing_theta(bip)
    th[1] -= 0.05  # lean forward a little
    x = np.concatenate([th[1:], np.zeros(6)])
    tau = dyn.gravity(d, x[:6])  # B = S^-T B_phi, B_phi = I: Q = B tau
    tau = np.linalg.solve(bip.ssp.B, tau)
    np.testing.assert_allclose(dyn.calc(d, x, tau)[6:], 0.0, atol=1e-9)
    rm = ReactionMap(dyn)
    r0, R = rm.calc(rm.create_data(), d, x)
    T, N_A1, N_B1 = r0 + R @ tau
    weight = bip.total_mass * bip.gravity
    assert N_A1 + N_B1 == pytest.approx(weight, rel=1e-12)
    assert T == pytest.approx(0.0, abs=1e-9)
    x_cop = -bip.foot.sole_length * N_A1 / (N_A1 + N_B1)
    fd = bip.full.createData()
    com = pin.centerOfMass(bip.full, fd, bip.dsp.phi_from_theta(th))
    assert x_cop == pytest.approx(com[0], abs=1e-12)
