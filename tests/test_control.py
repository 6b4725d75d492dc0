"""Tests of bip_opt.control: the pointwise maximization (47) of the Hamiltonian.

KKT residuals are the scaled ones of :func:`bip_opt.control.kkt_residuals`:
stationarity / max(1, |g|, |D u|), primal violation / max(1, |u|, |A u|),
complementarity = |min(mu / s_d, slack / s_p)| (both sides of every constraint).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from proxsuite import proxqp
from scipy.optimize import minimize

from bip_opt.control import (
    PointwiseQP,
    QPFailure,
    QPResult,
    clip_solution,
    kkt_residual,
    kkt_residuals,
    one_sided_multipliers,
    solve_along,
    solve_qp_batch,
)
from bip_opt.errors import BipOptError, DimensionError

INF = np.inf
SOLVED = proxqp.QPSolverOutput.PROXQP_SOLVED
TOL = 1e-9


def contact_qp(rng, nu, g_scale=None, D=None):
    """Random pointwise QP of the BIP contact type (feasible: u = 0 is admissible).

    Torque box |tau| <= tau_max; in double support the front-foot forces (T, N[, M])
    = u[6], u[7][, u[8]] with N >= 0 (box), |T| <= f N, 0 <= M <= ell N; the rear /
    stance-foot reaction r = r0 + R u kept with N >= 0, |T| <= f N and (nu != 8) the
    centre of pressure in [-lh, lt]; plus one double-sided row.  g at costate scale,
    log-uniform up to 1e5.
    """
    if D is None:
        D = rng.uniform(0.5, 2.0, nu)
    if g_scale is None:
        g_scale = 10.0 ** rng.uniform(0.0, 5.0)
    g = g_scale * rng.uniform(-1.0, 1.0, nu)
    tmax = rng.uniform(20.0, 300.0, 6)
    lb = np.full(nu, -INF)
    ub = np.full(nu, INF)
    lb[:6], ub[:6] = -tmax, tmax
    f = rng.uniform(0.3, 0.9)
    A, lo, up = [], [], []

    def row(a, low, high):
        A.append(a)
        lo.append(low)
        up.append(high)

    def e(**coef):
        a = np.zeros(nu)
        for k, v in coef.items():
            a[int(k[1:])] = v
        return a

    if nu >= 8:
        lb[7] = 0.0
        ub[7] = rng.choice([INF, rng.uniform(500.0, 5000.0)])
        row(e(i6=1.0, i7=-f), -INF, 0.0)  # T <= f N
        row(e(i6=1.0, i7=f), 0.0, INF)  # T >= -f N
        if nu == 9:
            lb[8] = 0.0
            row(e(i8=1.0, i7=-rng.uniform(0.05, 0.2)), -INF, 0.0)  # M <= ell N
    W = rng.uniform(200.0, 800.0)
    r0N = W * rng.uniform(0.3, 1.0)
    r0T = f * r0N * rng.uniform(-0.8, 0.8)
    lh, lt = rng.uniform(0.05, 0.1), rng.uniform(0.1, 0.2)
    r0M = r0N * rng.uniform(-0.8 * lh, 0.8 * lt)
    RT, RN, RM = rng.normal(0.0, 1.0, (3, nu)) * rng.uniform(0.2, 5.0, (3, 1))
    row(RN.copy(), -r0N, INF)  # N_r >= 0
    row(RT - f * RN, -INF, f * r0N - r0T)  # T_r <= f N_r
    row(RT + f * RN, -f * r0N - r0T, INF)  # T_r >= -f N_r
    if nu != 8:
        row(RM + lh * RN, -r0M - lh * r0N, INF)  # M_r >= -lh N_r
        row(RM - lt * RN, -INF, lt * r0N - r0M)  # M_r <= lt N_r
    i, j = rng.choice(6, 2, replace=False)
    P = rng.uniform(20.0, 200.0)
    row(e(**{f"i{i}": 1.0, f"i{j}": rng.uniform(-1.0, 1.0)}), -P, P)
    return dict(g=g, A=np.array(A), lower=np.array(lo), upper=np.array(up),
                box_lower=lb, box_upper=ub, D=np.asarray(D, dtype=float))


def solve_data(qp, d):
    return qp.solve(d["g"], d["A"], d["lower"], d["upper"], d["box_lower"], d["box_upper"])


def residuals(d, sol):
    return kkt_residuals(d["D"], d["g"], d["A"], d["lower"], d["upper"],
                         d["box_lower"], d["box_upper"], sol)


def one_sided_form(d):
    """c(u) = G u - h <= 0 of the 'maximize H s.t. c <= 0' form, order of QPResult.mu.

    c = [A u - upper; lower - A u; u - box_upper; box_lower - u] (absent sides: h = inf).
    """
    nu = d["g"].size
    I = np.eye(nu)
    G = np.vstack([d["A"], -d["A"], I, -I])
    h = np.concatenate([d["upper"], -d["lower"], d["box_upper"], -d["box_lower"]])
    return G, h


# --------------------------------------------------------------------------- KKT
@pytest.mark.parametrize("nu", [6, 8, 9])
def test_kkt_random_contact_qps(nu):
    rng = np.random.default_rng(100 + nu)
    D = rng.uniform(0.5, 2.0, nu)
    m = contact_qp(rng, nu, D=D)["A"].shape[0]
    qp = PointwiseQP(nu, m, D)
    worst, n_rows_active, n_box_active = 0.0, 0, 0
    for _ in range(200):
        d = contact_qp(rng, nu, D=D)
        sol = solve_data(qp, d)
        assert sol.status == SOLVED
        assert sol.u.shape == (nu,) and sol.z_rows.shape == (m,) and sol.z_box.shape == (nu,)
        worst = max(worst, residuals(d, sol)["max"])
        scale = max(1.0, np.abs(d["g"]).max())
        n_rows_active += np.any(np.abs(sol.z_rows) > 1e-6 * scale)
        n_box_active += np.any(np.abs(sol.z_box) > 1e-6 * scale)
    assert worst <= TOL, worst
    # the sample exercises active rows and active box entries, not only the interior
    assert n_rows_active >= 100 and n_box_active >= 100


def test_kkt_residual_detects_wrong_solutions():
    rng = np.random.default_rng(7)
    d = contact_qp(rng, 9, g_scale=1e4)
    qp = PointwiseQP(9, d["A"].shape[0], d["D"])
    sol = solve_data(qp, d)
    assert residuals(d, sol)["max"] <= TOL
    shifted = QPResult(sol.u + 1e-3 * np.abs(sol.u).max(), sol.z_rows, sol.z_box, 0, SOLVED)
    assert residuals(d, shifted)["max"] > 1e-6
    flipped = QPResult(sol.u, -sol.z_rows, sol.z_box, 0, SOLVED)
    assert np.any(sol.z_rows != 0) and residuals(d, flipped)["max"] > 1e-6
    bad_comp = QPResult(sol.u, sol.z_rows, sol.z_box + 1.0, 0, SOLVED)
    r = residuals(d, bad_comp)
    assert r["stationarity"] > 1e-6 or r["complementarity"] > 1e-6


# ------------------------------------------------------------------ clipping
@pytest.mark.parametrize("nu", [6, 8, 9])
def test_equals_clipping_without_rows(nu):
    rng = np.random.default_rng(200 + nu)
    D = rng.uniform(0.5, 2.0, nu)
    qp = PointwiseQP(nu, 0, D)
    n_clipped = 0
    for _ in range(100):
        g = 10.0 ** rng.uniform(0, 5) * rng.uniform(-1, 1, nu)
        tmax = rng.uniform(20, 300, nu)
        sol = qp.solve(g, box_lower=-tmax, box_upper=tmax)
        ref = clip_solution(g, D, -tmax, tmax)
        scale = max(1.0, np.abs(g).max())
        assert np.abs(sol.u - ref.u).max() <= TOL * max(1.0, np.abs(ref.u).max())
        assert np.abs(sol.z_box - ref.z_box).max() <= TOL * scale
        n_clipped += np.any(np.abs(ref.z_box) > 0)
    assert n_clipped >= 50


def test_equals_clipping_with_far_rows():
    rng = np.random.default_rng(300)
    nu = 9
    D = rng.uniform(0.5, 2.0, nu)
    qp = PointwiseQP(nu, 4, D)
    for _ in range(50):
        g = 10.0 ** rng.uniform(0, 5) * rng.uniform(-1, 1, nu)
        lb, ub = -rng.uniform(20, 300, nu), rng.uniform(20, 300, nu)
        A = rng.normal(size=(4, nu))
        # the box keeps |A u| <= sum|A_ij| 300 < 1e4: rows never active
        sol = qp.solve(g, A, np.full(4, -1e4), np.full(4, 1e4), lb, ub)
        ref = clip_solution(g, np.diag(D), lb, ub)
        assert np.abs(sol.u - ref.u).max() <= TOL * max(1.0, np.abs(ref.u).max())
        assert np.abs(sol.z_box - ref.z_box).max() <= TOL * max(1.0, np.abs(g).max())
        assert np.all(sol.z_rows == 0.0) or np.abs(sol.z_rows).max() <= TOL * np.abs(g).max()


# ---------------------------------------------------------- independent references
def enumerate_active_sets(H, g, G, h):
    """Global minimizer of 1/2 u^T H u - g^T u s.t. G u <= h by active-set enumeration."""
    n = g.size
    best, best_val = None, np.inf
    finite = np.isfinite(h)
    G, h = G[finite], h[finite]
    for k in range(n + 1):
        for S in itertools.combinations(range(len(h)), k):
            S = list(S)
            if k and np.linalg.matrix_rank(G[S]) < k:
                continue
            K = np.block([[H, G[S].T], [G[S], np.zeros((k, k))]])
            x = np.linalg.solve(K, np.concatenate([g, h[S]]))[:n]
            if np.all(G @ x <= h + 1e-9 * max(1.0, np.abs(h).max())):
                val = 0.5 * x @ H @ x - g @ x
                if val < best_val:
                    best, best_val = x, val
    return best


def test_against_active_set_enumeration_front_foot():
    """nu = 3: front foot (T, N, M) with friction cone, CoP limits and N <= Nmax."""
    rng = np.random.default_rng(400)
    for _ in range(40):
        D = rng.uniform(0.5, 2.0, 3)
        f, ell = rng.uniform(0.3, 0.9), rng.uniform(0.05, 0.2)
        A = np.array([[1.0, -f, 0.0], [1.0, f, 0.0], [0.0, -ell, 1.0]])
        lower, upper = np.array([-INF, 0.0, -INF]), np.array([0.0, INF, 0.0])
        lb, ub = np.array([-INF, 0.0, 0.0]), np.array([INF, rng.uniform(100, 3000), INF])
        g = 10.0 ** rng.uniform(0, 5) * rng.uniform(-1, 1, 3)
        qp = PointwiseQP(3, 3, D)  # D is constant along a mesh; a new D needs a new object
        sol = qp.solve(g, A, lower, upper, lb, ub)
        d = dict(g=g, A=A, lower=lower, upper=upper, box_lower=lb, box_upper=ub, D=D)
        G, h = one_sided_form(d)
        ref = enumerate_active_sets(np.diag(D), g, G, h)
        assert np.abs(sol.u - ref).max() <= TOL * max(1.0, np.abs(ref).max())


def test_against_scipy_slsqp():
    rng = np.random.default_rng(500)
    for nu in (6, 8, 9):
        for _ in range(3):
            d = contact_qp(rng, nu, g_scale=rng.uniform(50.0, 500.0))
            qp = PointwiseQP(nu, d["A"].shape[0], d["D"])
            sol = solve_data(qp, d)
            G, h = one_sided_form(d)
            keep = np.isfinite(h)
            G, h = G[keep], h[keep]
            D, g = d["D"], d["g"]
            s = max(1.0, np.abs(g).max())
            # variables scaled by the box-only maximizer (independent of ProxSuite)
            su = max(1.0, np.abs(clip_solution(g, D, d["box_lower"], d["box_upper"]).u).max())
            obj = lambda x: 0.5 * x @ (D * x) - g @ x  # noqa: E731
            res = minimize(
                lambda y: obj(su * y) / (s * su),
                np.zeros(nu),
                jac=lambda y: (D * su * y - g) / s,
                constraints=[{"type": "ineq", "fun": lambda y: (h - G @ (su * y)) / su,
                              "jac": lambda y: -G}],
                method="SLSQP",
                options={"ftol": 1e-15, "maxiter": 5000},
            )
            x = su * res.x
            # SLSQP sometimes ends with "positive directional derivative" at a point that
            # is nonetheless optimal to its precision: judge the point, not the flag
            assert np.all(G @ x - h <= 1e-8 * max(1.0, np.abs(h).max()))
            assert np.abs(sol.u - x).max() <= 1e-6 * max(1.0, np.abs(x).max())
            assert obj(sol.u) <= obj(x) + 1e-12 * s * max(1.0, np.abs(x).max())


# -------------------------------------------------------------------- failures
def test_infeasible_raises_with_data():
    nu = 8
    D = np.ones(nu)
    A = np.zeros((2, nu))
    A[:, 7] = 1.0
    lower, upper = np.array([10.0, -INF]), np.array([INF, 5.0])  # N >= 10 and N <= 5
    # eps_primal_inf = 1e-12 hides infeasibility: the status is MAX_ITER_REACHED, and
    # a lower max_iter only keeps the test fast
    qp = PointwiseQP(nu, 2, D, box_lower=np.full(nu, -100.0), box_upper=np.full(nu, 100.0),
                     max_iter=1000)
    g = np.linspace(-1e3, 1e3, nu)
    with pytest.raises(QPFailure) as info:
        qp.solve(g, A, lower, upper)
    exc = info.value
    assert isinstance(exc, BipOptError)
    assert exc.status != SOLVED
    np.testing.assert_array_equal(exc.A, A)
    np.testing.assert_array_equal(exc.g, g)
    np.testing.assert_array_equal(exc.lower, lower)
    np.testing.assert_array_equal(exc.upper, upper)
    np.testing.assert_array_equal(exc.H, np.diag(D))
    np.testing.assert_array_equal(exc.box_upper, np.full(nu, 100.0))
    assert exc.qp.results.info.status == exc.status
    assert exc.x.shape == (nu,) and exc.z.shape == (2 + nu,)
    assert str(exc.status) in str(exc)
    # the object stays usable: the next (feasible) node solves
    sol = qp.solve(g, A, np.array([10.0, -INF]), np.array([INF, 50.0]))
    assert sol.status == SOLVED
    assert abs(sol.u[7] - 50.0) <= 1e-9 * 100  # g_7 = 1e3 pushes N onto N <= 50


def test_bad_shapes():
    qp = PointwiseQP(6, 2, np.ones(6))
    with pytest.raises(DimensionError):
        qp.solve(np.zeros(5), np.zeros((2, 6)))
    with pytest.raises(DimensionError):
        qp.solve(np.zeros(6), np.zeros((3, 6)))
    with pytest.raises(DimensionError):
        qp.solve(np.zeros(6))  # rows are required when n_in > 0
    with pytest.raises(BipOptError):
        PointwiseQP(3, 0, np.array([1.0, -1.0, 1.0]))


# ------------------------------------------------------------------- warm start
def slowly_varying(rng, nu, N):
    d0 = contact_qp(rng, nu, g_scale=1e4)
    d1 = contact_qp(rng, nu, g_scale=1e4, D=d0["D"])
    t = np.linspace(0.0, 1.0, N)
    nodes = []
    for tk in t:
        # costate and contact rows drift slowly along the mesh (same sparsity)
        nodes.append(dict(
            g=d0["g"] * np.cos(tk) + d1["g"] * np.sin(tk),
            A=d0["A"] + 0.05 * tk * rng.normal(size=d0["A"].shape) * (d0["A"] != 0),
            lower=d0["lower"], upper=d0["upper"],
            box_lower=d0["box_lower"], box_upper=d0["box_upper"], D=d0["D"],
        ))
    return nodes


@pytest.mark.parametrize("nu", [6, 9])
def test_warm_start_matches_cold(nu):
    rng = np.random.default_rng(600 + nu)
    nodes = slowly_varying(rng, nu, 60)
    m = nodes[0]["A"].shape[0]
    D = nodes[0]["D"]
    stack = lambda key: np.array([d[key] for d in nodes])  # noqa: E731
    warm = solve_along(stack("g"), stack("A"), stack("lower"), stack("upper"), D=D,
                       box_lowers=stack("box_lower"), box_uppers=stack("box_upper"))
    cold_it = 0
    for k, d in enumerate(nodes):
        sol = solve_data(PointwiseQP(nu, m, D), d)  # fresh object: a genuine cold start
        cold_it += sol.iterations
        s = max(1.0, np.abs(sol.u).max())
        assert np.abs(warm.u[k] - sol.u).max() <= TOL * s
        assert np.abs(warm.z_rows[k] - sol.z_rows).max() <= 1e-7 * max(1.0, np.abs(d["g"]).max())
        assert residuals(d, QPResult(warm.u[k], warm.z_rows[k], warm.z_box[k], 0, SOLVED))["max"] <= TOL
    assert warm.u.shape == (60, nu) and warm.z_rows.shape == (60, m)
    assert warm.iterations.shape == (60,) and np.all(warm.iterations >= 0)
    assert warm.iterations.sum() <= cold_it, (warm.iterations.sum(), cold_it)


# ------------------------------------------------------------- sign convention
def test_sign_convention_maximize_H_subject_to_c_le_0():
    """D u - g + (dc/du)^T mu = 0, mu >= 0, mu^T c = 0 for c = [A u - up; lo - A u; ...]."""
    rng = np.random.default_rng(700)
    n_up = n_lo = 0
    for nu in (6, 8, 9):
        D = rng.uniform(0.5, 2.0, nu)
        m = contact_qp(rng, nu, D=D)["A"].shape[0]
        qp = PointwiseQP(nu, m, D)
        for _ in range(50):
            d = contact_qp(rng, nu, D=D)
            sol = solve_data(qp, d)
            mu = sol.mu()
            G, h = one_sided_form(d)  # dc/du = G, c = G u - h
            assert mu.shape == (2 * m + 2 * nu,)
            assert np.all(mu >= 0.0)
            s = max(1.0, np.abs(d["g"]).max())
            assert np.abs(D * sol.u - d["g"] + G.T @ mu).max() <= TOL * s
            c = G @ sol.u - h
            fin = np.isfinite(c)
            assert np.all(mu[~fin] == 0.0)  # no multiplier on an absent bound
            assert np.abs(mu[fin] * c[fin]).max() <= TOL * s * max(1.0, np.abs(sol.u).max())
            n_up += np.sum(mu[:m] > 1e-6 * s)
            n_lo += np.sum(mu[m:2 * m] > 1e-6 * s)
    assert n_up > 20 and n_lo > 20  # both sides of rows actually carry multipliers


def test_sign_convention_by_hand():
    """One torque pushed above its limit, one front-foot force pushed below N = 0."""
    D = np.array([1.0, 2.0])
    g = np.array([500.0, -80.0])  # unconstrained u = (500, -40)
    A = np.array([[0.0, 1.0]])  # row: N >= 0
    qp = PointwiseQP(2, 1, D, box_lower=np.array([-100.0, -INF]), box_upper=np.array([100.0, INF]))
    sol = qp.solve(g, A, np.array([0.0]), np.array([INF]))
    np.testing.assert_allclose(sol.u, [100.0, 0.0], atol=1e-9 * 500)
    # upper box side active: z_box[0] = g0 - D0 u0 = 400 > 0; row lower side: z = -80 < 0
    np.testing.assert_allclose(sol.z_box, [400.0, 0.0], atol=1e-9 * 500)
    np.testing.assert_allclose(sol.z_rows, [-80.0], atol=1e-9 * 500)
    mu_up, mu_lo = one_sided_multipliers(sol.z_rows)
    np.testing.assert_allclose(mu_up, [0.0])
    np.testing.assert_allclose(mu_lo, [80.0], atol=1e-9 * 500)
    # mu = [rows+, rows-, box+, box-]
    np.testing.assert_allclose(sol.mu(), [0.0, 80.0, 400.0, 0.0, 0.0, 0.0], atol=1e-9 * 500)
    assert kkt_residual(D, g, A, [0.0], [INF], [-100.0, -INF], [100.0, INF], sol) <= TOL


def test_batch_fails_nodes_with_absurd_data_at_once(rng):
    """A Newton trial far out gives QP data at 1e15-1e20 (measured); ProxSuite would spend
    minutes at its iteration limit on each such node.  solve_qp_batch marks the node
    failed without calling ProxSuite, and still solves the sane nodes beside it."""
    d = contact_qp(rng, 9)
    B = 3
    g = np.tile(d["g"], (B, 1))
    G = np.tile(d["A"], (B, 1, 1))
    lo, hi = np.tile(d["lower"], (B, 1)), np.tile(d["upper"], (B, 1))
    g[1] *= 1e13
    lo[2] = np.where(np.isfinite(lo[2]), 1e20, lo[2])
    qp = PointwiseQP(9, d["A"].shape[0], d["D"], box_lower=d["box_lower"], box_upper=d["box_upper"])
    calls = []
    solve = qp.solve
    qp.solve = lambda *a, **k: calls.append(1) or solve(*a, **k)
    z, zr, zb, ar, ab, failed = solve_qp_batch(qp, d["D"], g, G, lo, hi, d["box_lower"], d["box_upper"], None, 12)
    assert failed.tolist() == [False, True, True]
    assert len(calls) <= 1  # only the sane node may need ProxSuite
    ref = solve_data(PointwiseQP(9, d["A"].shape[0], d["D"], box_lower=d["box_lower"], box_upper=d["box_upper"]), d)
    np.testing.assert_allclose(z[0], ref.u, atol=1e-7 * max(1.0, np.abs(ref.u).max()))


def test_batch_solution_does_not_depend_on_the_starting_sets():
    """An elastic row (slack with curvature 1e-6 and linear cost 1e6, as pmp builds them)
    beside a control whose optimum lies 5e-4 inside its side.  Started from the set with
    that side active (a cache from a neighbouring node), the refinement used to verify
    the pinned solution: its wrong-sign multiplier 5e-4 was within 1e-9 of |g| = 1e6.
    The multiplier tolerance now scales with the controls' part of g only
    (control.dual_scale), so both starts give the one optimum."""
    D = np.array([1.0, 1e-6])  # control, elastic slack
    delta = 5e-4
    g = np.array([[5.0 + delta, -1e6]])  # unconstrained control 5 + delta; slack cost 1e6
    G = np.array([[[1.0, 1.0]]])  # row: u + s >= 5
    lo, hi = np.array([[5.0]]), np.array([[INF]])
    box_lo, box_hi = np.array([-100.0, 0.0]), np.array([100.0, INF])
    qp = PointwiseQP(2, 1, D, box_lower=box_lo, box_upper=box_hi)
    cold = solve_qp_batch(qp, D, g, G, lo, hi, box_lo, box_hi, None)
    pinned = (np.array([[-1]], dtype=np.int8), np.array([[0, -1]], dtype=np.int8))
    warm = solve_qp_batch(qp, D, g, G, lo, hi, box_lo, box_hi, pinned)
    assert not cold[-1][0] and not warm[-1][0]
    np.testing.assert_allclose(cold[0], [[5.0 + delta, 0.0]], atol=1e-12)
    np.testing.assert_allclose(warm[0], cold[0], atol=1e-12)
    assert warm[3][0, 0] == 0  # the row is free in the final set
