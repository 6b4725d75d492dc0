"""Tests of bip_opt.bvp: scipy wrapper, own trapezoidal Newton solver, continuation.

Reference solutions come from outside the collocation code:

* LQ problems with both state ends fixed -- the same structure as the gait problem.
  H = w^T (A x + B u) - 1/2 (x^T Q x + u^T R u), so dH/du = 0 gives u = R^-1 B^T w and

      xdot = A x + B R^-1 B^T w,    wdot = -dH/dx = Q x - A^T w,

  a linear Hamiltonian system ydot = M y.  The reference is the transition matrix
  expm(M dt) (scipy.linalg.expm) used in multiple shooting over K segments (a single
  expm(M T) is too ill-conditioned once the penalty makes M stiff): unknowns z_k =
  y(tau_k), equations z_{k+1} = expm(M T/K) z_k, x(0) = x0, x(T) = xT.  It is exact up
  to rounding.
* Bratu's problem y'' + lam e^y = 0, y(0) = y(1) = 0, whose solution is
  y = -2 ln(cosh((t - 1/2) theta/2) / cosh(theta/4)) with theta = sqrt(2 lam)
  cosh(theta/4) (the lower branch, found by brentq).

Tolerances follow from the discretization order: the trapezoidal rule has global
error C h^2, so the tests check the observed order of the error between meshes and an
absolute bound measured from that h^2 law.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import brentq

from bip_opt.bvp import (
    BVPResult,
    HermiteSimpson,
    continuation,
    solve_bvp_newton,
    solve_collocation,
    solve_bvp_scipy,
)
from bip_opt.errors import BipOptError


# --------------------------------------------------------------------------------------
# problems
# --------------------------------------------------------------------------------------
def lq_hamiltonian(A, B, Q, R):
    return np.block([[A, B @ np.linalg.solve(R, B.T)], [Q, -A.T]])


def make_lq(A, B, Q, R, x0, xT):
    """(fun, jac, bc, bc_jac) of the LQ two-point problem in y = (x, w)."""
    n = A.shape[0]
    M = lq_hamiltonian(A, B, Q, R)
    Ba = np.zeros((2 * n, 2 * n))
    Bb = np.zeros((2 * n, 2 * n))
    Ba[:n, :n] = np.eye(n)
    Bb[n:, :n] = np.eye(n)

    def fun(t, y):
        return M @ y

    def jac(t, y):
        return np.repeat(M[:, :, None], np.size(t), axis=2)

    def bc(ya, yb):
        return np.concatenate([ya[:n] - x0, yb[:n] - xT])

    def bc_jac(ya, yb):
        return Ba, Bb

    return fun, jac, bc, bc_jac


def lq_reference(A, B, Q, R, x0, xT, T, K=40):
    """y(t) of the LQ problem by multiple shooting with the exact transition matrix."""
    n = A.shape[0]
    M = lq_hamiltonian(A, B, Q, R)
    ny = 2 * n
    tau = np.linspace(0.0, T, K + 1)
    Phi = expm(M * (T / K))
    S = np.zeros((ny * (K + 1), ny * (K + 1)))
    rhs = np.zeros(ny * (K + 1))
    for k in range(K):
        S[k * ny:(k + 1) * ny, k * ny:(k + 1) * ny] = -Phi
        S[k * ny:(k + 1) * ny, (k + 1) * ny:(k + 2) * ny] = np.eye(ny)
    S[K * ny:K * ny + n, :n] = np.eye(n)
    S[K * ny + n:, K * ny:K * ny + n] = np.eye(n)
    rhs[K * ny:K * ny + n] = x0
    rhs[K * ny + n:] = xT
    z = np.linalg.solve(S, rhs).reshape(K + 1, ny)

    def y_ref(t):
        t = np.atleast_1d(t)
        k = np.minimum(np.searchsorted(tau, t, side="right") - 1, K - 1)
        return np.stack([expm(M * (ti - tau[ki])) @ z[ki] for ti, ki in zip(t, k)], axis=1)

    return y_ref


def double_integrator(r=1.0):
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    Q = r * np.diag([1.0, 0.5])
    R = np.array([[1.0]])
    return A, B, Q, R, np.array([1.0, 0.0]), np.array([0.0, 0.5])


def damped_oscillator(r=1.0):
    A = np.array([[0.0, 1.0], [-4.0, -0.4]])
    B = np.array([[0.0], [1.0]])
    Q = r * np.eye(2)
    R = np.array([[0.5]])
    return A, B, Q, R, np.array([0.5, -1.0]), np.array([-0.3, 0.2])


def random_3state(r=1.0, seed=20240611):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))  # generically neither stable nor antistable
    B = rng.normal(size=(3, 2))
    C = rng.normal(size=(3, 3))
    Q = r * (C @ C.T / 3 + 0.1 * np.eye(3))
    R = np.diag([1.0, 0.5])
    return A, B, Q, R, rng.normal(size=3), rng.normal(size=3)


LQ_CASES = {
    "double_integrator": double_integrator,
    "damped_oscillator": damped_oscillator,
    "random_3state": random_3state,
}
T_LQ = 2.0


def lq_errors(res, case, r=1.0):
    """Max abs errors of state, costate and control at the mesh nodes."""
    A, B, Q, R, x0, xT = case(r)
    n = A.shape[0]
    yr = lq_reference(A, B, Q, R, x0, xT, T_LQ)(res.t)
    ur = np.linalg.solve(R, B.T @ yr[n:])
    u = np.linalg.solve(R, B.T @ res.y[n:])
    scale = np.max(np.abs(yr))
    return (np.max(np.abs(res.y[:n] - yr[:n])) / scale,
            np.max(np.abs(res.y[n:] - yr[n:])) / scale,
            np.max(np.abs(u - ur)) / max(np.max(np.abs(ur)), 1e-300))


def bratu(lam):
    def fun(t, y):
        return np.vstack([y[1], -lam * np.exp(y[0])])

    def jac(t, y):
        J = np.zeros((2, 2, np.size(t)))
        J[0, 1] = 1.0
        J[1, 0] = -lam * np.exp(y[0])
        return J

    def bc(ya, yb):
        return np.array([ya[0], yb[0]])

    def bc_jac(ya, yb):
        return np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]])

    return fun, jac, bc, bc_jac


def bratu_exact(lam, t):
    theta = brentq(lambda th: th - np.sqrt(2 * lam) * np.cosh(th / 4), 0.0, 4.0)
    return -2.0 * np.log(np.cosh((t - 0.5) * theta / 2) / np.cosh(theta / 4))


# --------------------------------------------------------------------------------------
# LQ: both solvers against the transition-matrix reference
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(LQ_CASES))
def test_newton_lq_second_order(name):
    case = LQ_CASES[name]
    fun, jac, bc, bc_jac = make_lq(*case())
    ny = 2 * case()[0].shape[0]
    errs = []
    for m in (21, 41, 81):
        t = np.linspace(0.0, T_LQ, m)
        res = solve_bvp_newton(fun, jac, bc, bc_jac, t, np.zeros((ny, m)), tol=1e-10)
        assert res.success, res.message
        # a linear problem: one Newton step solves the discrete equations
        assert res.niter == 1
        errs.append(lq_errors(res, case))
    errs = np.array(errs)  # (mesh, [x, w, u])
    order = np.log2(errs[:-1] / errs[1:])
    # trapezoid: error C h^2 + O(h^4); halving h must divide it by ~4
    assert np.all((order > 1.85) & (order < 2.15)), order
    # the relative h^2 constants of these smooth problems are 0.04 .. 0.8, so at
    # h = T/80 = 0.025 the relative error is below 1e-3 (observed 3e-5 .. 5e-4)
    assert np.all(errs[-1] < 1e-3), errs[-1]


@pytest.mark.parametrize("name", list(LQ_CASES))
def test_hermite_simpson_lq_fourth_order(name):
    """Lobatto IIIA (Hermite-Simpson): nodal error C h^4 (halving h divides it by ~16),
    interpolant defect between the nodes C h^3 (by ~8), against the expm reference."""
    case = LQ_CASES[name]
    fun, jac, bc, bc_jac = make_lq(*case())
    ny = 2 * case()[0].shape[0]
    errs, defects = [], []
    for m in (11, 21, 41, 81):
        t = np.linspace(0.0, T_LQ, m)
        res = solve_bvp_newton(fun, jac, bc, bc_jac, t, np.zeros((ny, m)), tol=1e-12, scheme=HermiteSimpson)
        assert res.success and res.niter == 1, res.message
        errs.append(lq_errors(res, case))
        defects.append(res.max_residual)
    errs = np.array(errs)
    order = np.log2(errs[:-1] / errs[1:])
    assert np.all((order > 3.85) & (order < 4.15)), order
    d_order = np.log2(np.array(defects[:-1]) / np.array(defects[1:]))
    assert np.all((d_order > 2.8) & (d_order < 3.2)), d_order
    # at h = T/80 the relative error is ~1e-8 (observed 1.5e-9 .. 2.7e-8)
    assert np.all(errs[-1] < 1e-7), errs[-1]


@pytest.mark.parametrize("name", list(LQ_CASES))
def test_scipy_lq(name):
    case = LQ_CASES[name]
    fun, jac, bc, bc_jac = make_lq(*case())
    ny = 2 * case()[0].shape[0]
    t = np.linspace(0.0, T_LQ, 11)
    res = solve_bvp_scipy(fun, jac, bc, bc_jac, t, np.zeros((ny, 11)), tol=1e-8)
    assert res.success, res.message
    assert res.max_residual <= 1e-8 and res.bc_residual <= 1e-8
    assert res.nfev > 0 and res.njev > 0 and res.niter > 0
    ex, ew, eu = lq_errors(res, LQ_CASES[name])
    # residual control at 1e-8 on a well-conditioned linear BVP (stability constant
    # O(1) over T = 2) bounds the global relative error by ~tol; the 4th-order
    # scheme does better (observed 1e-12 .. 5e-11)
    assert max(ex, ew, eu) < 1e-8, (ex, ew, eu)


def test_newton_refinement_meets_mesh_tol_and_error_falls():
    case = random_3state
    fun, jac, bc, bc_jac = make_lq(*case())
    t = np.linspace(0.0, T_LQ, 11)
    out = []
    for mesh_tol in (1e-3, 1e-5):
        res = solve_bvp_newton(fun, jac, bc, bc_jac, t, np.zeros((6, 11)),
                               refine=True, mesh_tol=mesh_tol)
        assert res.success, res.message
        assert res.max_residual <= mesh_tol
        assert res.n_refine > 1
        out.append((res.n_nodes, max(lq_errors(res, case))))
    (m1, e1), (m2, e2) = out
    # defect ~ h^2 ~ error: 100x smaller mesh_tol -> ~10x more nodes, ~100x smaller error
    assert m2 > 5 * m1
    assert e2 < e1 / 30, out
    # the interpolant is as accurate between nodes as the nodes themselves (O(h^2))
    A, B, Q, R, x0, xT = case()
    tt = np.linspace(0.0, T_LQ, 37)
    yr = lq_reference(A, B, Q, R, x0, xT, T_LQ)(tt)
    assert np.max(np.abs(res.sol(tt) - yr)) / np.max(np.abs(yr)) < 3 * e2
    assert res.sol(0.3).shape == (6,)


# --------------------------------------------------------------------------------------
# nonlinear: Bratu
# --------------------------------------------------------------------------------------
def test_newton_bratu_quadratic_convergence():
    rng = np.random.default_rng(7)
    fun, jac, bc, bc_jac = bratu(1.0)
    errs = []
    for m in (51, 101):
        t = np.linspace(0.0, 1.0, m)
        ye = bratu_exact(1.0, t)
        # perturbed guess: smooth bump of 30% of the solution's size plus noise
        y0 = np.vstack([ye, np.gradient(ye, t)])
        y0 = y0 + 0.3 * np.max(ye) * np.sin(np.pi * t) + 0.01 * rng.normal(size=y0.shape)
        res = solve_bvp_newton(fun, jac, bc, bc_jac, t, y0, tol=1e-12)
        assert res.success, res.message
        assert res.niter <= 6
        h = np.array(res.residual_history)
        assert len(h) == res.niter + 1 and h[-1] < 1e-10
        # quadratic convergence: r_{k+1} <= C r_k^2 while above rounding (1e-13).
        # Observed C ~ 5e-4 .. 3e-3; C = 1 still excludes linear convergence, which
        # would need a contraction ratio r_{k+1}/r_k < r_k (~1e-3 at the 2nd step).
        pairs = [(h[k], h[k + 1]) for k in range(len(h) - 1) if h[k + 1] > 1e-13]
        assert len(pairs) >= 2, h
        assert all(b <= 1.0 * a**2 for a, b in pairs), h
        errs.append(np.max(np.abs(res.y[0] - ye)))
    # discretization error vs the analytic solution, order 2
    assert 1.9 < np.log2(errs[0] / errs[1]) < 2.1, errs


def test_scipy_bratu():
    fun, jac, bc, bc_jac = bratu(1.0)
    t = np.linspace(0.0, 1.0, 11)
    res = solve_bvp_scipy(fun, jac, bc, bc_jac, t, np.zeros((2, 11)), tol=1e-8)
    assert res.success, res.message
    assert np.max(np.abs(res.y[0] - bratu_exact(1.0, res.t))) < 1e-7


# --------------------------------------------------------------------------------------
# fixed (switch) nodes
# --------------------------------------------------------------------------------------
def switch_problem(ts):
    """x' = v, v' = c(t), c = 1 before ts, -2 from ts on; x(0) = x(1) = 0.

    The solution is piecewise quadratic in x and piecewise linear in v, which the
    trapezoidal rule integrates exactly -- if ts is a node and each interval sees its
    own side of the switch.
    """

    def c(t):
        return np.where(t < ts, 1.0, -2.0)

    def fun(t, y):
        return np.vstack([y[1], c(t) * np.ones_like(y[0])])

    def jac(t, y):
        J = np.zeros((2, 2, np.size(t)))
        J[0, 1] = 1.0
        return J

    def bc(ya, yb):
        return np.array([ya[0], yb[0]])

    def bc_jac(ya, yb):
        return np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[0.0, 0.0], [1.0, 0.0]])

    def exact(t):
        # v(0) = v0 chosen so that x(1) = 0
        a, b = 1.0, -2.0
        xs_over = 0.5 * a * ts**2  # x(ts) = v0 ts + a ts^2 / 2
        # x(1) = v0 + a ts^2/2 + a ts (1 - ts) + b (1 - ts)^2 / 2 = 0
        v0 = -(xs_over + a * ts * (1 - ts) + 0.5 * b * (1 - ts) ** 2)
        x = np.where(t < ts, v0 * t + 0.5 * a * t**2,
                     v0 * ts + xs_over + (v0 + a * ts) * (t - ts) + 0.5 * b * (t - ts) ** 2)
        return x

    return (fun, jac, bc, bc_jac), exact


def test_fixed_node_is_kept_and_switch_is_exact():
    ts = 0.37  # not on the uniform mesh
    prob, exact = switch_problem(ts)
    t = np.linspace(0.0, 1.0, 21)
    res = solve_bvp_newton(*prob, t, np.zeros((2, 21)), fixed_nodes=[ts],
                           refine=True, mesh_tol=1e-9)
    assert res.success, res.message
    assert np.any(res.t == ts)
    assert np.max(np.abs(res.y[0] - exact(res.t))) < 1e-12
    # without the node the switch falls inside an interval: an O(h) error remains
    res2 = solve_bvp_newton(*prob, t, np.zeros((2, 21)))
    assert res2.success
    assert np.max(np.abs(res2.y[0] - exact(res2.t))) > 1e-4
    # the fixed node survives refinement of a problem that does need refinement
    fun, jac, bc, bc_jac = make_lq(*random_3state())
    tt = np.linspace(0.0, T_LQ, 11)
    r3 = solve_bvp_newton(fun, jac, bc, bc_jac, tt, np.zeros((6, 11)),
                          fixed_nodes=[0.777], refine=True, mesh_tol=1e-4)
    assert r3.success and r3.n_nodes > 30 and np.any(r3.t == 0.777)


# --------------------------------------------------------------------------------------
# failure reporting
# --------------------------------------------------------------------------------------
def inconsistent_bc():
    return (lambda ya, yb: np.array([ya[0], ya[0] - 1.0]),
            lambda ya, yb: (np.array([[1.0, 0.0], [1.0, 0.0]]), np.zeros((2, 2))))


@pytest.mark.parametrize("solver", [solve_bvp_newton, solve_bvp_scipy])
def test_inconsistent_bc_is_reported(solver):
    fun, jac, _, _ = bratu(1.0)
    bc, bc_jac = inconsistent_bc()
    t = np.linspace(0.0, 1.0, 21)
    res = solver(fun, jac, bc, bc_jac, t, np.zeros((2, 21)))
    assert isinstance(res, BVPResult)
    assert not res.success and res.status == 2
    assert "singular" in res.message
    assert res.bc_residual > 0.4  # ya[0] cannot be both 0 and 1


def test_max_iter_one_from_bad_guess():
    fun, jac, bc, bc_jac = bratu(3.0)
    t = np.linspace(0.0, 1.0, 41)
    y0 = np.vstack([3.0 * np.sin(np.pi * t), np.zeros(41)])
    res = solve_bvp_newton(fun, jac, bc, bc_jac, t, y0, max_iter=1)
    assert not res.success and res.status == 3 and "max_iter" in res.message
    assert res.niter == 1
    # the same start converges when allowed to
    assert solve_bvp_newton(fun, jac, bc, bc_jac, t, y0).success


def test_no_solution_is_reported():
    # Bratu has no solution for lam > 3.5138
    fun, jac, bc, bc_jac = bratu(5.0)
    t = np.linspace(0.0, 1.0, 41)
    res = solve_bvp_newton(fun, jac, bc, bc_jac, t, np.zeros((2, 41)), max_iter=50)
    assert not res.success and res.status in (3, 4), res.message
    assert res.residual_history[-1] > 1e-3


def test_nan_rhs_is_reported():
    _, jac, bc, bc_jac = bratu(1.0)
    res = solve_bvp_newton(lambda t, y: np.full_like(y, np.nan), jac, bc, bc_jac,
                           np.linspace(0, 1, 5), np.zeros((2, 5)))
    assert not res.success and res.status == 5


def test_max_nodes_is_reported():
    fun, jac, bc, bc_jac = make_lq(*random_3state())
    t = np.linspace(0.0, T_LQ, 11)
    res = solve_bvp_newton(fun, jac, bc, bc_jac, t, np.zeros((6, 11)),
                           refine=True, mesh_tol=1e-8, max_nodes=200)
    assert not res.success and res.status == 1 and "max_nodes" in res.message
    assert res.n_nodes <= 200 and res.max_residual > 1e-8
    rs = solve_bvp_scipy(fun, jac, bc, bc_jac, t, np.zeros((6, 11)),
                         tol=1e-10, max_nodes=50)
    assert not rs.success and rs.status == 1 and "max" in rs.message


def test_bad_input_raises():
    fun, jac, bc, bc_jac = bratu(1.0)
    with pytest.raises(BipOptError):
        solve_bvp_newton(fun, jac, bc, bc_jac, np.linspace(0, 1, 5), np.zeros((2, 4)))
    with pytest.raises(BipOptError):
        solve_bvp_newton(fun, jac, bc, bc_jac, np.linspace(0, 1, 5), np.zeros((2, 5)),
                         fixed_nodes=[1.5])


# --------------------------------------------------------------------------------------
# continuation
# --------------------------------------------------------------------------------------
LEVELS = [0.0, 1.0, 10.0, 100.0, 1e3]


@pytest.mark.parametrize("solver,kw,bound", [
    # trapezoid refined to a 1e-5 relative midpoint defect: the error follows the
    # defect (both O(h^2)) with a constant O(0.1) here, observed <= 1.4e-6 at every r
    (solve_bvp_newton, dict(refine=True, mesh_tol=1e-5), 1e-5),
    # scipy's RMS residual <= 1e-7 bounds the error by ~tol (observed <= 8e-11)
    (solve_bvp_scipy, dict(tol=1e-7), 1e-7),
])
def test_continuation_lq_matches_reference(solver, kw, bound):
    case = random_3state
    t = np.linspace(0.0, T_LQ, 21)
    seen = []
    out = continuation(lambda r: make_lq(*case(r)), LEVELS, t, np.zeros((6, 21)),
                       solver=solver, solver_kwargs=kw,
                       callback=lambda lev, res: seen.append(lev))
    assert seen == LEVELS and [lev for lev, _ in out] == LEVELS
    prev_t = t
    for lev, res in out:
        assert res.success, (lev, res.message)
        errs = lq_errors(res, case, lev)
        assert max(errs) < bound, (lev, errs)
        # the mesh is carried over: nodes are only ever added
        assert np.all(np.isin(prev_t, res.t))
        prev_t = res.t
    # warm start: the linear levels need one Newton step (own solver)
    if solver is solve_bvp_newton:
        assert all(res.niter <= res.n_refine for _, res in out)


def test_continuation_stops_at_first_failure():
    t = np.linspace(0.0, 1.0, 41)
    seen = []
    out = continuation(bratu, [1.0, 2.0, 3.0, 5.0, 6.0], t, np.zeros((2, 41)),
                       callback=lambda lev, res: seen.append((lev, res.success)))
    assert seen == [(1.0, True), (2.0, True), (3.0, True), (5.0, False)]
    assert len(out) == 4 and not out[-1][1].success and out[-1][1].message
    for lev, res in out[:3]:
        assert np.max(np.abs(res.y[0] - bratu_exact(lev, res.t))) < 1e-3


def test_continuation_never_reports_a_raising_solver_as_success():
    def solver(fun, jac, bc, bc_jac, t, y):
        raise FloatingPointError("overflow")

    out = continuation(bratu, [1.0, 2.0], np.linspace(0, 1, 5), np.zeros((2, 5)),
                       solver=solver)
    assert len(out) == 1 and not out[0][1].success and out[0][1].status == -1


# --------------------------------------------------------------------------------------
# junctions: interior conditions with a costate jump
# --------------------------------------------------------------------------------------
class _ThroughAPoint:
    """min 1/2 int u^2, x1'' = u, both ends fixed, and x1(t_s) = c: the minimum-energy
    curve is the clamped cubic spline through the three points (a reference independent
    of the collocation).  PMP: y = (x1, x2, w1, w2), x1' = x2, x2' = w2, w1' = 0,
    w2' = -w1; at t_s the costate w1 jumps by the free multiplier pi of x1(t_s) = c."""

    ny = 4
    junction_times = (0.7,)
    junction_params = (1,)

    def __init__(self, x0, xT, c):
        self.x0, self.xT, self.c = np.asarray(x0), np.asarray(xT), c

    def rhs(self, t, y, jac=False):
        F = np.vstack([y[1], y[3], np.zeros_like(y[0]), -y[2]])
        if not jac:
            return F, None
        J = np.zeros((4, 4, y.shape[1]))
        J[0, 1] = J[1, 3] = 1.0
        J[3, 2] = -1.0
        return F, J

    def bc(self, ya, yb):
        return np.concatenate([ya[:2] - self.x0, yb[:2] - self.xT])

    def bc_jac(self, ya, yb):
        Ba, Bb = np.zeros((4, 4)), np.zeros((4, 4))
        Ba[0, 0] = Ba[1, 1] = Bb[2, 0] = Bb[3, 1] = 1.0
        return Ba, Bb

    def junction(self, i, yl, yr, p, jac=False):
        jump = np.array([0.0, 0.0, p[0], 0.0])
        res = np.concatenate([yr - yl - jump, [yl[0] - self.c]])
        if not jac:
            return res
        d_yl = np.vstack([-np.eye(4), [1.0, 0.0, 0.0, 0.0]])
        d_yr = np.vstack([np.eye(4), np.zeros((1, 4))])
        d_p = np.zeros((5, 1))
        d_p[2, 0] = -1.0
        return res, d_yl, d_yr, d_p


@pytest.mark.parametrize("scheme,bound", [(HermiteSimpson, 1e-11), (None, 3e-3)])
def test_junction_interior_condition_matches_clamped_spline(scheme, bound):
    from scipy.interpolate import CubicSpline

    from bip_opt.bvp import FunctionProblem  # noqa: F401  (the protocol this problem follows)
    from bip_opt.bvp import solve_collocation

    prob = _ThroughAPoint([0.0, 1.0], [0.2, -0.5], c=1.1)
    t = np.linspace(0.0, 2.0, 21)
    res = solve_collocation(prob, t, np.zeros((4, 21)), tol=1e-10, scheme=scheme)
    assert res.success, res.message
    assert np.sum(res.t == 0.7) == 1 and np.sum(res.t == np.nextafter(0.7, -np.inf)) == 1
    ref = CubicSpline([0.0, 0.7, 2.0], [0.0, 1.1, 0.2], bc_type=((1, 1.0), (1, -0.5)))
    err = np.abs(res.y[0] - ref(res.t)).max()
    assert err < bound, err  # Hermite-Simpson reproduces a cubic exactly; the trapezoid to O(h^2)
    # the costate w1 jumps at t_s by the multiplier; u = w2 is continuous with a kink there
    k = int(np.flatnonzero(res.t == 0.7)[0])
    assert abs(res.y[2, k] - res.y[2, k - 1] - res.p[0]) < 1e-10 and abs(res.p[0]) > 0.1
    assert abs(res.y[3, k] - res.y[3, k - 1]) < 1e-10


def _bratu_with_round_off(amp):
    """Bratu (lam = 1) with a bounded error of size ``amp`` in fun that no Newton step can
    follow (it flips sign at the scale 1e-13 of y): a stand-in for the round-off of a
    right-hand side that sums terms much larger than itself."""
    fun, jac, bc, bc_jac = bratu(1.0)

    def noisy(t, y):
        out = fun(t, y)
        out[1] += amp * np.sign(np.sin(1e13 * y[0] + 3e12 * y[1]))
        return out

    return noisy, jac, bc, bc_jac


def test_round_off_floor_converges_only_within_ten_tolerances():
    """A residual stuck at its evaluation's round-off: without ``xtol`` the line search
    fails; with it the pass converges when the floor is within ROUND_OFF_TOL_FACTOR of
    tol (the solution as accurate as without the error), at the first iterate whose whole
    correction is below xtol (no steps that only shuffle the round-off: 3 Newton steps,
    as without the error, where the test after a failed line search took 7 and 9), and
    still fails when the floor is a thousand tolerances up."""
    t = np.linspace(0.0, 1.0, 41)
    clean = solve_bvp_newton(*bratu(1.0), t, np.zeros((2, 41)), tol=1e-12)
    assert clean.success
    off = solve_bvp_newton(*_bratu_with_round_off(1e-9), t, np.zeros((2, 41)), tol=3e-10)
    assert off.status == 4 and off.round_off_passes == 0
    for amp, tol in ((1e-9, 3e-10), (3e-10, 1e-10)):
        on = solve_bvp_newton(*_bratu_with_round_off(amp), t, np.zeros((2, 41)), tol=tol, xtol=1e-9)
        assert on.success and on.round_off_passes == 1 and "round-off floor" in on.message
        assert on.niter == clean.niter
        assert np.abs(on.y - clean.y).max() < 1e-8
    far = solve_bvp_newton(*_bratu_with_round_off(1e-9), t, np.zeros((2, 41)), tol=1e-12, xtol=1e-9)
    assert not far.success and far.status == 4


@pytest.mark.parametrize("name", list(LQ_CASES))
def test_boundary_sensitivity_is_the_lq_solution_of_unit_end_states(name):
    """The LQ solution is linear in its end states, so d y / d x0_j is the solution with
    x0 = e_j, xT = 0 (and likewise for xT): boundary_sensitivity against the expm
    reference of those problems; and the value function's Hessian it gives,
    d (-w(0), w(T)) / d (x0, xT), is symmetric."""
    from bip_opt.bvp import FunctionProblem, boundary_sensitivity

    case = LQ_CASES[name]
    A, B, Q, R, x0, xT = case()
    n = A.shape[0]
    fun, jac, bc, bc_jac = make_lq(*case())
    t = np.linspace(0.0, T_LQ, 81)
    res = solve_bvp_newton(fun, jac, bc, bc_jac, t, np.zeros((2 * n, t.size)), tol=1e-12, scheme=HermiteSimpson)
    assert res.success, res.message
    problem = FunctionProblem(fun, jac, bc, bc_jac, 2 * n)
    dy, dp = boundary_sensitivity(problem, res.t, res.y, (), -np.eye(2 * n), HermiteSimpson)
    assert dy.shape == (2 * n, 2 * n, res.t.size) and dp.shape == (2 * n, 0)
    for j in range(2 * n):
        e = np.eye(2 * n)[j]
        ref = lq_reference(A, B, Q, R, e[:n], e[n:], T_LQ)(res.t)
        # Hermite-Simpson at h = T/80: ~1e-8 relative (test_hermite_simpson_lq_fourth_order)
        assert np.max(np.abs(dy[j] - ref)) <= 1e-7 * np.max(np.abs(ref)), j
    hess = np.vstack([-dy[:, n:, 0].T, dy[:, n:, -1].T])
    assert np.max(np.abs(hess - hess.T)) <= 1e-7 * np.max(np.abs(hess))


# --------------------------------------------------------------------------------------
# pseudo-arclength continuation through turning points
# --------------------------------------------------------------------------------------
def _s_curve(lam):
    """y' = 0 on [0, 1] with bc y(0)^3 - y(0) + lam = 0: constant solutions c with
    lam = c - c^3, an S-shaped path with turning points at c = -+1/sqrt(3),
    lam = -+2/(3 sqrt(3)); R is affine in lam, as the homotopy's tracking weight."""
    from bip_opt.bvp import FunctionProblem

    return FunctionProblem(lambda t, y: np.zeros_like(y), lambda t, y: np.zeros((1, 1, y.shape[1])),
                           lambda ya, yb: np.array([ya[0] ** 3 - ya[0] + lam]),
                           lambda ya, yb: (np.array([[3 * ya[0] ** 2 - 1.0]]), np.zeros((1, 1))), 1)


def test_arclength_goes_around_both_turning_points_of_an_s_curve():
    """From the lower branch at lam = 0.5 to lam = -0.5, which only the upper branch
    reaches: down to the first turning point (-0.385), up the middle branch to the
    second (+0.385), down the upper branch across -0.5."""
    from bip_opt.bvp import arclength

    t = np.linspace(0.0, 1.0, 6)
    c0 = brentq(lambda c: c - c**3 - 0.5, -2.0, -1.0)
    lam_fold = 2.0 / (3.0 * np.sqrt(3.0))
    res = arclength(_s_curve, t, np.full((1, t.size), c0), (), 0.5, -0.5, tol=1e-10, lam_scale=0.1, ds_max=0.5)
    assert res.success, res.message
    assert res.turning_points == 2
    path = np.array(res.lam_path)
    turns = [path[k] for k in range(1, path.size - 1) if (path[k] - path[k - 1]) * (path[k + 1] - path[k]) < 0]
    assert len(turns) == 2
    assert turns[0] == pytest.approx(-lam_fold, abs=0.03) and turns[1] == pytest.approx(lam_fold, abs=0.03)
    assert res.lam == -0.5
    # the point handed on is near the upper branch's root, and Newton finishes it
    upper = brentq(lambda c: c - c**3 + 0.5, 1.0 / np.sqrt(3.0), 2.0)
    assert res.y[0, 0] == pytest.approx(upper, abs=0.05)
    fin = solve_collocation(_s_curve(-0.5), t, res.y, tol=1e-12)
    assert fin.success and np.allclose(fin.y, upper, atol=1e-10)


def test_arclength_says_when_it_does_not_reach_the_target():
    from bip_opt.bvp import arclength

    t = np.linspace(0.0, 1.0, 6)
    c0 = brentq(lambda c: c - c**3 - 0.1, -2.0, -1.0 / np.sqrt(3.0))
    # the path from 0.1 to -0.5 has to climb to +0.385 on the middle branch: out of [-0.5, 0.2]
    res = arclength(_s_curve, t, np.full((1, t.size), c0), (), 0.1, -0.5, tol=1e-10, lam_scale=0.1, ds_max=0.5,
                    lam_max=0.2)
    assert not res.success and "left [-0.5, 0.2]" in res.message, res.message
    assert res.turning_points == 1 and 0.2 < res.lam < 0.4
    # and the step budget
    res = arclength(_s_curve, t, np.full((1, t.size), c0), (), 0.1, -0.5, tol=1e-10, lam_scale=0.1, ds_max=0.5,
                    max_steps=3)
    assert not res.success and "3 steps without crossing" in res.message
