"""Two-point boundary value problems of the maximum principle, and penalty continuation.

The necessary conditions of the Pontryagin maximum principle (Bessonnet, Chesse,
Sardain 2004) are a two-point boundary value problem in y = (x, w), state x (2n) and
costate w (2n), dimension ny = 4n (24 or 28):

    dy/dt = Phi(t, y),    x(t0) = x0,  x(t1) = x1,  w free at both ends.

Two solvers share one calling convention and one result type:

* :func:`solve_bvp_scipy` -- a thin wrapper of :func:`scipy.integrate.solve_bvp`
  (4th-order Hermite-Simpson / Lobatto IIIA collocation, residual-controlled mesh
  refinement, at most 10 refinement passes of at most 8 Newton steps each).
* :func:`solve_bvp_newton` -- the package's own sparse damped-Newton collocation in
  the manner of Bertolazzi, Biral and Da Lio: the trapezoidal rule (2nd order, global
  error O(h^2)), a block-bidiagonal sparse Jacobian assembled from the analytic
  ``jac``, :func:`scipy.sparse.linalg.splu`, Armijo backtracking on the residual norm,
  optional mesh refinement that only ever inserts nodes, and interior nodes that must
  stay nodes (phase switch times) with one-sided evaluation of ``fun`` there.

:func:`continuation` runs a sequence of problems (increasing penalty factors r), each
warm-started from the previous solution on the previous mesh.

Calling convention
------------------
``fun(t, y)``
    t shape (m,), y shape (ny, m) -> dy/dt shape (ny, m).
``jac(t, y)``
    -> d fun / d y, shape (ny, ny, m); entry [i, j, k] = d f_i / d y_j at t[k].
``bc(ya, yb)``
    ya, yb shape (ny,) -> residual shape (ny,), zero at the solution.
``bc_jac(ya, yb)``
    -> (d bc / d ya, d bc / d yb), each shape (ny, ny).

Time is in the unit of ``t`` (s for the gait problem); y carries whatever units the
state and costate have, and every tolerance below is relative, ``|e| / (1 + |f|)``.

A solver that fails to converge returns a result with ``success=False`` and a
message; it raises only for misuse (:class:`~bip_opt.errors.BipOptError`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.integrate import solve_bvp as _scipy_solve_bvp
from scipy.interpolate import PPoly
from scipy.sparse.linalg import splu

from .errors import BipOptError, DimensionError, check_shape


def interval_index(edges, t, side: str = "right"):
    """The interval of ``edges`` (sorted, m + 1 of them) that holds each time ``t``: k with
    edges[k] <= t < edges[k+1] (``side="left"``: edges[k] < t <= edges[k+1]), clipped to
    0 ... m - 1, so that the first and last intervals take the times beyond the ends.  An edge
    time belongs to the interval it starts (``"right"``) or ends (``"left"``)."""
    edges = np.asarray(edges)
    return np.clip(np.searchsorted(edges, t, side=side) - 1, 0, edges.size - 2)

__all__ = [
    "BVPResult",
    "FunctionProblem",
    "Trapezoid",
    "HermiteSimpson",
    "solve_collocation",
    "NEWTON_STATUS",
    "SCIPY_STATUS",
    "solve_bvp_scipy",
    "solve_bvp_newton",
    "continuation",
]

#: Status codes of :func:`solve_bvp_scipy` (those of scipy.integrate.solve_bvp).
SCIPY_STATUS = {
    0: "converged: relative RMS residual <= tol on every interval and |bc| <= bc_tol",
    1: "the maximum number of mesh nodes would be exceeded",
    2: "singular Jacobian of the collocation system",
    3: "boundary conditions not met within bc_tol after 10 refinement passes",
}

#: Status codes of :func:`solve_bvp_newton`.
NEWTON_STATUS = {
    0: "converged",
    1: "mesh limit reached (max_nodes or max_refinements) before the defect met mesh_tol",
    2: "singular Jacobian of the collocation system",
    3: "max_iter Newton steps without convergence",
    4: "line search failed: no sufficient decrease of the residual norm",
    5: "non-finite residual (fun or bc returned inf/nan)",
}


@dataclass
class BVPResult:
    """Outcome of a boundary value solve, in the manner of scipy's OptimizeResult.

    Attributes
    ----------
    success : bool
        True only if the solver's convergence test passed (``status == 0``).
    status : int
        See :data:`NEWTON_STATUS` / :data:`SCIPY_STATUS`; -1 if the solver raised
        a numerical exception inside :func:`continuation`.
    message : str
        Human-readable reason, with the figures that decided it.
    t : ndarray, shape (m,)
        Final mesh (unit of the input t).
    y : ndarray, shape (ny, m)
        Solution at the mesh nodes.
    sol : callable
        C1 piecewise-cubic interpolant; ``sol(tau)`` has shape (ny,) for a scalar
        tau and (ny, k) for tau of shape (k,).
    niter : int
        Newton steps.  Own solver: steps taken over all mesh passes.  scipy: number
        of collocation-Jacobian evaluations (full Newton steps); scipy's extra
        simplified steps that reuse a Jacobian are not visible and not counted.
    n_nodes : int
        m.
    max_residual : float
        Maximum relative ODE residual of ``sol``, ``|sol'(t) - fun(t, sol(t))| /
        (1 + |fun|)``.  Own solver: the maximum over components and intervals at
        the interval midpoints.  scipy: max of solve_bvp's ``rms_residuals``
        (RMS over each interval by 5-point Lobatto quadrature).  A failed own
        solve (status >= 2) reports instead the max relative collocation residual
        of its last iterate, since that iterate solves no discrete equations.
    bc_residual : float
        max |bc(y[:, 0], y[:, -1])|.
    nfev, njev : int
        Calls of ``fun`` and ``jac`` (each call is vectorized over many points).
    seconds : float
        Wall-clock time of the solve.
    residual_history : list of float
        Own solver: max-norm of the scaled collocation + bc residual (see
        :func:`solve_bvp_newton`) before each Newton step and after the last one,
        over all mesh passes.  Empty for scipy (not exposed).
    n_refine : int
        Mesh passes (solves on successively refined meshes).
    solver : str
        "newton" or "scipy".
    """

    success: bool
    status: int
    message: str
    t: np.ndarray = field(repr=False)
    y: np.ndarray = field(repr=False)
    sol: Callable = field(repr=False)
    niter: int = 0
    n_nodes: int = 0
    max_residual: float = np.nan
    bc_residual: float = np.nan
    nfev: int = 0
    njev: int = 0
    seconds: float = 0.0
    residual_history: list = field(default_factory=list, repr=False)
    n_refine: int = 0
    solver: str = ""
    linear_solve_seconds: float = 0.0
    #: own solver: the max defect of each component group (problem.defect_groups), or None
    defect_by_group: list | None = None
    #: own solver: the parameters of the problem's junctions (interior conditions)
    p: np.ndarray | None = None
    #: own solver: mesh passes converged at the round-off floor (``xtol``)
    round_off_passes: int = 0


class _Counted:
    """Callable wrapper that counts its calls."""

    def __init__(self, f):
        self.f = f
        self.n = 0

    def __call__(self, *args):
        self.n += 1
        return self.f(*args)


class _Interpolant:
    """sol(tau) -> shape (ny,) or (ny, k), from a PPoly along axis 1."""

    def __init__(self, pp: PPoly):
        self.pp = pp

    def __call__(self, tau, nu: int = 0):
        return self.pp(tau, nu)


def _hermite(t, y, d_left, d_right, junction=None) -> PPoly:
    """C0 piecewise cubic Hermite through y with one-sided end slopes per interval.

    d_left[:, k] is the slope at t[k]+ and d_right[:, k] the slope at t[k+1]- of
    interval k (shape (ny, m-1) each); they differ only at fixed (switch) nodes.
    Junction intervals (a mask, zero length) hold their left value.
    """
    h = np.diff(t)
    junction = np.zeros(h.size, dtype=bool) if junction is None else junction
    h = np.where(junction, 1.0, h)
    slope = (y[:, 1:] - y[:, :-1]) / h
    a = (d_left + d_right - 2.0 * slope) / h
    c = np.empty((4, y.shape[0], t.size - 1))
    c[0] = a / h
    c[1] = (slope - d_left) / h - a
    c[2] = d_left
    c[3] = y[:, :-1]
    c[:3, :, junction] = 0.0
    return PPoly(np.moveaxis(c, 1, 0), t, extrapolate=True, axis=1)


def _check_initial(t, y):
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise DimensionError("mesh t", ("m >= 2",), t.shape)
    if y.ndim != 2 or y.shape[1] != t.size:
        raise DimensionError("initial guess y", ("ny", t.size), y.shape)
    if np.any(np.diff(t) <= 0):
        raise BipOptError("mesh t must be strictly increasing")
    if not np.all(np.isfinite(y)):
        raise BipOptError("initial guess y contains inf or nan")
    return t, y


# --------------------------------------------------------------------------------------
# scipy wrapper
# --------------------------------------------------------------------------------------
def solve_bvp_scipy(
    fun: Callable,
    jac: Callable,
    bc: Callable,
    bc_jac: Callable,
    t: np.ndarray,
    y: np.ndarray,
    tol: float = 1e-6,
    max_nodes: int = 10000,
    verbose: int = 0,
    *,
    bc_tol: float | None = None,
) -> BVPResult:
    """Solve the BVP with :func:`scipy.integrate.solve_bvp` and analytic Jacobians.

    Parameters
    ----------
    fun, jac, bc, bc_jac : callable
        See the module docstring (vectorized ``fun``/``jac``).
    t : ndarray, shape (m,)
        Initial mesh, strictly increasing.  solve_bvp only inserts nodes, so every
        initial node stays a node (but ``fun`` is evaluated once per node, so a
        switch of the right-hand side at a node is not treated one-sidedly).
    y : ndarray, shape (ny, m)
        Initial guess at the nodes.
    tol : float
        solve_bvp's tolerance on the relative RMS residual of each interval.
    max_nodes : int
        Node limit; exceeding it gives status 1.
    verbose : {0, 1, 2}
        Passed to solve_bvp.
    bc_tol : float, optional
        Tolerance on |bc| (default ``tol``).

    Returns
    -------
    BVPResult
        ``max_residual`` is max(rms_residuals); ``niter`` counts Jacobian
        evaluations of the collocation system (``bc_jac`` calls); ``n_refine`` is
        solve_bvp's ``niter`` (mesh passes).
    """
    t, y = _check_initial(t, y)
    bc_tol = tol if bc_tol is None else bc_tol
    cf, cj, cbj = _Counted(fun), _Counted(jac), _Counted(bc_jac)
    t0 = time.perf_counter()
    r = _scipy_solve_bvp(
        cf, bc, t, y, fun_jac=cj, bc_jac=cbj, tol=tol, max_nodes=max_nodes,
        verbose=verbose, bc_tol=bc_tol,
    )
    seconds = time.perf_counter() - t0
    max_res = float(np.max(r.rms_residuals))
    bc_res = float(np.max(np.abs(bc(r.y[:, 0], r.y[:, -1]))))
    status = int(r.status)
    finite = bool(np.all(np.isfinite(r.y)))
    figures = (
        f"max relative RMS residual {max_res:.2e} (tol {tol:.1e}), "
        f"max |bc| {bc_res:.2e} (bc_tol {bc_tol:.1e}), {r.x.size} nodes, "
        f"{r.niter} mesh passes"
    )
    # Trust scipy's status, but never call a non-finite or out-of-tolerance
    # result a success.
    success = status == 0 and finite and max_res <= tol and bc_res <= bc_tol
    if status == 0 and not success:
        status = 3
        message = "scipy reported success but the result fails the tolerance check: "
    else:
        message = SCIPY_STATUS.get(status, r.message) + ": "
    if status == 1:
        message = f"the maximum number of mesh nodes ({max_nodes}) would be exceeded: "
    return BVPResult(
        success=success,
        status=status,
        message=message + figures,
        t=r.x,
        y=r.y,
        sol=_Interpolant(r.sol),
        niter=cbj.n,
        n_nodes=int(r.x.size),
        max_residual=max_res,
        bc_residual=bc_res,
        nfev=cf.n,
        njev=cj.n,
        seconds=seconds,
        n_refine=int(r.niter),
        solver="scipy",
    )


# --------------------------------------------------------------------------------------
# own trapezoidal collocation + damped Newton
# --------------------------------------------------------------------------------------
class FunctionProblem:
    """A BVP given by the callables of the module docstring, in the problem protocol.

    The problem protocol of :func:`solve_collocation`: ``ny``; ``rhs(t, y, jac)`` ->
    (dy/dt shape (ny, m), d(dy/dt)/dy shape (ny, ny, m) or None when ``jac`` is
    False); ``bc(ya, yb)`` and ``bc_jac(ya, yb)``.  A problem whose right-hand side
    and Jacobian share work (the maximum-principle system) implements ``rhs``
    directly.
    """

    def __init__(self, fun, jac, bc, bc_jac, ny):
        self.fun, self.jac, self.bc, self.bc_jac = fun, jac, bc, bc_jac
        self.ny = ny

    def rhs(self, t, y, jac=False):
        F = np.asarray(self.fun(t, y), dtype=float)
        if F.shape != y.shape:
            raise DimensionError("fun(t, y)", y.shape, F.shape)
        if not jac:
            return F, None
        J = np.asarray(self.jac(t, y), dtype=float)
        n, m = y.shape
        if J.shape != (n, n, m):
            raise DimensionError("jac(t, y)", (n, n, m), J.shape)
        return F, J


class Trapezoid:
    """Trapezoidal collocation on one mesh: residual, sparse Jacobian, defect.

    A collocation scheme is what :func:`solve_collocation` needs of a discretization:
    ``residual(problem, y, p) -> (R, rel, b)``, ``linearize(problem, y, p) -> (R, rel,
    b, J)`` (J sparse), ``interpolant(problem, y)`` (a PPoly of the solution),
    ``defect`` (the relative ODE residual of that interpolant between the nodes),
    ``order`` and ``defect_order``.

    Unknowns Z = (y.ravel(order="F"), p): node after node, then the parameters of the
    junctions.  Rows k*ny..(k+1)*ny-1 are interval k,

        R_k = (y_{k+1} - y_k) / h_k - mean slope of interval k,

    scaled by 1/h_k so that R has the unit of dy/dt on any mesh (the Newton step
    does not depend on row scaling, the merit function and the stopping test do);
    then the ny rows of bc(y_0, y_{m-1}); then the extra rows of the junctions.

    Junctions (interior conditions): a zero-length interval k whose two nodes are the
    left and right copies of a switch time t_s (t_s^- and t_s); its rows are the first
    ny components of ``problem.junction(i, y_k, y_k+1, p_i)`` (e.g. continuity, or a
    costate jump), and the junction's remaining n_p_i components (e.g. an interior
    state condition N(x(t_s)) = 0) are extra rows, its parameters p_i extra unknowns.

    Fixed nodes (``fixed_idx``): a switch shared by both sides, with the right-hand
    side of the interval that ends there evaluated at t_s^- (one-sided).

    The trapezoidal rule: mean slope (f_k^+ + f_{k+1}^-)/2.  Second order (global
    error O(h^2)), A-stable and symmetric; the defect of its interpolant between the
    nodes falls like h^2 too (``defect_order``).
    """

    order = 2
    defect_order = 2

    def __init__(self, t, ny, fixed_idx=(), junctions=(), n_params=()):
        self.t = t
        self.h = np.diff(t)
        self.m = t.size
        self.ny = ny
        self.fixed_idx = np.asarray(fixed_idx, dtype=int)  # interior switch nodes
        # left limits t_s^- so that a fun switching at t >= t_s sees the left phase
        self.t_minus = np.nextafter(t[self.fixed_idx], -np.inf)
        self.junctions = np.asarray(junctions, dtype=int)
        self.n_params = np.asarray(n_params if len(n_params) else [0] * self.junctions.size, dtype=int)
        self.p_offsets = np.concatenate([[0], np.cumsum(self.n_params)]).astype(int)
        self.np = int(self.p_offsets[-1])
        self.regular = np.ones(self.m - 1, dtype=bool)
        self.regular[self.junctions] = False
        self._pattern()
        self.eye = np.eye(ny)

    def _pattern(self):
        """COO pattern of the Jacobian and its CSC permutation, built once per mesh."""
        N, n, m = self.m - 1, self.ny, self.m
        blocks = []  # (row offset, col offset, rows, cols)
        for k in range(N):
            blocks += [(k * n, k * n, n, n), (k * n, (k + 1) * n, n, n)]
        blocks += [(N * n, 0, n, n), (N * n, (m - 1) * n, n, n)]
        for i, k in enumerate(self.junctions):
            npi, off = self.n_params[i], m * n + self.p_offsets[i]
            if npi:
                blocks += [(k * n, off, n, npi), (off, k * n, npi, n), (off, (k + 1) * n, npi, n),
                           (off, off, npi, npi)]
        rows = np.concatenate([(r0 + np.arange(nr))[:, None].repeat(nc, 1).ravel() for r0, c0, nr, nc in blocks])
        cols = np.concatenate([(c0 + np.arange(nc))[None, :].repeat(nr, 0).ravel() for r0, c0, nr, nc in blocks])
        # CSC structure and the COO -> CSC permutation, once per mesh, so that each
        # Newton step only permutes the block values (COO -> CSC conversion sorts,
        # which cost as much as the factorization).  The pattern has no duplicates.
        size = m * n + self.np
        order = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=(size, size))
        self.perm = order.data.astype(np.int64) - 1
        self.indices, self.indptr = order.indices, order.indptr
        self.size = size

    # --- unknowns ------------------------------------------------------------------------
    def split(self, Z):
        """(y (ny, m), p) from the unknown vector."""
        n_y = self.m * self.ny
        return Z[:n_y].reshape((self.ny, self.m), order="F"), Z[n_y:]

    def join(self, y, p):
        return np.concatenate([y.ravel(order="F"), np.asarray(p, dtype=float).ravel()])

    # --- right-hand sides --------------------------------------------------------------------
    def rhs(self, problem, y, jac=False):
        """(f_left, f_right[, J_left, J_right]) of the intervals, shapes (ny, m-1) [(m-1, ny, ny)]."""
        F, J = problem.rhs(self.t, y, jac)
        fl, fr = F[:, :-1], F[:, 1:].copy()
        if jac:
            J = np.moveaxis(J, 2, 0)  # (m, ny, ny)
            Jl, Jr = J[:-1], J[1:].copy()
        if self.fixed_idx.size:
            Fm, Jm = problem.rhs(self.t_minus, y[:, self.fixed_idx], jac)
            fr[:, self.fixed_idx - 1] = Fm
            if jac:
                Jr[self.fixed_idx - 1] = np.moveaxis(Jm, 2, 0)
        return (fl, fr, Jl, Jr) if jac else (fl, fr)

    def slopes(self, problem, y, jac=False):
        """Mean slope of every interval (ny, m-1) and, with ``jac``, its derivatives with
        respect to the interval's left and right nodes, (m-1, ny, ny) each."""
        if not jac:
            fl, fr = self.rhs(problem, y)
            return 0.5 * (fl + fr), None, None
        fl, fr, Jl, Jr = self.rhs(problem, y, jac=True)
        return 0.5 * (fl + fr), 0.5 * Jl, 0.5 * Jr

    # --- residual and Jacobian ---------------------------------------------------------------
    def _rows(self, problem, y, p, mean, jac=False):
        h = np.where(self.regular, self.h, 1.0)
        col = (y[:, 1:] - y[:, :-1]) / h - mean
        rel = np.abs(col) / (1.0 + np.abs(mean))
        col[:, ~self.regular] = 0.0
        rel[:, ~self.regular] = 0.0
        b = np.asarray(problem.bc(y[:, 0], y[:, -1]), dtype=float)
        if b.shape != (self.ny,):
            raise DimensionError("bc(ya, yb)", (self.ny,), b.shape)
        extra, jblocks = [], []
        for i, k in enumerate(self.junctions):
            pi = p[self.p_offsets[i]:self.p_offsets[i + 1]]
            out = problem.junction(i, y[:, k], y[:, k + 1], pi, jac)
            res = out[0] if jac else out
            col[:, k] = res[: self.ny]
            extra.append(res[self.ny:])
            jblocks.append(out[1:] if jac else None)
        R = np.concatenate([col.ravel(order="F"), b] + extra)
        b_all = np.concatenate([b] + extra) if extra else b
        return R, rel, b_all, jblocks

    def residual(self, problem, y, p=()):
        mean, _, _ = self.slopes(problem, y)
        R, rel, b, _ = self._rows(problem, y, np.asarray(p, dtype=float), mean)
        return R, rel, b

    def linearize(self, problem, y, p=()):
        """Residual and its sparse Jacobian (one evaluation of rhs with its Jacobian)."""
        p = np.asarray(p, dtype=float)
        mean, dl, dr = self.slopes(problem, y, jac=True)
        R, rel, b, jblocks = self._rows(problem, y, p, mean, jac=True)
        n = self.ny
        h = np.where(self.regular, self.h, 1.0)[:, None, None]
        left = -self.eye / h - dl
        right = self.eye / h - dr
        extra = []
        for i, k in enumerate(self.junctions):
            d_yl, d_yr, d_p = jblocks[i]
            left[k], right[k] = d_yl[:n], d_yr[:n]
            if self.n_params[i]:
                extra += [d_p[:n].ravel(), d_yl[n:].ravel(), d_yr[n:].ravel(), d_p[n:].ravel()]
        Ba, Bb = problem.bc_jac(y[:, 0], y[:, -1])
        check_shape("bc_jac(ya, yb)[0]", np.asarray(Ba), (n, n))
        check_shape("bc_jac(ya, yb)[1]", np.asarray(Bb), (n, n))
        lr = np.stack([left, right], axis=1).ravel()
        data = np.concatenate([lr, np.ravel(Ba), np.ravel(Bb)] + extra)
        J = sp.csc_matrix((data[self.perm], self.indices, self.indptr), shape=(self.size, self.size))
        return R, rel, b, J

    # --- interpolant and defect ----------------------------------------------------------------
    def interpolant(self, problem, y):
        fl, fr = self.rhs(problem, y)
        return _hermite(self.t, y, fl, fr, ~self.regular)

    def defect(self, problem, y, pp=None, groups=None):
        """Relative ODE residual of the solution's interpolant between the nodes.

        The max over the DEFECT_POINTS of each interval (its midpoint and the two
        interior Lobatto points where scipy's ``solve_bvp`` measures it) of
        |s'(tau) - f(tau, s)| / (1 + |f|), per component, then the max over the
        components of each group (default: one group of all components).  Junction
        intervals have none (0).

        Returns
        -------
        ndarray, shape (m-1,), or (len(groups), m-1) when ``groups`` is given.
        """
        pp = self.interpolant(problem, y) if pp is None else pp
        one = groups is None
        groups = [np.arange(self.ny)] if one else groups
        d = np.zeros((len(groups), self.m - 1))
        reg = np.flatnonzero(self.regular)
        d[:, reg] = _interval_defect(problem, self.t[reg], self.h[reg], pp, groups)
        return d[0] if one else d


class HermiteSimpson(Trapezoid):
    """Three-stage Lobatto IIIA collocation (Hermite–Simpson), fourth order, as in scipy's
    ``solve_bvp``: with y_mid = (y_k + y_k+1)/2 - h (f_k+1 - f_k)/8 and f_mid = f(t_mid, y_mid),

        R_k = (y_{k+1} - y_k) / h_k - (f_k^+ + 4 f_mid + f_{k+1}^-) / 6.

    The solution's interpolant is the C1 cubic Hermite through (y_k, f_k), which satisfies
    the ODE at both ends and at the midpoint of every interval; its residual between
    those points is O(h^3) (``defect_order``; the nodal error is O(h^4), tests/test_bvp.py).
    Same unknowns, rows and sparsity as :class:`Trapezoid`; the Jacobian blocks carry the
    midpoint's chain rule.  A-stable, not L-stable.
    """

    order = 4
    defect_order = 3

    @staticmethod
    def midpoint_state(yl, yr, fl, fr, h):
        """The scheme's state at the middle of an interval of length h (h broadcast
        against the arrays): (y_k + y_k+1)/2 - h (f_k+1 - f_k)/8."""
        return 0.5 * (yl + yr) - 0.125 * h * (fr - fl)

    @staticmethod
    def control(s, ul, um, ur):
        """The scheme's control at the fraction s in [0, 1] of an interval: the quadratic
        through u_k (s = 0), the midpoint's u_mid (s = 1/2) and u_k+1 (s = 1)."""
        return 2 * (s - 0.5) * (s - 1) * ul - 4 * s * (s - 1) * um + 2 * s * (s - 0.5) * ur

    def slopes(self, problem, y, jac=False):
        out = self.rhs(problem, y, jac)
        fl, fr = out[0], out[1]
        reg = np.flatnonzero(self.regular)
        h = self.h[reg]
        tm = self.t[reg] + 0.5 * h
        ym = self.midpoint_state(y[:, reg], y[:, reg + 1], fl[:, reg], fr[:, reg], h)
        Fm, Jm = problem.rhs(tm, ym, jac)
        fm = 0.5 * (fl + fr)  # junction intervals: unused
        fm[:, reg] = Fm
        mean = (fl + 4.0 * fm + fr) / 6.0
        if not jac:
            return mean, None, None
        Jl, Jr = out[2], out[3]
        Jm = np.moveaxis(Jm, 2, 0)
        hh = h[:, None, None]
        # d y_mid / d y_k = I/2 + h J_k / 8, d y_mid / d y_k+1 = I/2 - h J_k+1 / 8
        dl, dr = Jl / 6.0, Jr / 6.0
        dl[reg] += 4.0 * Jm @ (0.5 * self.eye + 0.125 * hh * Jl[reg]) / 6.0
        dr[reg] += 4.0 * Jm @ (0.5 * self.eye - 0.125 * hh * Jr[reg]) / 6.0
        return mean, dl, dr


# interior points of an interval (fractions) where a scheme's defect is measured: the two
# interior Lobatto points of scipy's solve_bvp (0.5 -+ sqrt(21)/14) and the midpoint
DEFECT_POINTS = np.array([0.5 - np.sqrt(21.0) / 14.0, 0.5, 0.5 + np.sqrt(21.0) / 14.0])


def _interval_defect(problem, t_left, h, pp, groups):
    """Relative ODE residual |s'(tau) - f(tau, s)| / (1 + |f|) of the interpolant at the
    DEFECT_POINTS of the intervals [t_left, t_left + h]: its max per interval for each
    component group.

    Returns
    -------
    ndarray, shape (len(groups), len(h))
    """
    tau = (t_left[:, None] + DEFECT_POINTS[None, :] * h[:, None]).ravel()
    ym = pp(tau)
    dm = pp(tau, 1)
    fm, _ = problem.rhs(tau, ym)
    r = np.abs(dm - fm) / (1.0 + np.abs(fm))  # (ny, (m-1) * 3)
    r = r.reshape(r.shape[0], h.size, DEFECT_POINTS.size).max(axis=2)
    return np.array([r[g].max(axis=0) for g in groups])


#: a mesh pass is converged at the round-off floor when its residual is within this
#: factor of ``tol`` (and |bc| <= bc_tol) and the whole Newton correction is below
#: ``xtol`` (:func:`solve_collocation`)
ROUND_OFF_TOL_FACTOR = 10.0


def _newton(problem, system, y, p, tol, bc_tol, max_iter, sigma, min_step, history, verbose, timing=None,
            xtol=None):
    """Damped Newton on one mesh.  Returns (y, p, status, niter, njev, rel, b); adds the
    seconds of the sparse factorizations and solves to ``timing["linear_solve"]``, and
    counts in ``timing["round_off_passes"]`` a pass that ended at the round-off floor."""
    timing = {} if timing is None else timing
    timing.setdefault("linear_solve", 0.0)
    timing.setdefault("round_off_passes", 0)
    Z = system.join(y, p)
    R, rel, b = system.residual(problem, y, p)
    niter = njev = 0

    def out(status):
        yy, pp = system.split(Z)
        return yy, pp, status, niter, njev, rel, b

    while True:
        rnorm = float(np.max(np.abs(R))) if np.all(np.isfinite(R)) else np.inf
        history.append(rnorm)
        if verbose >= 2:
            print(f"  newton {niter:3d}  |R|_inf {rnorm:.3e}  max rel col {rel.max():.3e}"
                  f"  |bc| {np.max(np.abs(b)):.3e}")
        if not np.isfinite(rnorm):
            return out(5)
        if rel.max() <= tol and np.max(np.abs(b)) <= bc_tol:
            return out(0)
        if niter >= max_iter:
            return out(3)
        _, _, _, J = system.linearize(problem, *system.split(Z))
        njev += 1
        t_lu = time.perf_counter()
        try:
            lu = splu(J)
        except RuntimeError:  # "Factor is exactly singular"
            return out(2)
        dZ = lu.solve(-R)
        timing["linear_solve"] += time.perf_counter() - t_lu
        if not np.all(np.isfinite(dZ)):
            return out(2)
        # at the round-off floor: the whole correction is below xtol of the iterate
        correction = float(np.max(np.abs(dZ) / (1.0 + np.abs(Z))))
        floor = (xtol is not None and correction <= xtol and rel.max() <= ROUND_OFF_TOL_FACTOR * tol
                 and np.max(np.abs(b)) <= bc_tol)
        if floor:
            timing["round_off_passes"] += 1
            if verbose >= 2:
                print(f"  newton: at the round-off floor (correction {correction:.1e} <= xtol {xtol:.0e})")
            return out(0)
        # Armijo backtracking on the 2-norm of the residual: the Newton direction
        # is a descent direction of |R|^2 with slope -2|R|^2.
        r2 = np.linalg.norm(R)
        alpha = 1.0
        while True:
            Zn = Z + alpha * dZ
            Rn, reln, bn = system.residual(problem, *system.split(Zn))
            if np.all(np.isfinite(Rn)) and np.linalg.norm(Rn) <= (1.0 - sigma * alpha) * r2:
                break
            alpha *= 0.5
            if alpha < min_step:
                return out(4)
        Z, R, rel, b = Zn, Rn, reln, bn
        niter += 1


@dataclass
class ArclengthResult:
    """Outcome of :func:`arclength`.

    Attributes
    ----------
    success : bool
        The path crossed ``lam_target``.
    message : str
    y : ndarray, shape (ny, m)
        Success: the path's point at ``lam_target``, linear between the two converged
        path points on either side of it (a guess for Newton at ``lam_target``);
        failure: the last converged path point.
    p : ndarray
        Junction parameters of that point.
    lam : float
        Its parameter value (``lam_target`` on success).
    lam_path : list of float
        The parameter at every converged path point, the start first.
    steps : int
        Converged path steps.
    newton_steps : int
        Corrector iterations over the path.
    turning_points : int
        Sign changes of dlam/ds along the path.
    seconds : float
    """

    success: bool
    message: str
    y: np.ndarray
    p: np.ndarray
    lam: float
    lam_path: list
    steps: int
    newton_steps: int
    turning_points: int
    seconds: float


def arclength(problem_at: Callable, t, y, p, lam0: float, lam_target: float, *, tol: float,
              bc_tol: float | None = None, scheme=None, lam_scale: float | None = None, ds0: float = 0.2,
              ds_max: float = 5.0, ds_min: float = 1e-4, max_steps: int = 200, max_corrector: int = 12,
              lam_max: float | None = None) -> ArclengthResult:
    """Pseudo-arclength continuation (Keller) of the collocation equations R(Z; lam) = 0
    in the scalar lam on the fixed mesh ``t``, from a solution (y, p) at ``lam0`` until
    the path crosses ``lam_target``, through turning points.

    Natural continuation (solving at a sequence of lam values) fails at a turning
    point, where the path of solutions turns back (dZ/dlam grows like
    |lam - lam*|^(-1/2)) and no solution exists just beyond lam* on that branch.  Here
    lam is an unknown too: in the scaled unknowns u = (Z / s_Z, lam / s_lam), with
    s_Z = 1 + |Z_0| and s_lam = ``lam_scale``, each step predicts u + ds tau along the
    unit tangent tau and corrects by damped Newton on

        R(Z; lam) = 0,   tau . (u - u_predicted) = 0,

    whose bordered Jacobian [[dR/dZ S_Z, dR/dlam s_lam], [tau^T]] stays regular at a
    turning point.  The next tangent solves the same matrix with right-hand side
    (0, 1), which keeps its orientation through the turn.  dR/dlam is
    R(Z; lam + s_lam) - R(Z; lam) over s_lam: exact for an R affine in lam (the
    tracking weight kappa of the homotopy), a difference quotient otherwise.

    Parameters
    ----------
    problem_at : callable
        ``problem_at(lam)`` -> a problem of the protocol of :func:`solve_collocation`.
    t : ndarray, shape (m,)
        The mesh (kept; its junction copies already in place).
    y : ndarray, shape (ny, m)
        A solution at ``lam0`` (to ``tol``).
    p : array_like
        Its junction parameters.
    lam0, lam_target : float
    tol, bc_tol : float
        The corrector's test, as ``tol`` and ``bc_tol`` of :func:`solve_collocation`.
    scheme : class, optional
        The collocation scheme (default :class:`Trapezoid`).
    lam_scale : float, optional
        s_lam (default |lam0 - lam_target|).
    ds0, ds_max, ds_min : float
        First, largest and smallest step in the scaled unknowns; a step whose
        corrector fails is halved, one that converges in at most 3 iterations grows
        by 1.5.
    max_steps, max_corrector : int
    lam_max : float, optional
        Give up when lam leaves the interval between ``lam_target`` and ``lam_max``
        (default: 10 ``lam0`` - 9 ``lam_target``), i.e. the path goes away.
    """
    t0 = time.perf_counter()
    scheme = Trapezoid if scheme is None else scheme
    bc_tol = tol if bc_tol is None else bc_tol
    ny = y.shape[0]
    j_times, j_params = _junctions(problem_at(lam0))
    system = scheme(np.asarray(t, dtype=float), ny, (), junction_intervals(t, j_times), j_params)
    Z = system.join(y, np.asarray(p, dtype=float).ravel() if p is not None else np.zeros(0))
    sZ = 1.0 + np.abs(Z)
    s_lam = abs(lam0 - lam_target) if lam_scale is None else float(lam_scale)
    lam_max = 10.0 * lam0 - 9.0 * lam_target if lam_max is None else lam_max
    lo, hi = sorted((lam_target, lam_max))
    side = np.sign(lam0 - lam_target)

    def point(u):
        """(y, p, lam) of the scaled unknowns u."""
        yy, pp = system.split(u[:-1] * sZ)
        return yy, pp, u[-1] * s_lam

    def residual(u):
        yy, pp, lam = point(u)
        return system.residual(problem_at(lam), yy, pp)

    def bordered(u, row):
        yy, pp, lam = point(u)
        R, rel, b, J = system.linearize(problem_at(lam), yy, pp)
        R_lam = system.residual(problem_at(lam + s_lam), yy, pp)[0] - R
        top = sp.hstack([J @ sp.diags(sZ), sp.csc_matrix(R_lam[:, None])])
        return R, rel, b, splu(sp.vstack([top, sp.csr_matrix(np.asarray(row)[None])]).tocsc())

    def result(ok, msg, u, path, steps, newton, turns):
        yy, pp, lam = point(u)
        return ArclengthResult(ok, msg, yy, pp, float(lam), path, steps, newton, turns, time.perf_counter() - t0)

    u = np.concatenate([Z / sZ, [lam0 / s_lam]])
    unit = np.zeros(u.size)
    unit[-1] = 1.0
    try:
        _, _, _, lu = bordered(u, unit)  # the lam row: the tangent with dlam = 1
        tau = lu.solve(unit)
    except RuntimeError as exc:
        return result(False, f"singular bordered Jacobian at the start: {exc}", u, [lam0], 0, 0, 0)
    tau /= np.linalg.norm(tau)
    if tau[-1] * side > 0:  # towards lam_target
        tau = -tau
    ds, path, newton, turns, steps = ds0, [lam0], 0, 0, 0
    while steps < max_steps:
        ok = False
        while ds >= ds_min:
            pred = u + ds * tau
            w = pred
            for it in range(max_corrector + 1):
                try:
                    R, rel, b, lu = bordered(w, tau)
                except RuntimeError:
                    break
                g = float(tau @ (w - pred))
                if rel.max() <= tol and np.max(np.abs(b)) <= bc_tol and abs(g) <= 1e-10:
                    ok = True
                    break
                if it == max_corrector:
                    break
                dw = lu.solve(-np.concatenate([R, [g]]))
                r0 = np.linalg.norm(np.concatenate([R, [g]]))
                alpha = 1.0
                while alpha >= 2.0 ** -10:
                    wn = w + alpha * dw
                    Rn = residual(wn)[0]
                    if np.all(np.isfinite(Rn)) and np.linalg.norm(
                            np.concatenate([Rn, [tau @ (wn - pred)]])) <= (1.0 - 1e-4 * alpha) * r0:
                        break
                    alpha *= 0.5
                else:
                    break
                w = wn
                newton += 1
            if ok:
                break
            ds *= 0.5
        if not ok:
            return result(False, f"corrector failed down to a step of {ds_min:g} at lam = {u[-1] * s_lam:.6g}",
                          u, path, steps, newton, turns)
        steps += 1
        new_tau = lu.solve(unit)
        new_tau /= np.linalg.norm(new_tau)
        if new_tau @ tau < 0:
            new_tau = -new_tau
        if np.sign(new_tau[-1]) != np.sign(tau[-1]):
            turns += 1
        lam_old, lam_new = u[-1] * s_lam, w[-1] * s_lam
        path.append(float(lam_new))
        if np.sign(lam_new - lam_target) != side:  # crossed: the point at lam_target between the two
            theta = (lam_old - lam_target) / (lam_old - lam_new)
            cross = u + theta * (w - u)
            cross[-1] = lam_target / s_lam
            return result(True, f"crossed lam = {lam_target:g} after {steps} steps, {turns} turning point(s)",
                          cross, path, steps, newton, turns)
        if not lo <= lam_new <= hi:
            return result(False, f"the path left [{lo:g}, {hi:g}] (lam = {lam_new:.6g}) after {steps} steps",
                          w, path, steps, newton, turns)
        u, tau = w, new_tau
        if it <= 3:
            ds = min(1.5 * ds, ds_max)
    return result(False, f"{max_steps} steps without crossing lam = {lam_target:g}", u, path, steps, newton, turns)


def junction_intervals(t, j_times) -> np.ndarray:
    """Index of the interval (t_s^-, t_s) of each junction time t_s in the mesh t."""
    return np.array([int(np.flatnonzero(t == np.nextafter(ts, -np.inf))[0]) for ts in j_times], dtype=int)


def boundary_sensitivity(problem, t, y, p=(), dbc_dtheta=None, scheme=None, dR_dtheta=None):
    """Derivatives of a solution of the collocation equations with respect to
    parameters theta that enter its boundary conditions (and, with ``dR_dtheta``, any
    other rows, such as a mesh's times).

    At a solution Z = (y, p) of R(Z, theta) = 0 on the mesh ``t`` (as returned by
    :func:`solve_collocation`), dZ/dtheta = -(dR/dZ)^-1 dR/dtheta, where dR/dtheta is
    zero but in the ny rows of ``bc`` for the first k parameters.  The Jacobian is the
    one Newton uses (one linearization and one sparse LU, whatever the number of
    parameters).

    Parameters
    ----------
    problem : object
        The problem protocol of :func:`solve_collocation` (with ``junction_times`` and
        ``junction_params`` if it has junctions).
    t : ndarray, shape (m,)
        The solution's mesh (its junction copies included).
    y : ndarray, shape (ny, m)
    p : array_like, shape (n_p,)
        The junction parameters.
    dbc_dtheta : ndarray, shape (ny, k)
        d bc(y_a, y_b; theta) / d theta at the solution.
    scheme : class, optional
        The collocation scheme the solution solves (default :class:`Trapezoid`).
    dR_dtheta : ndarray, shape (n_Z, k2), optional
        dR/dtheta of k2 more parameters, every row of the residual (the scheme's order
        of rows: intervals, bc, junctions' extra rows).

    Returns
    -------
    dy_dtheta : ndarray, shape (k + k2, ny, m)
    dp_dtheta : ndarray, shape (k + k2, n_p)

    Raises
    ------
    BipOptError
        The Jacobian is singular there (no unique solution nearby).
    """
    scheme = Trapezoid if scheme is None else scheme
    y = np.asarray(y, dtype=float)
    ny, m = y.shape
    dbc = np.asarray(dbc_dtheta, dtype=float)
    if dbc.ndim != 2 or dbc.shape[0] != ny:
        raise DimensionError("dbc_dtheta", (ny, "k"), dbc.shape)
    j_times, j_params = _junctions(problem)
    system = scheme(np.asarray(t, dtype=float), ny, (), junction_intervals(t, j_times), j_params)
    _, _, _, J = system.linearize(problem, y, np.asarray(p, dtype=float))
    rhs = np.zeros((system.size, dbc.shape[1]))
    rhs[(m - 1) * ny:m * ny] = dbc
    if dR_dtheta is not None:
        dR = np.asarray(dR_dtheta, dtype=float)
        check_shape("dR_dtheta", dR, (system.size, dR.shape[-1]))
        rhs = np.hstack([rhs, dR])
    try:
        dZ = splu(J).solve(-rhs)
    except RuntimeError as exc:  # "Factor is exactly singular"
        raise BipOptError(f"boundary_sensitivity: the collocation Jacobian is singular ({exc})") from None
    k = rhs.shape[1]
    parts = [system.split(dZ[:, j]) for j in range(k)]
    return (np.array([a for a, _ in parts]).reshape(k, ny, m),
            np.array([b for _, b in parts]).reshape(k, system.np))


def _junctions(problem):
    """(junction times, parameters per junction) of a problem (none by default)."""
    j_times = np.asarray(getattr(problem, "junction_times", ()), dtype=float)
    return j_times, [int(v) for v in getattr(problem, "junction_params", [0] * j_times.size)]


def _locate(t, nodes):
    """Indices of ``nodes`` in mesh t (they must be there)."""
    idx = np.searchsorted(t, nodes)
    return idx


def solve_collocation(
    problem,
    t: np.ndarray,
    y: np.ndarray,
    tol: float = 1e-8,
    max_iter: int = 30,
    *,
    bc_tol: float | None = None,
    fixed_nodes: Sequence[float] | None = None,
    refine: bool = False,
    mesh_tol: float = 1e-3,
    max_nodes: int = 10000,
    max_refinements: int = 10,
    max_split: int = 4,
    sigma: float = 1e-4,
    min_step: float = 2.0**-12,
    verbose: int = 0,
    scheme=None,
    progress: Callable | None = None,
    p0=None,
    xtol: float | None = None,
) -> BVPResult:
    """Collocation (a pluggable scheme, trapezoidal by default) solved by sparse damped
    Newton, with optional refinement.

    Discretization: ``(y_{k+1} - y_k)/h_k = (f_k + f_{k+1})/2`` on every interval
    plus ``bc(y_0, y_{m-1}) = 0`` -- ``m * ny`` equations in ``m * ny`` unknowns,
    2nd order (global error O(h^2)), A-stable and symmetric, which suits the
    saddle-type (Hamiltonian) spectrum of the PMP system.  The Jacobian is block
    bidiagonal (two ny x ny blocks per interval) with the ny bc rows coupling the
    first and last nodes; it is assembled from ``jac`` and ``bc_jac`` and factorized
    with :func:`scipy.sparse.linalg.splu` at every Newton step.

    Parameters
    ----------
    problem : object
        The problem protocol of :class:`FunctionProblem` (``ny``, ``rhs``, ``bc``,
        ``bc_jac``).
    t : ndarray, shape (m,)
        Initial mesh, strictly increasing.
    y : ndarray, shape (ny, m)
        Initial guess at the nodes.
    tol : float
        Newton stopping test: every relative collocation residual
        ``|R_k,i| / (1 + |mean f_k,i|)`` <= tol, with R_k the trapezoidal residual
        divided by h_k (unit of dy/dt).  This is the accuracy of the solution of
        the *discrete* equations, not of the ODE (see ``mesh_tol``).
    max_iter : int
        Newton steps per mesh pass.
    bc_tol : float, optional
        Stopping test on max |bc| (default ``tol``).
    fixed_nodes : sequence of float, optional
        Interior times that must be mesh nodes (phase switches); inserted into t if
        absent (guess interpolated linearly) and never removed.  At such a node
        ``fun``/``jac`` are called at ``t_s`` for the interval that starts there and
        at ``nextafter(t_s, -inf)`` for the interval that ends there, so a right-hand
        side that switches at ``t >= t_s`` is integrated one-sidedly on each phase
        (y itself is continuous).
    refine : bool
        If True, after Newton converges on a mesh, the midpoint defect (see
        ``max_residual``) of every interval is compared with ``mesh_tol``, the
        intervals above it are split uniformly into ``ceil(sqrt(defect/mesh_tol))``
        pieces (2..``max_split``; the defect is O(h^2)), and Newton restarts from the
        interpolated solution; repeated until every defect <= mesh_tol (status 0) or
        the next mesh would exceed ``max_nodes`` or ``max_refinements`` passes were
        used (status 1, success False, the last converged solution returned).
    mesh_tol : float
        Tolerance on the relative midpoint defect when ``refine``.
    max_nodes, max_refinements, max_split : int
        Limits of the refinement.
    sigma : float
        Armijo constant: a step alpha is accepted if |R(Y + alpha dY)|_2 <=
        (1 - sigma alpha) |R(Y)|_2; alpha is halved down to ``min_step``.
    min_step : float
        Smallest step before the line search gives up (status 4).
    verbose : {0, 1, 2}
        1: one line per mesh pass; 2: also one line per Newton step.
    scheme : class, optional
        The collocation scheme, built as ``scheme(t, ny, fixed_idx)`` on every mesh
        (default :class:`Trapezoid`).
    progress : callable, optional
        ``progress(mesh_pass, nodes, newton_steps, defect_by_group)`` after every
        converged mesh pass.
    p0 : ndarray, optional
        Initial parameters of the problem's junctions (default zeros).
    xtol : float, optional
        Round-off floor: a mesh pass whose residual is above ``tol`` is converged
        anyway when the whole Newton correction is at most ``xtol`` relative
        (max |dZ| / (1 + |Z|)), the relative collocation residual at most
        ROUND_OFF_TOL_FACTOR * tol and |bc| <= bc_tol; the iterate is kept, the
        correction not taken.  The iterate then cannot move by more than ``xtol`` of
        itself: the residual left is the round-off of its own evaluation (stiff
        penalties make the costate slopes sums of terms ~10^5 times larger), which
        further steps only shuffle.  Such passes are counted in ``round_off_passes``
        and named in the message.  None (default): off, Newton goes on until the
        residual is below ``tol`` or its line search fails (status 4).

    Notes
    -----
    The defect is measured per group of components when the problem has
    ``defect_groups`` (a list of index arrays, e.g. states and costates), and an
    interval is split at an interior switch when the problem has
    ``switch_times(t, y, pp, intervals)`` returning a time (or NaN) per interval.
    Interior conditions: a problem with ``junction_times`` (and ``junction_params``,
    the number of parameters of each) and ``junction(i, y_left, y_right, p_i, jac)``
    returning the ny + n_p_i residuals of junction i (and, with ``jac``, their
    derivatives with respect to y_left, y_right and p_i) gets both copies
    t_s^- and t_s of each junction time in its mesh (:class:`Trapezoid`).

    Returns
    -------
    BVPResult
        ``max_residual`` is the maximum relative midpoint defect of the cubic
        interpolant (the ODE residual), ``residual_history`` the max-norm of the
        scaled residual R before every Newton step (and after the last).  Status
        codes: :data:`NEWTON_STATUS`.
    """
    t, y = _check_initial(t, y)
    bc_tol = tol if bc_tol is None else bc_tol
    ny = y.shape[0]
    fixed = np.unique(np.asarray([] if fixed_nodes is None else fixed_nodes, dtype=float))
    if fixed.size:
        if fixed[0] <= t[0] or fixed[-1] >= t[-1]:
            raise BipOptError(
                f"fixed_nodes must lie strictly inside ({t[0]}, {t[-1]}), got {fixed}"
            )
        scale = t[-1] - t[0]
        k = np.searchsorted(t, fixed)
        present = np.abs(t[np.minimum(k, t.size - 1)] - fixed) <= 1e-12 * scale
        present |= np.abs(t[np.maximum(k - 1, 0)] - fixed) <= 1e-12 * scale
        new = fixed[~present]
        if new.size:
            tn = np.sort(np.concatenate([t, new]))
            y = np.vstack([np.interp(tn, t, yi) for yi in y])
            t = tn
        # snap the fixed times to the mesh values that represent them
        fixed = t[np.argmin(np.abs(t[:, None] - fixed[None, :]), axis=0)]

    # junctions: the mesh holds both copies of each switch time (t_s^-, t_s)
    j_times, j_params = _junctions(problem)
    scale = t[-1] - t[0]
    for ts in j_times:
        left = np.nextafter(ts, -np.inf)
        # a node within round-off of t_s becomes its right copy
        near = np.flatnonzero((np.abs(t - ts) <= 1e-12 * scale) & (t != left))
        if near.size:
            t = t.copy()
            t[near[0]] = ts
            t, y = np.delete(t, near[1:]), np.delete(y, near[1:], axis=1)
        for tt in (left, ts):
            if not np.any(t == tt):
                k = np.searchsorted(t, tt)
                yk = y[:, k] if (k < t.size and tt == left) else np.array([np.interp(tt, t, yi) for yi in y])
                t = np.insert(t, k, tt)
                y = np.insert(y, k, yk, axis=1)
    p = np.zeros(sum(j_params)) if p0 is None else np.asarray(p0, dtype=float).copy()

    scheme = Trapezoid if scheme is None else scheme
    groups = getattr(problem, "defect_groups", None) or [np.arange(ny)]
    counter = _CountedProblem(problem)
    history: list[float] = []
    niter_total = 0
    timing = {"linear_solve": 0.0, "round_off_passes": 0}
    t_start = time.perf_counter()
    n_pass = 0
    mesh_note = ""
    while True:
        n_pass += 1
        system = scheme(t, ny, _locate(t, fixed), junction_intervals(t, j_times), j_params)
        y, p, status, niter, _, rel, b = _newton(
            counter, system, y, p, tol, bc_tol, max_iter, sigma, min_step, history, verbose, timing, xtol
        )
        niter_total += niter
        if status != 0:
            break
        pp = system.interpolant(counter, y)
        grouped = system.defect(counter, y, pp, groups)
        defect = grouped.max(axis=0)
        if verbose >= 1:
            print(f"mesh pass {n_pass}: {t.size} nodes, {niter} Newton steps, "
                  f"max defect {defect.max():.3e}")
        if progress is not None:
            progress(n_pass, t.size, niter, grouped.max(axis=1))
        if not refine or defect.max() <= mesh_tol:
            break
        bad = np.flatnonzero((defect > mesh_tol) & system.regular)
        split = np.ones(defect.size, dtype=int)
        split[bad] = np.clip(np.ceil((defect[bad] / mesh_tol) ** (1.0 / system.defect_order)), 2, max_split)
        # an interval whose defect comes from a switch inside it (an active set or a
        # penalty changing) is split at the switch instead: each side is then smooth
        at = np.full(defect.size, np.nan)
        if hasattr(problem, "switch_times"):
            at[bad] = problem.switch_times(t, y, pp, bad)
            # a switch at an end (a node already placed on it, moved a little since) is
            # left to the uniform split, which halves the interval around it
            inside = (at > t[:-1] + 0.05 * system.h) & (at < t[1:] - 0.05 * system.h) & system.regular
            at[~inside] = np.nan
        m_new = int(split[np.isnan(at)].sum() + 2 * np.isfinite(at).sum()) + 1
        if m_new > max_nodes or n_pass > max_refinements:
            status = 1
            limit = (f"max_nodes={max_nodes} (next mesh {m_new} nodes)"
                     if m_new > max_nodes else f"max_refinements={max_refinements}")
            mesh_note = f"mesh limit {limit} hit with max defect {defect.max():.2e} > mesh_tol {mesh_tol:.1e}; "
            break
        # uniform subdivision of each interval into split[k] pieces, or at its switch
        parts = []
        for k in range(defect.size):
            if np.isfinite(at[k]):
                parts.append(np.array([t[k], at[k]]))
            else:
                parts.append(t[k] + np.arange(split[k]) / split[k] * system.h[k])
        t = np.concatenate(parts + [t[-1:]])
        y = pp(t)

    # final figures on the final mesh
    defect_by_group = None
    if status in (0, 1):
        pp = system.interpolant(counter, y)
        grouped = system.defect(counter, y, pp, groups)
        defect_by_group = [float(g.max()) for g in grouped]
        max_res = float(max(defect_by_group))
        res_label = "max defect"
    else:
        # the iterate does not solve the discrete equations: report their residual
        res_label = "max_residual = max rel collocation residual"
        max_res = float(np.nanmax(rel)) if np.any(np.isfinite(rel)) else np.inf
        fl, fr = system.rhs(counter, y)
        # a failed iterate may make fun non-finite; fall back to linear then
        finite = np.all(np.isfinite(fl)) and np.all(np.isfinite(fr))
        pp = _hermite(t, y, fl, fr, ~system.regular) if finite else _linear(t, y)
    bc_res = float(np.max(np.abs(b))) if np.all(np.isfinite(b)) else np.inf
    seconds = time.perf_counter() - t_start
    figures = (
        f"{niter_total} Newton steps, {n_pass} mesh pass(es), {t.size} nodes, "
        f"last |R|_inf {history[-1]:.2e}, max rel collocation residual "
        f"{np.max(rel):.2e} (tol {tol:.1e}), max |bc| {bc_res:.2e} (bc_tol {bc_tol:.1e}), "
        f"{res_label} {max_res:.2e}"
    )
    if status == 0 and refine:
        figures += f" (mesh_tol {mesh_tol:.1e})"
    if timing["round_off_passes"]:
        figures += (f"; {timing['round_off_passes']} mesh pass(es) ended at the round-off floor (the Newton "
                    f"correction <= xtol {xtol:.0e} relative, the residual <= {ROUND_OFF_TOL_FACTOR:g} tol)")
    message = NEWTON_STATUS[status] + ": " + mesh_note + figures
    if verbose >= 1:
        print(message)
    return BVPResult(
        success=status == 0,
        status=status,
        message=message,
        t=t,
        y=y,
        sol=_Interpolant(pp),
        niter=niter_total,
        n_nodes=int(t.size),
        max_residual=max_res,
        bc_residual=bc_res,
        nfev=counter.nfev,
        njev=counter.njev,
        seconds=seconds,
        residual_history=history,
        n_refine=n_pass,
        solver="newton",
        linear_solve_seconds=timing["linear_solve"],
        defect_by_group=defect_by_group,
        p=p,
        round_off_passes=int(timing["round_off_passes"]),
    )


def solve_bvp_newton(
    fun: Callable,
    jac: Callable,
    bc: Callable,
    bc_jac: Callable,
    t: np.ndarray,
    y: np.ndarray,
    tol: float = 1e-8,
    max_iter: int = 30,
    **options,
) -> BVPResult:
    """:func:`solve_collocation` of the BVP given by ``fun``, ``jac``, ``bc``, ``bc_jac``
    (module docstring); every option of :func:`solve_collocation` applies."""
    y = np.asarray(y, dtype=float)
    return solve_collocation(FunctionProblem(fun, jac, bc, bc_jac, y.shape[0]), t, y, tol, max_iter,
                             **options)


class _CountedProblem:
    """A problem wrapper counting right-hand-side and Jacobian evaluations."""

    def __init__(self, problem):
        self.problem = problem
        self.ny = problem.ny
        self.bc, self.bc_jac = problem.bc, problem.bc_jac
        self.nfev = self.njev = 0

    def rhs(self, t, y, jac=False):
        self.nfev += 1
        self.njev += int(jac)
        return self.problem.rhs(t, y, jac)

    def junction(self, i, yl, yr, p, jac=False):
        return self.problem.junction(i, yl, yr, p, jac)


def _linear(t, y) -> PPoly:
    """Piecewise-linear interpolant (for failed solves whose fun values may be nan)."""
    h = np.diff(t)
    c = np.empty((2, y.shape[0], t.size - 1))
    c[0] = (y[:, 1:] - y[:, :-1]) / h
    c[1] = y[:, :-1]
    return PPoly(np.moveaxis(c, 1, 0), t, extrapolate=True, axis=1)


# --------------------------------------------------------------------------------------
# continuation
# --------------------------------------------------------------------------------------
def continuation(
    make_problem: Callable,
    levels: Sequence,
    t: np.ndarray,
    y: np.ndarray,
    solver: Callable = solve_bvp_newton,
    callback: Callable | None = None,
    solver_kwargs: dict | None = None,
) -> list:
    """Solve a sequence of problems, each warm-started from the previous solution.

    Parameters
    ----------
    make_problem : callable
        ``make_problem(level) -> (fun, jac, bc, bc_jac)``.
    levels : sequence
        Continuation levels in order (e.g. penalty factors r = 1, 10, 100, ...).
    t : ndarray, shape (m,)
        Initial mesh.
    y : ndarray, shape (ny, m)
        Initial guess for the first level.
    solver : callable
        ``solver(fun, jac, bc, bc_jac, t, y, **solver_kwargs) -> BVPResult``;
        :func:`solve_bvp_newton` or :func:`solve_bvp_scipy`.
    callback : callable, optional
        ``callback(level, result)`` after every level (progress display).
    solver_kwargs : dict, optional
        Extra keyword arguments of ``solver``.

    Returns
    -------
    list of (level, BVPResult)
        One entry per level attempted.  The loop stops at the first level whose
        result is not a success, and that failed result is the last entry; the
        next level starts from the previous level's mesh ``result.t`` and nodes
        ``result.y``.  A result is a success only if the solver said so and its y
        is finite; a numerical exception of the solver (ArithmeticError,
        LinAlgError) is turned into a failed result with status -1.
    """
    kw = {} if solver_kwargs is None else dict(solver_kwargs)
    t, y = _check_initial(t, y)
    out = []
    for level in levels:
        fun, jac, bc, bc_jac = make_problem(level)
        t0 = time.perf_counter()
        try:
            res = solver(fun, jac, bc, bc_jac, t, y, **kw)
        except (ArithmeticError, np.linalg.LinAlgError) as exc:
            res = BVPResult(
                success=False, status=-1,
                message=f"solver raised {type(exc).__name__}: {exc}",
                t=t, y=y, sol=_Interpolant(_linear(t, y)), n_nodes=int(t.size),
                seconds=time.perf_counter() - t0,
            )
        if res.success and not np.all(np.isfinite(res.y)):
            res.success = False
            res.message = "non-finite solution reported as converged; " + res.message
        out.append((level, res))
        if callback is not None:
            callback(level, res)
        if not res.success:
            break
        t, y = res.t, res.y
    return out
