"""Pointwise maximization of the Hamiltonian over the admissible controls, eq. (47).

With H(x, u, w) = w^T F(x, u) - L(x, u), L = 1/2 u^T D u + (terms without u) and
F = f(x) + B*(x) u, maximizing H over u at fixed (x, w) is the dense convex QP

    minimize_u   1/2 u^T D u - g^T u          g = B*(x)^T w_p
    subject to   box_lower <= u <= box_upper      (torque limits, N >= 0, ...)
                 lower <= A u <= upper            (general rows)

D is constant, diagonal and positive (cost weights); nu = 6 in single support
(joint torques, N m) and 8 or 9 in double support (torques, then the front-foot
forces/moment, N, N[, N m]).  The general rows encode the front-foot contact
polytope and the rear/stance-foot reactions r = r0 + R u kept unilateral and
non-sliding; they depend on the state, so A and its bounds change from mesh node to
mesh node while D does not.

:class:`PointwiseQP` keeps ONE ProxSuite dense QP, initialised on the first call and
then updated (g, A, bounds only: H = D never changes) and warm-started from the
previous node's primal-dual solution.

Multiplier sign convention
--------------------------
ProxSuite returns one multiplier per double-sided row, ``z``, with the stationarity

    D u - g + A^T z_rows + z_box = 0,                                         (S)

z_i > 0 when the upper bound of row i is active, z_i < 0 when the lower bound is.
The optimal-control side writes the problem as

    maximize H(x, u, w)  subject to  c(x, u) <= 0,   mu >= 0,
    c = [A u - upper ; lower - A u ; u - box_upper ; box_lower - u],

Lagrangian H - mu^T c, so that the costate obeys

    wdot = -dH/dx + (dc/dx)^T mu,       dH/du - (dc/du)^T mu = 0.

Since dH/du = g - D u and dc/du = [A; -A; I; -I], (S) holds exactly with

    mu = [z_rows^+ ; z_rows^- ; z_box^+ ; z_box^-],   z^+ = max(z, 0), z^- = max(-z, 0)

(:func:`one_sided_multipliers`, :meth:`QPResult.mu`).  For the adjoint of a row
whose A, lower, upper depend on x:

    (dc/dx)^T mu = sum_i z_i d(A_i u)/dx - z_i^+ d upper_i/dx + z_i^- d lower_i/dx.

Rows with an infinite bound never carry a multiplier on that side.

Accuracy
--------
ProxSuite stops on the primal and dual residuals only; alone, these let an active
bound sit 1e-6 inside the box with a positive multiplier (measured: 3.6e-6 with
eps_abs = 1e-10).  The duality gap check is therefore switched on, which enforces
complementarity; even so the gap bounds mu * slack, not min(mu, slack), and
residuals of 1e-8..1e-6 (scaled) remain at degenerate vertices (friction-cone apex),
with small multipliers of the wrong sign.  Each ProxSuite solution is therefore
polished on its active set (:func:`_polish`: equality-constrained KKT solve, then
non-negative least squares for mu), and the polished pair is kept only if its KKT
residual is smaller.  Tolerances are relative (eps_rel) with a small absolute floor
(eps_abs), because g reaches 1e5 at costate scale.  :func:`kkt_residual` measures
the result in the scaled form described there (measured max 1e-12 on 600 random
contact QPs, nu = 6, 8, 9).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional

import numpy as np
import proxsuite

from .errors import BipOptError, ConfigError, DimensionError, check_shape

_proxqp = proxsuite.proxqp
_SOLVED = _proxqp.QPSolverOutput.PROXQP_SOLVED
#: data beyond this (|g|, finite bounds) is no pointwise QP of a gait: the node fails
QP_DATA_LIMIT = 1e12

__all__ = [
    "QPFailure",
    "QPResult",
    "AlongResult",
    "PointwiseQP",
    "solve_along",
    "one_sided_multipliers",
    "kkt_residual",
    "kkt_residuals",
    "clip_solution",
]


class QPFailure(BipOptError):
    """ProxSuite did not return PROXQP_SOLVED for a pointwise QP.

    The QP data are kept for debugging; the problem is
    min 1/2 u^T H u - g^T u s.t. box_lower <= u <= box_upper, lower <= A u <= upper.

    Attributes
    ----------
    status : proxsuite.proxqp.QPSolverOutput
        Anything but PROXQP_SOLVED (PRIMAL_INFEASIBLE, MAX_ITER_REACHED, ...).
    H : ndarray, shape (nu, nu)
    g : ndarray, shape (nu,)
        Linear term in the maximization sign (ProxSuite received -g).
    A : ndarray, shape (n_in, nu)
    lower, upper : ndarray, shape (n_in,)
    box_lower, box_upper : ndarray, shape (nu,)
    iterations : int
    pri_res, dua_res : float
        ProxSuite's last residuals.
    x, z : ndarray
        ProxSuite's last iterate: x shape (nu,), z shape (n_in + nu,) (rows then box).
    qp : proxsuite.proxqp.dense.QP
        The solver object itself; :class:`PointwiseQP` replaces it by a fresh one,
        so this one is left untouched.
    """

    def __init__(self, status, H, g, A, lower, upper, box_lower, box_upper, qp):
        self.status = status
        self.H = np.array(H, dtype=float)
        self.g = np.array(g, dtype=float)
        self.A = np.array(A, dtype=float)
        self.lower = np.array(lower, dtype=float)
        self.upper = np.array(upper, dtype=float)
        self.box_lower = np.array(box_lower, dtype=float)
        self.box_upper = np.array(box_upper, dtype=float)
        self.qp = qp
        info = qp.results.info
        self.iterations = int(info.iter)
        self.pri_res = float(info.pri_res)
        self.dua_res = float(info.dua_res)
        self.x = np.array(qp.results.x, dtype=float)
        self.z = np.array(qp.results.z, dtype=float)
        super().__init__(
            f"pointwise QP (nu={self.g.size}, n_in={self.A.shape[0]}) not solved: {status} "
            f"after {self.iterations} iterations (pri_res={self.pri_res:.3g}, "
            f"dua_res={self.dua_res:.3g}, |g|_inf={np.max(np.abs(self.g), initial=0.0):.3g})"
        )


def one_sided_multipliers(z: np.ndarray):
    """Split ProxSuite multipliers of double-sided rows into mu >= 0 of one-sided rows.

    Parameters
    ----------
    z : ndarray, shape (m,)
        Multipliers of lower <= C u <= upper, in the convention of (S) (module
        docstring): positive on an active upper bound, negative on an active lower one.

    Returns
    -------
    mu_upper, mu_lower : ndarray, shape (m,)
        mu_upper = max(z, 0) for C u - upper <= 0, mu_lower = max(-z, 0) for
        lower - C u <= 0; both >= 0 and z = mu_upper - mu_lower.
    """
    z = np.asarray(z, dtype=float)
    return np.maximum(z, 0.0), np.maximum(-z, 0.0)


@dataclasses.dataclass
class QPResult:
    """Solution of one pointwise QP.

    Attributes
    ----------
    u : ndarray, shape (nu,)
        Maximizer of H (N m, then N, N[, N m]).
    z_rows : ndarray, shape (n_in,)
        Multipliers of the general rows, ProxSuite sign (module docstring, (S)).
    z_box : ndarray, shape (nu,)
        Multipliers of the box, same sign convention.
    iterations : int
        ProxSuite's (inner) iteration count of this solve.
    status : proxsuite.proxqp.QPSolverOutput
        Always PROXQP_SOLVED (otherwise :class:`QPFailure` is raised).
    solve_time : float
        Wall time of ``qp.solve()`` (s), update/init excluded.
    """

    u: np.ndarray
    z_rows: np.ndarray
    z_box: np.ndarray
    iterations: int
    status: object
    solve_time: float = 0.0

    def mu(self) -> np.ndarray:
        """mu >= 0 of c = [A u - upper; lower - A u; u - box_upper; box_lower - u] <= 0.

        Returns
        -------
        ndarray, shape (2 n_in + 2 nu,)
            [z_rows^+, z_rows^-, z_box^+, z_box^-].
        """
        ru, rl = one_sided_multipliers(self.z_rows)
        bu, bl = one_sided_multipliers(self.z_box)
        return np.concatenate([ru, rl, bu, bl])


@dataclasses.dataclass
class AlongResult:
    """Stacked solutions along N mesh nodes.

    Attributes
    ----------
    u : ndarray, shape (N, nu)
    z_rows : ndarray, shape (N, n_in)
    z_box : ndarray, shape (N, nu)
    iterations : ndarray of int, shape (N,)
    solve_time : ndarray, shape (N,)
        Seconds per node.
    """

    u: np.ndarray
    z_rows: np.ndarray
    z_box: np.ndarray
    iterations: np.ndarray
    solve_time: np.ndarray


def _diag_weights(D, nu: int) -> np.ndarray:
    """D as the (nu, nu) matrix; accepts the diagonal (nu,) or the matrix itself."""
    D = np.asarray(D, dtype=float)
    if D.shape == (nu,):
        D = np.diag(D)
    check_shape("weight matrix D", D, (nu, nu))
    if not np.allclose(D, D.T, rtol=0, atol=1e-14 * np.max(np.abs(D), initial=1.0)):
        raise ConfigError("D", "non-symmetric matrix", "must be symmetric positive definite")
    if np.linalg.eigvalsh(D).min() <= 0.0:
        raise ConfigError("D", "matrix", "must be positive definite")
    return D


class PointwiseQP:
    """One ProxSuite dense QP reused along a mesh for the maximization (47).

    Parameters
    ----------
    nu : int
        Number of controls (6, 8 or 9).
    n_in : int
        Number of general rows lower <= A u <= upper (fixed; pad unused rows with
        zero rows and infinite bounds).
    D : ndarray, shape (nu,) or (nu, nu)
        Control weights of L, symmetric positive definite (diagonal in the paper).
    box_lower, box_upper : ndarray, shape (nu,), optional
        Default box used when :meth:`solve` receives none; -inf / +inf by default.
    eps_abs, eps_rel : float
        ProxSuite tolerances on the primal/dual residuals and the duality gap:
        residual <= eps_abs + eps_rel * (scale of the terms), in the units of g and
        of A u.  The defaults give :func:`kkt_residual` <= 1e-9 at |g| up to 1e5.
    max_iter : int
        ProxSuite's outer (ALM) iteration limit.  With eps_primal_inf = 1e-12 an
        infeasible node is practically never detected as such: it ends at
        MAX_ITER_REACHED, after ~16 s at 10000 (8 ms at 1000).  Some feasible
        degenerate nodes need more than 1000 outer iterations, hence the default.
    warm_start : bool
        True: WARM_START_WITH_PREVIOUS_RESULT from the previous node.  False:
        NO_INITIAL_GUESS (every solve is cold; used to compare).
    update_preconditioner : bool
        Recompute ProxSuite's Ruiz equilibration on every update (A changes).
    """

    def __init__(
        self,
        nu: int,
        n_in: int,
        D,
        *,
        box_lower=None,
        box_upper=None,
        eps_abs: float = 1e-10,
        eps_rel: float = 1e-12,
        max_iter: int = 10000,
        warm_start: bool = True,
        update_preconditioner: bool = True,
        polish: bool = True,
    ):
        if nu < 1:
            raise ConfigError("nu", nu, "must be >= 1")
        if n_in < 0:
            raise ConfigError("n_in", n_in, "must be >= 0")
        self.nu = int(nu)
        self.n_in = int(n_in)
        self.D = _diag_weights(D, self.nu)
        self.box_lower = self._vec("box_lower", box_lower, self.nu, -np.inf)
        self.box_upper = self._vec("box_upper", box_upper, self.nu, np.inf)
        self.eps_abs = float(eps_abs)
        self.eps_rel = float(eps_rel)
        self.max_iter = int(max_iter)
        self.warm_start = bool(warm_start)
        self.update_preconditioner = bool(update_preconditioner)
        self.polish = bool(polish)
        self.qp = None
        self.n_solves = 0
        self._new_qp()

    @staticmethod
    def _vec(what, v, n, default):
        if v is None:
            return np.full(n, default)
        v = np.asarray(v, dtype=float)
        if v.shape == ():
            v = np.full(n, float(v))
        check_shape(what, v, (n,))
        return v

    def _new_qp(self):
        qp = _proxqp.dense.QP(self.nu, 0, self.n_in, True)
        s = qp.settings
        # must be set before init(): init reads it to decide what to allocate/reuse
        s.initial_guess = (
            _proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            if self.warm_start
            else _proxqp.InitialGuess.NO_INITIAL_GUESS
        )
        s.eps_abs = self.eps_abs
        s.eps_rel = self.eps_rel
        # primal/dual residuals alone leave complementarity at ~1e-6 (module docstring)
        s.check_duality_gap = True
        s.eps_duality_gap_abs = self.eps_abs
        s.eps_duality_gap_rel = self.eps_rel
        # default 1e-4 falsely reports PRIMAL_INFEASIBLE on friction cones at |g| ~ 1e5
        s.eps_primal_inf = 1e-12
        s.eps_dual_inf = 1e-12
        s.max_iter = self.max_iter
        s.verbose = False
        self.qp = qp
        self._initialised = False

    def _data(self, g, A, lower, upper, box_lower, box_upper):
        nu, m = self.nu, self.n_in
        g = np.asarray(g, dtype=float)
        check_shape("linear term g = B*^T w_p", g, (nu,))
        if m > 0:
            if A is None:
                raise DimensionError("rows A", (m, nu), ())
            A = np.asarray(A, dtype=float)
            check_shape("rows A", A, (m, nu))
        elif A is not None and np.size(A) != 0:
            raise DimensionError("rows A", (0, nu), np.shape(A))
        else:
            A = np.zeros((0, nu))
        lower = self._vec("row lower bounds", lower, m, -np.inf)
        upper = self._vec("row upper bounds", upper, m, np.inf)
        box_lower = self.box_lower if box_lower is None else self._vec("box_lower", box_lower, nu, 0)
        box_upper = self.box_upper if box_upper is None else self._vec("box_upper", box_upper, nu, 0)
        for arr in (g, A):
            if not np.all(np.isfinite(arr)):
                raise BipOptError("pointwise QP: g and A must be finite")
        return g, A, lower, upper, box_lower, box_upper

    def solve(self, g, A=None, lower=None, upper=None, box_lower=None, box_upper=None) -> QPResult:
        """Maximize H over the admissible set at one node.

        Parameters
        ----------
        g : ndarray, shape (nu,)
            B*(x)^T w_p (units of u times D: N m for torque rows, N for force rows).
        A : ndarray, shape (n_in, nu)
            General rows; required if n_in > 0.
        lower, upper : ndarray, shape (n_in,), optional
            Row bounds, -inf / +inf where absent (default: absent).
        box_lower, box_upper : ndarray, shape (nu,), optional
            Box bounds; default: those given to the constructor.

        Returns
        -------
        QPResult

        Raises
        ------
        QPFailure
            Status not PROXQP_SOLVED (infeasible rows, iteration limit, ...).  The
            failed solver object goes with the exception; the next call starts cold.
        """
        g, A, lower, upper, box_lower, box_upper = self._data(g, A, lower, upper, box_lower, box_upper)
        C = A if self.n_in > 0 else None
        l = lower if self.n_in > 0 else None
        uu = upper if self.n_in > 0 else None
        qp = self.qp
        if not self._initialised:
            qp.init(self.D, -g, None, None, C, l, uu, box_lower, box_upper)
            self._initialised = True
        else:
            # init() was followed by solve(): update() before the first solve segfaults
            qp.update(
                g=-g, C=C, l=l, u=uu, l_box=box_lower, u_box=box_upper,
                update_preconditioner=self.update_preconditioner,
            )
        t0 = time.perf_counter()
        qp.solve()
        elapsed = time.perf_counter() - t0
        self.n_solves += 1
        res = qp.results
        status = res.info.status
        if status != _SOLVED:
            self._new_qp()  # do not warm start from a failed iterate; keep the old object
            raise QPFailure(status, self.D, g, A, lower, upper, box_lower, box_upper, qp)
        z = np.array(res.z, dtype=float)
        out = QPResult(
            u=np.array(res.x, dtype=float),
            z_rows=z[: self.n_in],
            z_box=z[self.n_in:],
            iterations=int(res.info.iter),
            status=status,
            solve_time=elapsed,
        )
        if self.polish:
            out = _polish(self.D, g, A, lower, upper, box_lower, box_upper, out)
        # ProxSuite leaves ~1e-30 on sides without a bound; the adjoint must not see them
        out.z_rows[((out.z_rows > 0) & np.isinf(upper)) | ((out.z_rows < 0) & np.isinf(lower))] = 0.0
        out.z_box[((out.z_box > 0) & np.isinf(box_upper)) | ((out.z_box < 0) & np.isinf(box_lower))] = 0.0
        return out

    def solve_along(self, gs, As=None, lowers=None, uppers=None, box_lowers=None, box_uppers=None) -> AlongResult:
        """Solve at N nodes in order, each warm-started from the previous one.

        Parameters
        ----------
        gs : ndarray, shape (N, nu)
        As : ndarray, shape (N, n_in, nu), optional
        lowers, uppers : ndarray, shape (N, n_in), optional
        box_lowers, box_uppers : ndarray, shape (N, nu), optional
            Absent: the constructor's box at every node.

        Returns
        -------
        AlongResult

        Raises
        ------
        QPFailure
            At the first node that fails; ``exc.node`` is its index.
        """
        gs = np.asarray(gs, dtype=float)
        if gs.ndim != 2 or gs.shape[1] != self.nu:
            raise DimensionError("gs", ("N", self.nu), gs.shape)
        N = gs.shape[0]
        pick = lambda seq, k: None if seq is None else seq[k]  # noqa: E731
        out = AlongResult(
            u=np.zeros((N, self.nu)),
            z_rows=np.zeros((N, self.n_in)),
            z_box=np.zeros((N, self.nu)),
            iterations=np.zeros(N, dtype=int),
            solve_time=np.zeros(N),
        )
        for k in range(N):
            try:
                r = self.solve(
                    gs[k], pick(As, k), pick(lowers, k), pick(uppers, k),
                    pick(box_lowers, k), pick(box_uppers, k),
                )
            except QPFailure as exc:
                exc.node = k
                raise
            out.u[k] = r.u
            out.z_rows[k] = r.z_rows
            out.z_box[k] = r.z_box
            out.iterations[k] = r.iterations
            out.solve_time[k] = r.solve_time
        return out


def solve_along(gs, As=None, lowers=None, uppers=None, *, D=None, box_lowers=None,
                box_uppers=None, qp: Optional[PointwiseQP] = None, **options) -> AlongResult:
    """Convenience wrapper of :meth:`PointwiseQP.solve_along`.

    Parameters
    ----------
    gs, As, lowers, uppers, box_lowers, box_uppers
        As in :meth:`PointwiseQP.solve_along`.
    D : ndarray, shape (nu,) or (nu, nu)
        Required when ``qp`` is None.
    qp : PointwiseQP, optional
        Reused (and left warm) if given.
    **options
        Passed to :class:`PointwiseQP` when it is built here.
    """
    gs = np.asarray(gs, dtype=float)
    if qp is None:
        if D is None:
            raise ConfigError("D", None, "required when no PointwiseQP is given")
        n_in = 0 if As is None else np.shape(As)[1]
        qp = PointwiseQP(gs.shape[1], n_in, D, **options)
    return qp.solve_along(gs, As, lowers, uppers, box_lowers, box_uppers)


def _polish(H, g, A, lower, upper, box_lower, box_upper, sol: QPResult,
            active_tol: float = 1e-9) -> QPResult:
    """Refine a ProxSuite solution on its active set (kept only if the KKT residual drops).

    ProxSuite's augmented Lagrangian leaves u within ~1e-8 (relative) of the optimum
    and, at degenerate vertices (friction cone apex N = 0: three constraints active in
    the plane (T, N)), small multipliers of the wrong sign.  Here:

    1. a side of a row or box entry is taken active when its scaled slack is below
       ``active_tol`` or below its scaled multiplier (natural residual);
    2. u solves the equality-constrained KKT system on that set (least squares: the
       set may be rank deficient, the u part is still unique since H > 0);
    3. mu >= 0 solves the non-negative least squares  min |G_a^T mu - (g - H u)|,
       G_a the outward normals of the active sides, so that the multipliers have
       the sign of the documented convention by construction.

    The refined pair replaces the input only if :func:`kkt_residuals` decreases.
    """
    from scipy.optimize import nnls

    nu = g.size
    m = A.shape[0]
    u = sol.u
    M = np.vstack([A, np.eye(nu)])
    val = M @ u
    lo = np.concatenate([lower, box_lower])
    up = np.concatenate([upper, box_upper])
    z = np.concatenate([sol.z_rows, sol.z_box])
    s_d = max(1.0, np.max(np.abs(g)), np.max(np.abs(H @ u)))
    s_p = max(1.0, np.max(np.abs(val)))
    with np.errstate(invalid="ignore"):
        sl_up = (up - val) / s_p
        sl_lo = (val - lo) / s_p
        act_up = np.isfinite(up) & ((sl_up <= active_tol) | (z / s_d > sl_up))
        act_lo = np.isfinite(lo) & ((sl_lo <= active_tol) | (-z / s_d > sl_lo)) & ~act_up
    # step 2: u on the active set
    rows = np.concatenate([M[act_up], M[act_lo]])
    ba = np.concatenate([up[act_up], lo[act_lo]])
    na = rows.shape[0]
    if na == 0:
        u_new = np.linalg.solve(H, g)
    else:
        K = np.block([[H, rows.T], [rows, np.zeros((na, na))]])
        sol_k = np.linalg.lstsq(K, np.concatenate([g, ba]), rcond=None)[0]
        u_new = sol_k[:nu]
    if not np.all(np.isfinite(u_new)):
        return sol
    # step 3: multipliers >= 0 on the active sides, normals +M_i (upper), -M_i (lower)
    z_new = np.zeros(m + nu)
    if na > 0:
        G = np.concatenate([M[act_up], -M[act_lo]])
        mu, _ = nnls(G.T, g - H @ u_new)  # same scaling both sides: mu in units of g
        n_up = int(act_up.sum())
        z_new[act_up] = mu[:n_up]
        z_new[act_lo] = -mu[n_up:]
    cand = dataclasses.replace(sol, u=u_new, z_rows=z_new[:m], z_box=z_new[m:])
    r_old = kkt_residuals(H, g, A, lower, upper, box_lower, box_upper, sol)["max"]
    r_new = kkt_residuals(H, g, A, lower, upper, box_lower, box_upper, cand)["max"]
    return cand if r_new < r_old else sol


def clip_solution(g, D, box_lower=None, box_upper=None) -> QPResult:
    """Closed-form maximizer when only a box constrains u and D is diagonal.

    u = clip(g / D, box_lower, box_upper), z_box = g - D u (sign of (S)).  Independent
    of ProxSuite; the reference of the tests.

    Parameters
    ----------
    g : ndarray, shape (nu,)
    D : ndarray, shape (nu,) or diagonal (nu, nu)
    box_lower, box_upper : ndarray, shape (nu,), optional
    """
    g = np.asarray(g, dtype=float)
    nu = g.size
    D = np.asarray(D, dtype=float)
    if D.ndim == 2:
        if np.any(D - np.diag(np.diag(D))):
            raise ConfigError("D", "non-diagonal matrix", "clip_solution needs a diagonal D")
        D = np.diag(D)
    check_shape("D diagonal", D, (nu,))
    lb = np.full(nu, -np.inf) if box_lower is None else np.asarray(box_lower, dtype=float)
    ub = np.full(nu, np.inf) if box_upper is None else np.asarray(box_upper, dtype=float)
    u = np.clip(g / D, lb, ub)
    return QPResult(u=u, z_rows=np.zeros(0), z_box=g - D * u, iterations=0, status=_SOLVED)


def kkt_residuals(H, g, A, lower, upper, box_lower, box_upper, sol, *, scaled: bool = True) -> dict:
    """Stationarity, primal-feasibility and complementarity residuals (infinity norms).

    Problem: min 1/2 u^T H u - g^T u s.t. box_lower <= u <= box_upper,
    lower <= A u <= upper, multipliers in the sign of (S) (module docstring).

    Scaling (``scaled=True``): with s_d = max(1, |g_j|, |(H u)_j|) over the entries with
    curvature (H_jj >= 1e-3 max H_jj: not the elastic slacks, :func:`_curved`) (units of g) and
    s_p = max(1, |u|_inf, |A u|_inf) (units of u and A u),

    * stationarity  |H u - g + A^T z_rows + z_box|_inf / s_d
    * primal        max violation of the rows and of the box / s_p
    * complementarity  max_i |min(mu_i / s_d, slack_i / s_p)| over both sides of
      every row and box entry, mu = one-sided multipliers (>= 0 by construction),
      slack = upper - A u or A u - lower (resp. for the box); infinite bounds skipped.

    ``scaled=False`` sets s_d = s_p = 1.

    Parameters
    ----------
    H : ndarray, shape (nu, nu) or (nu,) (diagonal)
    g : ndarray, shape (nu,)
    A : ndarray, shape (m, nu) or None
    lower, upper : ndarray, shape (m,) or None (-inf / +inf)
    box_lower, box_upper : ndarray, shape (nu,) or None (-inf / +inf)
    sol : QPResult or any object with u, z_rows, z_box

    Returns
    -------
    dict with float entries "stationarity", "primal", "complementarity", "max".
    """
    g = np.asarray(g, dtype=float)
    nu = g.size
    H = np.asarray(H, dtype=float)
    if H.ndim == 1:
        H = np.diag(H)
    A = np.zeros((0, nu)) if A is None else np.asarray(A, dtype=float).reshape(-1, nu)
    m = A.shape[0]
    full = lambda v, n, d: np.full(n, d) if v is None else np.asarray(v, dtype=float)  # noqa: E731
    lower, upper = full(lower, m, -np.inf), full(upper, m, np.inf)
    box_lower, box_upper = full(box_lower, nu, -np.inf), full(box_upper, nu, np.inf)
    u = np.asarray(sol.u, dtype=float)
    z_rows = np.asarray(sol.z_rows, dtype=float).reshape(m)
    z_box = np.asarray(sol.z_box, dtype=float).reshape(nu)
    Au = A @ u
    Hu = H @ u
    if scaled:
        # over the entries with curvature only, as in the active-set tests (dual_scale): the
        # elastic slacks' cost 1e6 would scale every residual down by 1e4-1e6
        d = np.diag(H)
        s_d = max(float(dual_scale(d, g)), np.max(np.abs(Hu[_curved(d)]), initial=0.0))
        s_p = max(1.0, np.max(np.abs(u)), np.max(np.abs(Au), initial=0.0))
    else:
        s_d = s_p = 1.0
    stat = np.max(np.abs(Hu - g + A.T @ z_rows + z_box)) / s_d
    val = np.concatenate([Au, u])
    lo = np.concatenate([lower, box_lower])
    up = np.concatenate([upper, box_upper])
    z = np.concatenate([z_rows, z_box])
    with np.errstate(invalid="ignore"):  # inf - inf never occurs; inf bounds skipped below
        viol = np.maximum(np.maximum(val - up, lo - val), 0.0)
    primal = np.max(viol, initial=0.0) / s_p
    mu_up, mu_lo = one_sided_multipliers(z)
    comp = 0.0
    for mu, slack, finite in ((mu_up, up - val, np.isfinite(up)), (mu_lo, val - lo, np.isfinite(lo))):
        # a multiplier on an infinite bound is a complementarity error of size mu
        c = np.where(finite, np.abs(np.minimum(mu / s_d, np.where(finite, slack, 0.0) / s_p)), mu / s_d)
        comp = max(comp, np.max(c, initial=0.0))
    return {
        "stationarity": float(stat),
        "primal": float(primal),
        "complementarity": float(comp),
        "max": float(max(stat, primal, comp)),
    }


def kkt_residual(H, g, A, lower, upper, box_lower, box_upper, sol, *, scaled: bool = True) -> float:
    """Max of the residuals of :func:`kkt_residuals` (same arguments, same scaling)."""
    return kkt_residuals(H, g, A, lower, upper, box_lower, box_upper, sol, scaled=scaled)["max"]


# --------------------------------------------------------------------------------------
# batched equality-constrained solves on a given active set (exact, complex-safe)
# --------------------------------------------------------------------------------------
def kkt_on_active_set(D, g, G, lower, upper, box_lower, box_upper, act_row, act_box):
    """Solve the pointwise QPs of a batch of nodes on given active sets.

    Problem at each node b (sign convention (S) of the module docstring)::

        minimize 1/2 z^T diag(D) z - g_b^T z
        s.t. box_lower <= z <= box_upper,  lower_b <= G_b z <= upper_b,

    with the sides marked in ``act_row`` / ``act_box`` (-1 lower, +1 upper, 0 free)
    held as equalities and every other side ignored.  This is one linear solve of
    size nz + n_rows per node, written with numpy only, so it accepts complex data:
    its complex-step derivative is the exact sensitivity of u* and of the
    multipliers to the data, for the given active set (docs/ocp.md).

    Parameters
    ----------
    D : ndarray, shape (nz,)
        Positive diagonal Hessian.
    g : ndarray, shape (B, nz)
    G : ndarray, shape (B, nr, nz)
    lower, upper : ndarray, shape (B, nr)
    box_lower, box_upper : ndarray, shape (nz,)
    act_row : ndarray of int, shape (B, nr)
    act_box : ndarray of int, shape (B, nz)

    Returns
    -------
    z, z_rows, z_box : ndarrays, shapes (B, nz), (B, nr), (B, nz)
        Solution and ProxSuite-convention multipliers: D z - g + G^T z_rows + z_box = 0.
    """
    B, nr, nz = G.shape
    N = nz + nr
    fixed = act_box != 0
    free = ~fixed
    act = act_row != 0
    dtype = np.result_type(g, G, lower, upper)
    K = np.zeros((B, N, N), dtype=dtype)
    rhs = np.zeros((B, N), dtype=dtype)
    idx_z = np.arange(nz)
    idx_r = nz + np.arange(nr)
    # stationarity rows (free entries) or z_i = bound (fixed entries)
    K[:, idx_z, idx_z] = np.where(free, D, 1.0)
    K[:, :nz, nz:] = np.where(free[:, :, None] & act[:, None, :], np.swapaxes(G, 1, 2), 0.0)
    bound_box = np.where(act_box > 0, box_upper, np.where(act_box < 0, box_lower, 0.0))
    rhs[:, :nz] = np.where(free, g, bound_box)
    # active rows G_r z = bound, inactive rows nu_r = 0
    K[:, nz:, :nz] = np.where(act[:, :, None], G, 0.0)
    K[:, idx_r, idx_r] = np.where(act, 0.0, 1.0)
    rhs[:, nz:] = np.where(act_row > 0, upper, np.where(act_row < 0, lower, 0.0))
    sol = np.linalg.solve(K, rhs[..., None])[..., 0]
    z = sol[:, :nz]
    z_rows = sol[:, nz:]
    z_box = np.where(fixed, g - D * z - np.einsum("brz,br->bz", G, z_rows), 0.0)
    return z, z_rows, z_box


def active_set_violations(D, g, G, lower, upper, box_lower, box_upper, z, z_rows, z_box,
                          act_row, act_box, tol: float = 1e-9):
    """Which nodes' active-set solutions are the QP optimum (real data only).

    A solution of :func:`kkt_on_active_set` is optimal when every side it ignored
    is satisfied and every multiplier it produced has the sign of its side.  With
    s_d = :func:`dual_scale` and s_p = max(1, |z|, |G z|) per node, the tolerance is
    ``tol * s_p`` on the sides and ``tol * s_d`` on the multipliers.

    Returns
    -------
    bad_row, bad_box : ndarray of int, shapes (B, nr), (B, nz)
        The correction of a primal-dual active-set step: +1 / -1 where an ignored
        upper / lower side is violated (make it active), 2 where an active side's
        multiplier has the wrong sign (release it), 0 elsewhere.
    """
    Gz = np.einsum("brz,bz->br", G, z)
    s_d = dual_scale(D, g)[:, None]
    s_p = np.maximum(1.0, np.maximum(np.abs(z).max(axis=1), np.abs(Gz).max(axis=1, initial=0.0)))[:, None]
    out = []
    for val, lo, hi, mult, act in ((Gz, lower, upper, z_rows, act_row), (z, box_lower, box_upper, z_box, act_box)):
        lo = np.broadcast_to(lo, val.shape)
        hi = np.broadcast_to(hi, val.shape)
        with np.errstate(invalid="ignore"):
            up = (act == 0) & (val > hi + tol * s_p)
            down = (act == 0) & (val < lo - tol * s_p)
        # an equality row (lower = upper) is active on both sides: no sign to check
        wrong = (((act > 0) & (mult < -tol * s_d)) | ((act < 0) & (mult > tol * s_d))) & (lo != hi)
        out.append(np.where(up, 1, np.where(down, -1, np.where(wrong, 2, 0))).astype(np.int8))
    return out[0], out[1]


def solve_on_active_sets(D, g, G, lower, upper, box_lower, box_upper, act_row, act_box, steps: int = 6):
    """Batched QP solutions by primal-dual active-set steps from the given sets.

    Each step solves :func:`kkt_on_active_set` and, where the result is not optimal
    (:func:`active_set_violations`), makes the violated sides active and releases the
    sides whose multipliers have the wrong sign.  Strictly convex QPs (D > 0) have one
    solution, which a converged node returns whatever sets it started from.

    Returns
    -------
    z, z_rows, z_box : ndarray
    act_row, act_box : ndarray of int8
        The final sets.
    ok : ndarray of bool, shape (B,)
        Nodes whose solution was verified optimal within ``steps`` steps.
    """
    act_row = np.array(act_row, dtype=np.int8, copy=True)
    act_box = np.array(act_box, dtype=np.int8, copy=True)
    Bn = g.shape[0]
    out = [np.zeros(g.shape), np.zeros(lower.shape), np.zeros(g.shape)]
    ok = np.zeros(Bn, dtype=bool)
    todo = np.arange(Bn)
    for _ in range(steps):
        sl = todo
        with np.errstate(invalid="ignore", divide="ignore"):
            try:
                z, zr, zb = kkt_on_active_set(D, g[sl], G[sl], lower[sl], upper[sl], box_lower, box_upper,
                                              act_row[sl], act_box[sl])
            except np.linalg.LinAlgError:
                break
        bad_r, bad_b = active_set_violations(D, g[sl], G[sl], lower[sl], upper[sl], box_lower, box_upper,
                                             z, zr, zb, act_row[sl], act_box[sl])
        finite = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(zr), axis=1)
        good = finite & ~np.any(bad_r, axis=1) & ~np.any(bad_b, axis=1)
        for arr, val in zip(out, (z, zr, zb)):
            arr[sl[good]] = val[good]
        ok[sl[good]] = True
        for act, bad in ((act_row, bad_r), (act_box, bad_b)):
            act[sl] = np.where(bad == 2, 0, np.where(bad != 0, bad, act[sl])).astype(np.int8)
        todo = sl[~good & finite]
        if todo.size == 0:
            break
    return out[0], out[1], out[2], act_row, act_box, ok


def solve_qp_batch(qp, D, g, G, lower, upper, box_lower, box_upper, act=None, steps: int = 6):
    """Exact solutions of a batch of pointwise QPs (real data), sharing D and the box.

    Tries the given active sets (a cache from an earlier evaluation, or none), corrects
    them by primal-dual active-set steps (:func:`solve_on_active_sets`), and solves the
    nodes that still fail with ProxSuite (``qp``: a PointwiseQP, or a sequence of them
    tried in turn, e.g. moderate then strict tolerances), whose solution's active set
    is then refined the same way.  Without given sets, the equality rows start active.  Every returned solution satisfies the optimality conditions
    on its active set (:func:`active_set_violations`); so the result does not depend on
    the cache or on ProxSuite's warm start, only on the data.

    Returns
    -------
    z, z_rows, z_box : ndarray
    act_row, act_box : ndarray of int8
    failed : ndarray of bool
        Nodes where no verified solution was found (the QP is infeasible or ProxSuite
        failed); their other outputs are meaningless.
    """
    B, nr, nz = G.shape
    qps = list(qp) if isinstance(qp, (list, tuple)) else [qp]
    if act is None:
        act_row = np.where(lower == upper, 1, 0).astype(np.int8)
        act_box = np.zeros((B, nz), dtype=np.int8)
    else:
        act_row, act_box = act
    z, zr, zb, act_row, act_box, ok = solve_on_active_sets(D, g, G, lower, upper, box_lower, box_upper,
                                                           act_row, act_box, steps)
    failed = np.zeros(B, dtype=bool)
    finite = np.all(np.isfinite(g), axis=1) & np.all(np.isfinite(G), axis=(1, 2))
    # a Newton trial far out (g ~ 1e15, bounds ~ 1e20 measured, against 1e5 and 1e4 at
    # solutions) is no QP to solve: ProxSuite spends ~45 ms per outer iteration on
    # such data, minutes per node at its iteration limit
    bounds = np.concatenate([lower, upper], axis=1)
    finite &= (np.abs(g).max(axis=1) < QP_DATA_LIMIT) & (np.abs(np.where(np.isfinite(bounds), bounds, 0.0)).max(axis=1)
                                                        < QP_DATA_LIMIT)
    failed[~ok & ~finite] = True
    for k in np.flatnonzero(~ok & finite):
        failed[k] = True
        for solver in qps:
            try:
                res = solver.solve(g[k], G[k], lower[k], upper[k])
            except QPFailure:
                continue
            ar, ab = active_set_of(g[k], res.z_rows, res.z_box, lower[k], upper[k], box_lower, box_upper, D=D)
            ar = np.where(lower[k] == upper[k], 1, ar).astype(np.int8)
            one = _refine_degenerate(D, g[k], G[k], lower[k], upper[k], box_lower, box_upper, ar, ab,
                                     res.z_rows, res.z_box, steps)
            if one is not None:
                for arr, val in zip((z, zr, zb, act_row, act_box), one[:5]):
                    arr[k] = val[0]
                failed[k] = False
                break
    return z, zr, zb, act_row, act_box, failed


def _refine_degenerate(D, g, G, lower, upper, box_lower, box_upper, ar, ab, z_rows, z_box, steps):
    """The active-set refinement of one node from ProxSuite's active set; at a degenerate
    vertex (more active sides than the KKT system can hold: its matrix singular, e.g. a
    force at zero with its box side and both friction rows active) the side with the
    smallest multiplier is freed and the refinement tried again, until it verifies or no
    inequality side is left.  Returns solve_on_active_sets' outputs, or None."""
    ar, ab = ar.copy(), ab.copy()
    free_ok = lower != upper  # equality rows stay active
    while True:
        one = solve_on_active_sets(D, g[None], G[None], lower[None], upper[None], box_lower, box_upper,
                                   ar[None], ab[None], steps)
        if one[-1][0]:
            return one
        mult = np.concatenate([np.where((ar != 0) & free_ok, np.abs(z_rows), np.inf),
                               np.where(ab != 0, np.abs(z_box), np.inf)])
        if not np.isfinite(mult).any():
            return None
        i = int(np.argmin(mult))
        if i < ar.size:
            ar[i] = 0
        else:
            ab[i - ar.size] = 0


def _curved(D):
    """The entries of a diagonal QP Hessian with curvature, D_j >= 1e-3 max D: not the
    elastic slacks (1e-6, pmp.SLACK_QUADRATIC)."""
    D = np.asarray(D, dtype=float)
    return D >= 1e-3 * D.max(initial=0.0)


def dual_scale(D, g):
    """Scale of the multipliers in the sign tests, per node: max(1, |g_j|) over the
    entries with curvature (:func:`_curved`).

    The entries without curvature are the elastic slacks, whose linear cost (1e6, a
    constant of the problem, not data) would otherwise set a multiplier tolerance of
    1e-9 * 1e6 = 1e-3: then a side with a multiplier of 1e-3 verified active and also
    inactive (its value 0.013 N beyond the bound), the solution depended on the active
    set the refinement started from (the cache), and the node function jumped by that
    much where the cache changed, which no mesh refinement can resolve (docs/ocp.md).

    Parameters
    ----------
    D : ndarray, shape (nz,)
    g : ndarray, shape (nz,) or (B, nz)

    Returns
    -------
    float or ndarray, shape (B,)
    """
    return np.maximum(1.0, np.abs(np.asarray(g)[..., _curved(D)]).max(axis=-1, initial=0.0))


def active_set_of(g, z_rows, z_box, lower, upper, box_lower, box_upper, tol: float = 1e-9, D=None):
    """Active sides read off one node's (ProxSuite) solution.

    A side is taken active when its multiplier has the side's sign and exceeds
    ``tol`` times :func:`dual_scale` (``D`` None: max(1, |g|)); a side with a negligible
    multiplier is left free (a weakly active side does not move the solution, and either
    choice is a valid linearization at a kink).

    Returns
    -------
    act_row, act_box : ndarray of int8, shapes (nr,), (nz,)
    """
    s_d = float(dual_scale(np.ones(np.shape(g)) if D is None else D, g))
    out = []
    for mult, lo, hi in ((z_rows, lower, upper), (z_box, box_lower, box_upper)):
        a = np.where((mult > tol * s_d) & np.isfinite(hi), 1,
                     np.where((mult < -tol * s_d) & np.isfinite(lo), -1, 0))
        out.append(a.astype(np.int8))
    return out[0], out[1]
