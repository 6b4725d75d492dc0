"""Maps between the paper's absolute angles and Pinocchio's joint angles."""

import numpy as np
import pinocchio as pin
import pytest

from helpers import make_dynamics


@pytest.mark.parametrize("kind", ["ssp", "dsp"])
def test_maps_round_trip(bip, rng, kind):
    ph = bip.phase(kind)
    th = rng.uniform(-3, 3, ph.nq)
    np.testing.assert_allclose(ph.theta_from_phi(ph.phi_from_theta(th)), th, atol=1e-14)
    w = rng.normal(size=ph.nq)
    np.testing.assert_allclose(ph.thetadot_from_phidot(ph.phidot_from_thetadot(w)), w, atol=1e-14)
    np.testing.assert_allclose(ph.p_theta_from_p_phi(ph.p_phi_from_p_theta(w)), w, atol=1e-13)
    np.testing.assert_allclose(ph.Q_theta_from_tau_phi(ph.tau_phi_from_Q_theta(w)), w, atol=1e-13)


def test_absolute_angles_are_link_directions(bip, rng):
    """theta_i is the direction of x_i = O_i O_{i+1} / r_i read from the frames."""
    th = rng.uniform(-3, 3, 7)
    P = bip.frame_positions(th)
    pairs = {0: ("O1", "O2", 0.188), 1: ("O2", "O3", 0.41), 2: ("O3", "O4", 0.41),
             3: ("O4", "O5", 0.41), 4: ("O5", "O6", 0.41)}
    for i, (a, b, r) in pairs.items():
        d = P[b] - P[a]
        assert np.linalg.norm(d) == pytest.approx(r, abs=1e-12)
        np.testing.assert_allclose(d / r, [np.cos(th[i]), np.sin(th[i])], atol=1e-12)
    # x6 runs from the ankle O6 to the heel A6 (eqs 21, 24)
    d = P["A6"] - P["O6"]
    np.testing.assert_allclose(d / np.linalg.norm(d), [np.cos(th[5]), np.sin(th[5])], atol=1e-12)
    # x7 is the trunk axis from the hip: its centre is at a7 x7 + b7 y7
    g = P["G7"] - P["O7"]
    c, s = np.cos(th[6]), np.sin(th[6])
    np.testing.assert_allclose(g, 0.391 * np.array([c, s]) + 0.029 * np.array([-s, c]), atol=1e-12)


def test_momentum_and_force_maps_are_covariant(bip, rng):
    """p and Q transform so that p . qdot and Q . qdot (power) are invariant."""
    ph = bip.dsp
    dyn = make_dynamics(bip, "dsp")
    d = dyn.create_data()
    th = rng.uniform(-3, 3, 7)
    thdot = rng.normal(size=7)
    p = dyn.momentum(d, th, thdot)
    phi, phidot = ph.phi_from_theta(th), ph.phidot_from_thetadot(thdot)
    M_phi = pin.crba(ph.model, ph.model.createData(), phi)
    M_phi = np.triu(M_phi) + np.triu(M_phi, 1).T
    np.testing.assert_allclose(ph.p_phi_from_p_theta(p), M_phi @ phidot, rtol=1e-12, atol=1e-12)
    tau = rng.normal(size=7)
    assert ph.Q_theta_from_tau_phi(tau) @ thdot == pytest.approx(tau @ phidot, rel=1e-12)


def test_paper_torques_and_relative_angles(bip):
    from helpers import standing_theta

    th = standing_theta(bip)
    rel = bip.relative_angles(th)
    # straight legs, upright trunk: knees and hips at zero, front ankle flat
    np.testing.assert_allclose(rel[[1, 4]], 0.0, atol=1e-15)
    assert rel[5] == pytest.approx(bip.theta6_flat + np.pi / 2)
    assert -bip.foot.gamma <= rel[5] <= 0.0  # eq. (25) holds for a flat foot
    T = bip.paper_torques(np.arange(1.0, 7.0))
    np.testing.assert_allclose(T, [-1, -2, -3, 4, 5, 6])
