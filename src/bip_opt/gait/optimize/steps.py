"""The step of the search and its stopping test: the model's minimizer over the box and the
linearized posture conditions (:func:`box_step`, :func:`qp_step`), the move back onto the
conditions (:func:`onto_conditions`) and the KKT criterion (:func:`stationarity`)."""

from __future__ import annotations

import numpy as np

from ...errors import BipOptError
from .settings import ACTIVE_MARGIN
from .values import on_bounds


def projected_gradient(z, g) -> np.ndarray:
    """dJ*/dz with the components that push a value held at a bound out of its range set to 0."""
    pg = np.array(g, dtype=float)
    pg[(z <= 0.0) & (pg > 0.0)] = 0.0
    pg[(z >= 1.0) & (pg < 0.0)] = 0.0
    return pg


def qp_step(H, g, lo, hi, C=None, d=None) -> tuple:
    """(s, mu): argmin g^T s + 1/2 s^T H s over lo <= s <= hi (entries may be infinite)
    and C s >= d, H positive definite, and the multipliers mu >= 0 of the rows C s >= d.
    ProxSuite's dense QP on the problem scaled by its largest entry (the solution does
    not depend on it); BipOptError when it does not report a solution."""
    import proxsuite

    n = len(g)
    C = np.zeros((0, n)) if C is None else np.asarray(C, dtype=float)
    d = np.zeros(0) if d is None else np.asarray(d, dtype=float)
    scale = max(float(np.abs(H).max()), float(np.abs(g).max()), 1e-300)
    qp = proxsuite.proxqp.dense.QP(n, 0, len(d), True)
    st = qp.settings
    st.eps_abs, st.eps_rel = 1e-13, 0.0
    st.eps_primal_inf = st.eps_dual_inf = 1e-14  # the default 1e-4 reports false infeasibility
    st.verbose = False
    qp.init(H / scale, g / scale, None, None, C if len(d) else None, d if len(d) else None,
            np.full(len(d), np.inf) if len(d) else None, np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
    qp.solve()
    res = qp.results
    if res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        # ProxSuite's multipliers of l <= C s are <= 0 in its sign convention
        return np.array(res.x, dtype=float), np.maximum(-np.array(res.z[:len(d)], dtype=float), 0.0) * scale
    # ProxSuite 0.8 reports some of these small feasible problems PRIMAL_INFEASIBLE (about 1 %
    # of random step problems with s = 0 feasible): solve them with SciPy's SLSQP instead
    return qp_step_slsqp(H, g, lo, hi, C, d, f"ProxSuite reports {res.info.status}")


def qp_step_slsqp(H, g, lo, hi, C, d, why: str) -> tuple:
    """:func:`qp_step` by SciPy's SLSQP from the feasible point nearest 0 in the box; its
    solution checked against the rows and the box (BipOptError otherwise, with ``why``)."""
    from scipy.optimize import minimize

    n = len(g)
    # in units of the box (s = w u) and of the objective's size: SLSQP is not scale-invariant
    w = np.where(np.isfinite(lo) & np.isfinite(hi), np.maximum(np.abs(lo), np.abs(hi)), 1.0)
    w = np.where(w > 0.0, w, 1.0)
    Hu, gu = H * np.outer(w, w), g * w
    f = max(float(np.abs(Hu).max()), float(np.abs(gu).max()), 1e-300)
    Hu, gu = Hu / f, gu / f
    Cu = C * w if len(d) else C
    x0 = np.clip(np.zeros(n), lo, hi) / w
    bounds = [(None if not np.isfinite(a) else a / wi, None if not np.isfinite(b) else b / wi)
              for a, b, wi in zip(lo, hi, w)]
    cons = [{"type": "ineq", "fun": lambda u: Cu @ u - d, "jac": lambda u: Cu}] if len(d) else []
    r = minimize(lambda u: gu @ u + 0.5 * u @ Hu @ u, x0, jac=lambda u: gu + Hu @ u, bounds=bounds,
                 constraints=cons, method="SLSQP", options={"ftol": 1e-14, "maxiter": 1000})
    s = np.clip(r.x * w, lo, hi)
    mu = np.zeros(len(d))
    free = (s > lo + 1e-10) & (s < hi - 1e-10)
    if len(d):  # the rows' multipliers from the stationarity of the free components
        act = np.flatnonzero(C @ s - d <= 1e-9)
        if act.size and free.any():
            from scipy.optimize import nnls

            mu[act] = nnls(C[np.ix_(act, np.flatnonzero(free))].T, (g + H @ s)[free])[0]
    # accepted on its KKT conditions (SLSQP's own flag also fails at round-off)
    res = g + H @ s - (C.T @ mu if len(d) else 0.0)
    tol = 1e-6 * max(float(np.abs(g).max()), 1.0)
    kkt = (np.all(np.abs(res[free]) <= tol) and np.all(res[s <= lo + 1e-10] >= -tol)
           and np.all(res[s >= hi - 1e-10] <= tol) and (not len(d) or np.all(C @ s >= d - 1e-9)))
    if not kkt:
        raise BipOptError(f"the step's subproblem: {why}; SLSQP: {r.message}")
    return s, mu


def linearized_rows(c, C, restore: bool = True) -> tuple:
    """(C, d) of the linearized posture conditions written C s >= d, or (None, None)
    where there are none: c + C s >= 0 (``restore``: a condition violated by the
    linearization error of an earlier step, within the reach reserve, is restored to
    first order), else c + C s >= min(c, 0) (a violated one does not get worse; s = 0
    always meets it)."""
    if C is None or len(c) == 0:
        return None, None
    c = np.asarray(c, dtype=float)
    return np.asarray(C, dtype=float), (-c if restore else np.minimum(c, 0.0) - c)


def stationarity(z, g, c=None, C=None) -> tuple:
    """(s, active, mu): the steepest feasible direction s = P_T(-g) of the scaled
    gradient g = dJ*/dz, projected on the cone T of directions that keep the values
    within [0, 1] (where they sit on a bound) and the active posture conditions met
    (C_i s >= 0 where c_i <= ACTIVE_MARGIN); the active conditions' indices and their
    multipliers mu (g = C_A^T mu + the bounds' multipliers - s).

    |s| is the distance of -g from the normal cone, so s = 0 is the first-order (KKT)
    condition; with no condition active, s = -projected_gradient(z, g)."""
    z, g = np.asarray(z, dtype=float), np.asarray(g, dtype=float)
    active = np.zeros(0, dtype=int) if c is None or C is None else np.flatnonzero(np.asarray(c) <= ACTIVE_MARGIN)
    if active.size == 0:
        return -projected_gradient(z, g), active, np.zeros(0)
    from scipy.optimize import nnls

    # T = {s : a^T s <= 0 for each row a of A}; P_T(x) = x - A^T mu with mu = argmin_{mu >= 0}
    # |A^T mu - x| (Moreau: the projection on the polar cone, a non-negative least-squares problem)
    n = len(g)
    eye = np.eye(n)
    A = np.vstack([-np.asarray(C, dtype=float)[active], -eye[z <= 0.0], eye[z >= 1.0]])
    x = -g
    mu = nnls(A.T, x, maxiter=50 * A.shape[0])[0]
    return x - A.T @ mu, active, mu[:active.size]


def onto_conditions(problem, z, max_iter: int = 20) -> np.ndarray:
    """The scaled values ``z`` moved back onto the posture conditions they violate
    (margins c < 0, the linearization error of a step along a curved condition):
    Gauss-Newton on the violated rows, the least change c + C dz = 0 each time, in the
    values not held at a bound (a value at a bound stays exactly there: moved off it by
    round-off, it would count as free in the stopping test and leave the step no room),
    kept in [0, 1].  The margins are algebraic and cheap, so every trial point meets
    them and the decrease test compares feasible points.  Returns ``z`` unchanged where
    a posture cannot be built (the evaluation then reports it)."""
    z = on_bounds(np.asarray(z, dtype=float).copy())
    for _ in range(max_iter):
        m = problem.margins(problem.from_z(z))  # their derivatives only where one is violated
        free = (z > 0.0) & (z < 1.0)  # a value clipped onto a bound stays there
        if m is None or min(m.values(), default=0.0) >= 0.0 or not free.any():
            return z
        try:
            names, c, C = problem.margin_jacobian(problem.from_z(z))
        except BipOptError:
            return z
        bad = np.flatnonzero(c < 0.0)
        dz = np.zeros_like(z)
        dz[free] = np.linalg.lstsq(C[np.ix_(bad, np.flatnonzero(free))], -c[bad] * (1.0 + 1e-9), rcond=None)[0]
        z = on_bounds(np.clip(z + dz, 0.0, 1.0))
    return z


def box_step(g, B, lo, hi, C=None, d=None) -> np.ndarray:
    """argmin g^T s + 1/2 s^T B s over lo <= s <= hi and C s >= d (B positive definite).

    Without the rows, or where the box's minimizer meets them, a bounded linear
    least-squares problem in the Cholesky factor, B = L L^T, |L^T s + L^-1 g|^2 / 2
    (scipy's lsq_linear, bounded-variable least squares); else the QP with the rows
    (:func:`qp_step`)."""
    from scipy.optimize import lsq_linear

    L = np.linalg.cholesky(B)
    rhs = -np.linalg.solve(L, g)
    res = lsq_linear(L.T, rhs, bounds=(lo, hi), method="bvls", tol=1e-12)
    step = np.clip(res.x, lo, hi)
    if C is None or len(d) == 0 or np.all(C @ step >= d - 1e-12):
        return step
    return np.clip(qp_step(B, g, lo, hi, C, d)[0], lo, hi)


def criterion(problem, point) -> float:
    """max |P_T(-dJ*/dz)| / J* at ``point`` (:func:`stationarity`)."""
    s = stationarity(problem.to_z(point.values), point.grad * problem.span, point.margins, point.margin_jac)[0]
    return float(np.abs(s).max() / abs(point.cost))
