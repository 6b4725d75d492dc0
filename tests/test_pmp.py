"""The maximum-principle system of a piece (bip_opt.pmp).

References:
* the closed-form planar model against Pinocchio (CRBA, generalized gravity, frames);
* xdot against Pinocchio's Hamiltonian dynamics, the reactions against Pinocchio's
  momentum balance (ReactionMap);
* the adjoint against a central difference of the Lagrangian H - mu^T c computed
  with Pinocchio (independent of the closed forms);
* the exact node Jacobian against central differences of the node function;
* maximality of the pointwise QP (KKT), agreement with ProxSuite, elastic rows;
* purity: no result depends on the order of evaluation or on the active-set cache.
"""

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from bip_opt.constraints import Closure, ReactionMap
from bip_opt.control import PointwiseQP, QPResult, kkt_residual
from bip_opt.dynamics import HamiltonianDynamics
from bip_opt.gait.config import load_config
from bip_opt.gait.phase import piece_spec
from bip_opt.gait.transitions import heel_touch_state, toe_off_state
from bip_opt.planar import PlanarChain
from bip_opt.pmp import Piece, StageParams
from bip_opt.terrain import Zone

KINDS = [("ssp", 0), ("dsp", 2), ("dsp", 3)]
EXACT = [("dsp", 2), ("dsp", 3)]
HEEL_X = 0.5 - 0.29


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def chain(bip):
    return PlanarChain(bip)


def obstacles_under_swing_foot(L):
    """A box and a bell under the swing foot of the toe-off posture (its sole lies on
    [-L - 0.29, -L]): sole points and top corners in violation at many nodes."""
    return (Zone("box", -L - 0.2, -L - 0.12, 0.1, 0.02, corners=True, unit=2e-4),
            Zone("bell", -L - 0.1, -L + 0.05, 0.08, corners=True))


def make_piece(bip, chain, cfg, kind, nh, closure="penalty", obstacles=False):
    if kind == "ssp":
        L = cfg.gait.step_length_m
        zones = obstacles_under_swing_foot(L) if obstacles else ()
        return Piece(bip, chain, piece_spec(bip, cfg, "ssp", curve=(-L, L - bip.foot.sole_length), obstacles=zones))
    return Piece(bip, chain, replace(piece_spec(bip, cfg, "dsp", nh, HEEL_X), closure=closure))


def pinocchio_dynamics(bip, piece):
    closure = Closure(bip, piece.spec.heel_x, piece.nh) if piece.kind == "dsp" else None
    return HamiltonianDynamics(bip, piece.kind, closure)


def node_points(bip, cfg, piece, rng, K):
    """States near the gait (a transition state, perturbed) and costates at scale."""
    st = heel_touch_state(bip, cfg) if piece.kind == "dsp" else toe_off_state(bip, cfg)
    x0 = st.phase_x(pinocchio_dynamics(bip, piece))
    n = piece.n
    X = x0 + np.concatenate([rng.normal(scale=0.05, size=(K, n)), rng.normal(scale=1.0, size=(K, n))], axis=1)
    W = np.concatenate([rng.normal(scale=300.0, size=(K, n)), rng.normal(scale=30.0, size=(K, n))], axis=1)
    return np.concatenate([X, W], axis=1)


def test_planar_model_matches_pinocchio(bip, chain, rng):
    """M, dV/dtheta, the points and dM/dtheta_k (through N) against Pinocchio."""
    full, data, ph = bip.full, bip.full.createData(), bip.dsp
    for _ in range(20):
        theta = rng.uniform(-np.pi, np.pi, 7)
        phi = ph.phi_from_theta(theta)
        M_pin = ph.S_inv.T @ pin.crba(full, data, phi) @ ph.S_inv
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        c, s = chain.trig(theta)
        M, N, Mo = chain.mass_terms(c, s)
        np.testing.assert_allclose(M, M_pin, rtol=0, atol=1e-12 * np.abs(M_pin).max())
        G_pin = ph.S_inv.T @ pin.computeGeneralizedGravity(full, data, phi)
        np.testing.assert_allclose(chain.potential_gradient(c, s)[0], G_pin, rtol=0, atol=1e-10)
        # dM_kl/dtheta_k = N_kl: central difference of the closed form M itself
        k, h = rng.integers(7), 1e-6
        e = np.zeros(7)
        e[k] = h
        dM = (chain.mass_terms(*chain.trig(theta + e))[0] - chain.mass_terms(*chain.trig(theta - e))[0]) / (2 * h)
        np.testing.assert_allclose(dM[k, :], N[k, :], atol=1e-8)
        pin.framesForwardKinematics(full, data, phi)
        for name in chain.points:
            t = data.oMf[full.getFrameId(name)].translation
            np.testing.assert_allclose(chain.point(name, c, s), t[[0, 2]], atol=1e-13)


@pytest.mark.parametrize("kind,nh", KINDS)
def test_state_equation_and_reactions_match_pinocchio(bip, chain, cfg, rng, kind, nh):
    piece = make_piece(bip, chain, cfg, kind, nh)
    Y = node_points(bip, cfg, piece, rng, 12)
    ev = piece.evaluate(np.zeros(len(Y)), Y, StageParams("t", 150.0, 150.0))
    dyn, dd, rm, rd = _pinocchio_kernels(bip, piece)
    for j, y in enumerate(Y):
        x = y[: piece.nx]
        np.testing.assert_allclose(ev.ydot[j, : piece.nx], dyn.calc(dd, x, ev.u[j]), rtol=1e-11, atol=1e-9)
        r0, R = rm.calc(rd, dd, x)
        np.testing.assert_allclose(ev.reactions[j], r0 + R @ ev.u[j], rtol=1e-10, atol=1e-8)


def _pinocchio_penalty(bip, piece, q, r_S, r_h):
    """r_S psi_S + r_h psi_h from Pinocchio's frames (independent of pmp's closed forms)."""
    sp = piece.spec
    theta = bip.theta7(piece.kind, q)
    rel = bip.relative_angles(theta)
    val = 0.0
    bounds = {1: (0.0, sp.rear_knee_max), 4: (sp.front_knee_min, 0.0), 5: (-bip.foot.gamma, 0.0)}
    for j, (lo, hi) in bounds.items():
        for v in (lo - rel[j], rel[j] - hi):
            val += 0.5 * r_S * (max(v, 0.0) / sp.joint_unit) ** 2
    pos = bip.frame_positions(theta, piece.points)
    for name in piece.points:
        X, Yp = pos[name]
        best = -np.inf
        for z in piece.curves:
            a, b, h = z.a, z.b, z.height
            if z.shape == "bell":
                f = h * ((X - a) * (b - X) / (0.5 * (b - a)) ** 2) ** 2 if a < X < b else 0.0
            else:  # hand-written: flat over [a - m, b + m], quartic shoulders a margin wide
                m = z.margin
                d = max(a - m - X, X - b - m, 0.0) / m
                f = (h + m) * (1 - d * d) ** 2 if d < 1 else 0.0
            best = max(best, (f - Yp) / (sp.clearance_unit if z.unit is None else z.unit))
        val += 0.5 * r_S * max(best, 0.0) ** 2
    if piece.corners:  # each corner under the line A6-B6 where the sole spans it
        ends = bip.frame_positions(theta, ("A6", "B6"))
        (xa, ya), (xb, yb) = ends["A6"], ends["B6"]
        for (xc, yc), unit in piece.corners:
            t = (xc - xa) / (xb - xa)
            v = 4 * t * (1 - t) * (yc - (ya + t * (yb - ya))) if (xb > xa and 0 < t < 1) else 0.0
            val += 0.5 * r_S * (max(v, 0.0) / unit) ** 2
    if piece.nh:
        cl = Closure(bip, sp.heel_x, piece.nh)
        C = cl.calc(cl.create_data(), q)
        val += 0.5 * r_h * float(np.sum((C / piece.closure_scale) ** 2))
    return val


def _assert_adjoint(wdot, lagrangian, x):
    """wdot = -dL/dx by central differences (h = 1e-6 (1 + |x|)); L ~ |w| |F| ~ 1e5, so
    the differences' error is ~1e-4 absolute: 1e-6 relative to the largest component."""
    g = np.zeros(x.size)
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = 1e-6 * (1 + abs(x[k]))
        g[k] = (lagrangian(x + e) - lagrangian(x - e)) / (2 * e[k])
    np.testing.assert_allclose(wdot, -g, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(g).max()))


def _pinocchio_kernels(bip, piece):
    """Pinocchio's dynamics and reaction map of the piece, each with its data."""
    dyn = pinocchio_dynamics(bip, piece)
    rm = ReactionMap(dyn)
    return dyn, dyn.create_data(), rm, rm.create_data()


@pytest.mark.parametrize("kind,nh,obstacles", [k + (False,) for k in KINDS] + [("ssp", 0, True)])
def test_adjoint_is_minus_dL_dx(bip, chain, cfg, rng, kind, nh, obstacles):
    """wdot = -d/dx [w^T F(x, u) - L(x, u) - mu^T c(x, u)] at fixed (w, u, mu), the
    Lagrangian built from Pinocchio's dynamics and reaction map; the mixed-constraint
    term must be exercised (an active reaction row) at some of the nodes.  With
    obstacles (a box and a bell under the swing foot) the zones' penalty, sole points
    and top corners, must be active at some nodes too."""
    piece = make_piece(bip, chain, cfg, kind, nh, obstacles=obstacles)
    params = StageParams("t", 150.0, 150.0)
    Y = node_points(bip, cfg, piece, rng, 10)
    ev = piece.evaluate(np.zeros(len(Y)), Y, params)
    dyn, dd, rm, rd = _pinocchio_kernels(bip, piece)
    nx, n = piece.nx, piece.n
    mixed = 0
    for j, y in enumerate(Y):
        w, u, zE = y[nx:], ev.u[j], ev.z_rows[j, : piece.nE]
        mixed += bool(np.any(zE != 0))

        def lagrangian(x):
            F = dyn.calc(dd, x, u)
            r0, R = rm.calc(rd, dyn.create_data(), x)
            pen = _pinocchio_penalty(bip, piece, x[:n], params.r_S, params.r_h)
            return w @ F - 0.5 * u @ (piece.D * u) - pen - zE @ (piece.E @ (r0 + R @ u))

        _assert_adjoint(ev.ydot[j, nx:], lagrangian, y[:nx])
    assert mixed > 0, "no node with an active reaction row: the mixed term was not tested"
    if obstacles:
        terms = piece.penalty_terms(piece.kinematics(Y[:, :n]), params.r_S, 0.0)
        active = [int(np.count_nonzero(np.any(v != 0, axis=1))) for _, v, _ in terms[-2:]]  # the sole points, the corners
        assert len(active) == 2 and min(active) >= 3, f"nodes with the points', the corners' penalty active: {active}"


def _jacobian_error(piece, t, Y, params, ev, rel_step):
    """Per node: max |central differences - ev.jac| / max |ev.jac|, the active sets of
    ``ev`` fixed (a step that changes the active set of a row fails the test)."""
    act = (ev.act_row, ev.act_box)
    J_fd = np.zeros_like(ev.jac)
    for k in range(piece.ny):
        h = rel_step * (1 + np.abs(Y[:, k]))
        Yp, Ym = Y.copy(), Y.copy()
        Yp[:, k] += h
        Ym[:, k] -= h
        ep, em = piece.evaluate(t, Yp, params, act=act), piece.evaluate(t, Ym, params, act=act)
        J_fd[:, :, k] = (ep.ydot - em.ydot) / (2 * h[:, None])
    return np.abs(J_fd - ev.jac).max(axis=(1, 2)) / np.abs(ev.jac).max(axis=(1, 2))


@pytest.mark.parametrize("kind,nh,obstacles", [k + (False,) for k in KINDS] + [("ssp", 0, True)])
def test_node_jacobian_matches_finite_differences(bip, chain, cfg, rng, kind, nh, obstacles):
    """The exact Jacobian (complex step, active sets fixed) against central differences
    of the node function with the same active sets.  Central differences with
    h = 1e-6 (1 + |y|) have error ~h^2 |f'''| + eps |f| / h, about 1e-9 relative here;
    1e-6 leaves a margin (measured 1e-10)."""
    piece = make_piece(bip, chain, cfg, kind, nh, obstacles=obstacles)
    params = StageParams("t", 150.0, 1e4)
    Y = node_points(bip, cfg, piece, rng, 16)
    t = np.zeros(len(Y))
    ev = piece.evaluate(t, Y, params, jac=True)
    err = _jacobian_error(piece, t, Y, params, ev, 1e-6)
    assert err.max() < 1e-6, err


@pytest.mark.parametrize("kind,nh", KINDS)
def test_pointwise_maximality_and_proxsuite(bip, chain, cfg, rng, kind, nh):
    """u* maximizes H over U(t, x): KKT residual <= 1e-9 at every node, and the same
    solution as ProxSuite's solve of the same QP (which stops at ~1e-8)."""
    piece = make_piece(bip, chain, cfg, kind, nh)
    params = StageParams("t", 150.0, 150.0)
    Y = node_points(bip, cfg, piece, rng, 40)
    ev = piece.evaluate(np.zeros(len(Y)), Y, params)
    g, G, lo, hi = piece.qp_problem(Y, params)
    qp = PointwiseQP(piece.nz, piece.n_rows, piece.Dz, box_lower=piece.z_lo, box_upper=piece.z_hi)
    for j in range(len(Y)):
        z = np.concatenate([ev.u[j], ev.slack[j]])
        sol = QPResult(z, ev.z_rows[j], ev.z_box[j], 0, None)
        assert kkt_residual(piece.Dz, g[j], G[j], lo[j], hi[j], piece.z_lo, piece.z_hi, sol) < 1e-9
        ref = qp.solve(g[j], G[j], lo[j], hi[j])
        np.testing.assert_allclose(z[: piece.nu], ref.u[: piece.nu], rtol=1e-6, atol=1e-5)
        assert np.all(np.abs(ev.u[j, :6]) <= piece.spec.torque_max + 1e-9)


def test_elastic_rows_exact_when_feasible(bip, chain, cfg, rng):
    """Where the reaction rows can be met, the elastic QP's slack is 0 and its u is the
    hard-constrained one (ProxSuite on the rows without slacks)."""
    piece = make_piece(bip, chain, cfg, "ssp", 0)
    params = StageParams("t", 150.0, 150.0)
    Y = node_points(bip, cfg, piece, rng, 10)
    ev = piece.evaluate(np.zeros(len(Y)), Y, params)
    g, G, lo, hi = piece.qp_problem(Y, params)
    nu = piece.nu
    hard = PointwiseQP(nu, piece.n_rows, piece.D, box_lower=piece.box_lo, box_upper=piece.box_hi)
    checked = 0
    for j in range(len(Y)):
        if ev.slack[j].max() > 0:
            continue
        checked += 1
        ref = hard.solve(g[j, :nu], G[j, :, :nu], lo[j], hi[j])
        np.testing.assert_allclose(ev.u[j], ref.u, rtol=1e-6, atol=1e-5)
    assert checked >= 5


@pytest.mark.parametrize("kind,nh", KINDS)
def test_node_function_is_pure(bip, chain, cfg, rng, kind, nh):
    """The same nodes evaluated in another order, one at a time, or with a stale
    active-set cache give the same results (the QP solution is verified optimal)."""
    piece = make_piece(bip, chain, cfg, kind, nh)
    params = StageParams("t", 150.0, 150.0)
    Y = node_points(bip, cfg, piece, rng, 20)
    t = np.zeros(len(Y))
    ref = piece.evaluate(t, Y, params)
    perm = rng.permutation(len(Y))
    other = piece.evaluate(t, Y[perm], params)
    np.testing.assert_allclose(other.ydot, ref.ydot[perm], rtol=1e-13, atol=1e-9)
    stale = (np.roll(ref.act_row, 3, axis=0), np.roll(ref.act_box, 3, axis=0))
    cached = piece.evaluate(t, Y, params, act=stale)
    np.testing.assert_allclose(cached.ydot, ref.ydot, rtol=1e-13, atol=1e-9)
    for j in (0, 7):
        single = piece.evaluate(t[j:j + 1], Y[j:j + 1], params)
        np.testing.assert_allclose(single.ydot[0], ref.ydot[j], rtol=1e-13, atol=1e-9)


def test_piece_rejects_bad_closure_size(bip, chain, cfg):
    with pytest.raises(ValueError, match="closure size"):
        Piece(bip, chain, piece_spec(bip, cfg, "dsp", 4, HEEL_X))
    with pytest.raises(ValueError, match="no closure"):
        Piece(bip, chain, piece_spec(bip, cfg, "ssp", 3))


def _closure_acceleration(bip, piece, x, u):
    """d2C/dt2 by Pinocchio: the classical acceleration of the frame A6 and theta_6's,
    the accelerations from ABA with the closure forces Phi^T lambda."""
    dyn = pinocchio_dynamics(bip, piece)
    d = dyn.create_data()
    ph = bip.dsp
    n = piece.n
    q, qdot = x[:n], dyn.calc(d, x, u)[:n]
    phi, v = ph.S_inv @ q, ph.S_inv @ qdot
    cl = Closure(bip, piece.spec.heel_x, piece.nh)
    cd = cl.create_data()
    cl.calc(cd, q)
    tau = ph.B_phi @ u[:6] + ph.S.T @ (cd.Phi.T @ u[6:])
    m, data = ph.model, ph.model.createData()
    a = pin.aba(m, data, phi, v, tau)
    pin.forwardKinematics(m, data, phi, v, a)
    acc = pin.getFrameClassicalAcceleration(m, data, m.getFrameId("A6"), pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    out = [acc.linear[0], acc.linear[2]]
    if piece.nh == 3:
        out.append((ph.S @ a)[5])
    return np.array(out)


@pytest.mark.parametrize("kind,nh", EXACT)
def test_exact_closure_rows(bip, chain, cfg, rng, kind, nh):
    """Exact closure: u* makes d2C/dt2 = 0 (Pinocchio's classical acceleration of A6),
    and the adjoint is -dL/dx with L = H - mu^T c, the closure rows included."""
    piece = make_piece(bip, chain, cfg, kind, nh, closure="exact")
    assert piece.nc == nh and piece.n_rows == piece.nE + nh + piece.A_c.shape[0]
    params = StageParams("t", 150.0, 0.0)
    Y = node_points(bip, cfg, piece, rng, 8)
    ev = piece.evaluate(np.zeros(len(Y)), Y, params)
    dyn, dd, rm, rd = _pinocchio_kernels(bip, piece)
    nx, n, nE = piece.nx, piece.n, piece.nE
    for j, y in enumerate(Y):
        x, w, u = y[:nx], y[nx:], ev.u[j]
        np.testing.assert_allclose(_closure_acceleration(bip, piece, x, u), 0.0, atol=1e-8)
        zE, zc = ev.z_rows[j, :nE], ev.z_rows[j, nE:nE + nh]

        def lagrangian(xx):
            F = dyn.calc(dd, xx, u)
            r0, R = rm.calc(rd, dyn.create_data(), xx)
            pen = _pinocchio_penalty(bip, piece, xx[:n], params.r_S, 0.0)
            return (w @ F - 0.5 * u @ (piece.D * u) - pen - zE @ (piece.E @ (r0 + R @ u))
                    - zc @ _closure_acceleration(bip, piece, xx, u))

        _assert_adjoint(ev.ydot[j, nx:], lagrangian, x)


@pytest.mark.parametrize("kind,nh", EXACT)
def test_exact_closure_jacobian(bip, chain, cfg, rng, kind, nh):
    """As test_node_jacobian_matches_finite_differences, with the closure rows.  At these
    random states some front-foot rows cannot be met and give way (slack 380-820 N at a
    weight of 1e6 per N), so the differences' round-off eps 1e6 |f| / h is larger: h = 1e-5
    (measured error 2e-7; at h = 1e-6 and 1e-7 it grows like 1/h, 2.5e-6 and 2e-5)."""
    piece = make_piece(bip, chain, cfg, kind, nh, closure="exact")
    params = StageParams("t", 150.0, 0.0)
    Y = node_points(bip, cfg, piece, rng, 8)
    t = np.zeros(len(Y))
    ev = piece.evaluate(t, Y, params, jac=True)
    err = _jacobian_error(piece, t, Y, params, ev, 1e-5)
    assert err.max() < 1e-6, err
