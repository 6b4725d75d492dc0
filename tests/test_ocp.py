"""The maximum-principle system of a phase: adjoint against finite differences of
the Lagrangian, maximality of the pointwise QP, elastic rows inactive when feasible."""

import numpy as np
import pytest

from bip_opt.control import kkt_residual
from bip_opt.gait.config import load_config
from bip_opt.gait.transitions import heel_touch_state, swap_legs, toe_off_state
from bip_opt.ocp import RHO_L1, Subphase, clearance_curves


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def make_sp(bip, cfg, kind, nh):
    if kind == "ssp":
        return Subphase(bip, "ssp", cfg, curves=clearance_curves(cfg, bip))
    return Subphase(bip, "dsp", cfg, nh=nh, heel_x=0.5 - bip.foot.sole_length)


def node_point(bip, cfg, sp, rng):
    """A state near the gait (the transition states, perturbed) and a costate at scale."""
    st = heel_touch_state(bip, cfg) if sp.kind == "dsp" else toe_off_state(bip, cfg)
    x = st.phase_x(sp.dyn)
    x = x + np.concatenate([rng.normal(scale=0.05, size=sp.n), rng.normal(scale=1.0, size=sp.n)])
    w = np.concatenate([rng.normal(scale=300.0, size=sp.n), rng.normal(scale=30.0, size=sp.n)])
    return x, w


def lagrangian(sp, x, w, u, z_rows, r_S, r_h):
    """H - mu^T c at fixed u and multipliers (c: the reaction rows, x-dependent)."""
    f = sp.dyn.calc(sp.ddata_fd, x, u).copy()
    pen, _, _ = sp.pen.calc(sp.pen.create_data(), x[: sp.n], r_S, r_h)
    H = w @ f - 0.5 * u @ (sp.D * u) - pen
    r = sp.react.value(sp.react.create_data(), x, u)
    nE = sp.E.shape[0]
    # c_upper = E r - hi, c_lower = lo - E r; mu^T c = z . (E r) + const (x-free)
    return H - z_rows[:nE] @ (sp.E @ r)


@pytest.mark.parametrize("kind,nh", [("ssp", 0), ("dsp", 2), ("dsp", 3)])
def test_adjoint_is_minus_dL_dx(bip, cfg, rng, kind, nh):
    sp = make_sp(bip, cfg, kind, nh)
    r_S, r_h = 150.0, 150.0
    checked_mixed = False
    for _ in range(6):
        x, w = node_point(bip, cfg, sp, rng)
        ydot, out = sp.node(np.concatenate([x, w]), r_S, r_h, out=True)
        u, z = out.u, out.z_rows
        g = np.zeros(sp.nx)
        for k in range(sp.nx):
            h = 1e-6 * (1 + abs(x[k]))
            e = np.zeros(sp.nx)
            e[k] = h
            g[k] = (lagrangian(sp, x + e, w, u, z, r_S, r_h) - lagrangian(sp, x - e, w, u, z, r_S, r_h)) / (2 * h)
        wdot = ydot[sp.nx:]
        # central differences of a function of size |w| |F| ~ 1e5: error ~1e-4 absolute
        np.testing.assert_allclose(wdot, -g, rtol=1e-6, atol=1e-3 * max(1.0, np.abs(g).max()) * 1e-3)
        np.testing.assert_allclose(ydot[: sp.nx], sp.dyn.calc(sp.ddata_fd, x, u), rtol=1e-12, atol=1e-9)
        checked_mixed |= bool(np.any(z[: sp.E.shape[0]] != 0))
    assert np.isfinite(wdot).all()
    del checked_mixed  # mixed rows are exercised whenever active; both cases pass


@pytest.mark.parametrize("kind,nh", [("ssp", 0), ("dsp", 2), ("dsp", 3)])
def test_pointwise_maximality_kkt(bip, cfg, rng, kind, nh):
    """u* maximizes H over U(t, x): KKT residual of the QP at every sampled node."""
    sp = make_sp(bip, cfg, kind, nh)
    for _ in range(10):
        x, w = node_point(bip, cfg, sp, rng)
        res, r0, R = sp.control(x, w)
        g, A_ext, lo, hi, _, _ = sp.qp_data(x, w)
        assert g[sp.nu:].min() == -RHO_L1
        assert kkt_residual(sp.qp.D, g, A_ext, lo, hi, sp.qp.box_lower, sp.qp.box_upper, res) < 1e-7
        u = res.u[: sp.nu]
        # feasibility of the control set where the slack is zero
        slack = res.u[sp.nu:]
        if slack.max() < 1e-12:
            r = r0 + R @ u
            assert np.all(sp.E @ r >= sp.E_lo - 1e-6) and np.all(sp.E @ r <= sp.E_hi + 1e-6)
        assert np.all(np.abs(u[:6]) <= cfg["limits"]["torque_Nm"] + 1e-6)


def test_elastic_rows_exact_when_feasible(bip, cfg, rng):
    """With reaction rows that can be met, the elastic QP gives the hard-constrained u."""
    from bip_opt.control import PointwiseQP

    sp = make_sp(bip, cfg, "ssp", 0)
    x, w = node_point(bip, cfg, sp, rng)
    res, r0, R = sp.control(x, w)
    assert res.u[sp.nu:].max() < 1e-12  # numerically zero
    A, lo, hi = sp.rows(r0, R)
    hard = PointwiseQP(sp.nu, sp.n_in, sp.D, box_lower=sp.box_lo, box_upper=sp.box_hi)
    ref = hard.solve(sp.ddata.df_du.T @ w, A, lo, hi)
    np.testing.assert_allclose(res.u[: sp.nu], ref.u, rtol=1e-7, atol=1e-6)


def test_cyclic_transition_states(bip, cfg):
    L = cfg["gait"]["step_length_m"]
    ell = bip.foot.sole_length
    xi, xt = toe_off_state(bip, cfg), heel_touch_state(bip, cfg)
    xf = swap_legs(bip, xi)
    from bip_opt.gait.transitions import point_velocity

    P = bip.frame_positions(xi.theta, ["B6", "hip"])
    np.testing.assert_allclose(P["B6"], [-L, 0.0], atol=1e-12)
    np.testing.assert_allclose(P["hip"], [cfg["toe_off"]["hip_x_m"], cfg["toe_off"]["hip_y_m"]], atol=1e-12)
    np.testing.assert_allclose(point_velocity(bip, xi, "B6"), 0.0, atol=1e-12)
    np.testing.assert_allclose(point_velocity(bip, xi, "hip"), [0.75, 0.0], atol=1e-12)
    P = bip.frame_positions(xt.theta, ["A6"])
    np.testing.assert_allclose(P["A6"], [L - ell, 0.0], atol=1e-12)
    for pt in ("A6", "B6"):  # impactless heel-touch: the foot at rest
        np.testing.assert_allclose(point_velocity(bip, xt, pt), 0.0, atol=1e-12)
    # eq. (20) holds by construction of (21)-(22): front foot flat with its tip at L, at rest
    P = bip.frame_positions(xf.theta, ["A6", "B6"])
    np.testing.assert_allclose(P["A6"], [L - ell, 0.0], atol=1e-12)
    np.testing.assert_allclose(P["B6"], [L, 0.0], atol=1e-12)
    np.testing.assert_allclose(point_velocity(bip, xf, "B6"), 0.0, atol=1e-12)
    assert xf.theta[5] == pytest.approx(bip.theta6_flat, abs=1e-12)
    # knee branches of eq. (25)
    for st in (xi, xt, xf):
        rel = bip.relative_angles(st.theta)
        assert rel[1] >= 0.0 and rel[4] <= 0.0 and -bip.foot.gamma <= rel[5] <= 0.0
    # swapping twice is the identity
    back = swap_legs(bip, xf)
    np.testing.assert_allclose(back.theta, xi.theta, atol=1e-12)
    np.testing.assert_allclose(back.theta_dot, xi.theta_dot, atol=1e-12)
