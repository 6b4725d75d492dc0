"""The outer trust-region Newton search (:func:`optimize_transitions`): the presolve on
fixed meshes, then the error-controlled search, the result object."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ...errors import BipOptError
from .checks import check_spares, optimality_checks
from .problem import Evaluation, TransitionProblem
from .settings import ACTIVE_MARGIN, ARMIJO, FEASIBILITY_TOL, MIN_STEP, NOISE
from .steps import box_step, criterion, linearized_rows, onto_conditions, stationarity
from .values import bounds_arrays, current_values, free_parameters, on_bounds, scaled_values


@dataclass
class OptimizationResult:
    """Outcome of :func:`optimize_transitions` (SciPy's OptimizeResult in spirit).

    Attributes
    ----------
    success : bool
        The projected gradient met ``optimize.gtol`` at an optimum whose phases all
        passed the error control.
    status : int
        0 converged, 1 iteration limit, 2 no step could lower J*, 3 a phase failed at
        the configured values.
    message : str
    params : tuple of FreeParameter
    point, start : Evaluation
        The error-controlled solutions at the optimum and at the configured values
        (``point.results``: the PhaseOutcome of each phase); ``point`` is
        ``start`` when that failed.  ``values``, ``cost``, ``costs``, ``grad`` (dJ*/dpi
        from the costates, units of J* per unit of each value) and ``cfg`` are the
        point's, ``initial_values``, ``initial_cost``, ``initial_costs`` the start's.
    history : list of dict
    """

    success: bool
    status: int
    message: str
    params: tuple
    point: Evaluation
    start: Evaluation
    history: list
    evaluations: int
    phase_solves: int
    seconds: float
    gtol: float
    checks: dict = field(default_factory=dict)
    #: the presolve on the fixed meshes (:func:`presolve_and_search`), None when off
    presolve: dict | None = None
    label: str = ""
    #: phase solves of the idle workers (:attr:`TransitionProblem.spare`)
    spare_solves: dict = field(default_factory=dict)
    #: phase solves that went on from an earlier solve's plan (:attr:`TransitionProblem.resumed`)
    resumed_solves: int = 0

    cfg = property(lambda self: self.point.cfg, doc="The configuration with the optimized values.")
    values = property(lambda self: self.point.values)
    cost = property(lambda self: self.point.cost)
    costs = property(lambda self: self.point.costs)
    initial_values = property(lambda self: self.start.values)
    initial_cost = property(lambda self: self.start.cost)
    initial_costs = property(lambda self: self.start.costs)

    @property
    def grad(self) -> np.ndarray:
        return self.point.grad if self.point.grad is not None else np.full(len(self.params), np.nan)

    def active(self) -> np.ndarray:
        """Which values are held at a bound (the gradient pushes them out of their range)."""
        z = scaled_values(self.params, self.values)
        g = self.grad * bounds_arrays(self.params)[1]
        return ((z <= 0.0) & (g > 0)) | ((z >= 1.0) & (g < 0))

    def stationarity(self) -> tuple:
        """(-s / J*, active, mu) of :func:`stationarity` at the point: the scaled gradient
        projected on the feasible directions (what ``gtol`` bounds), the indices of the
        active posture conditions (``point.margin_names``) and their multipliers."""
        g = self.grad * bounds_arrays(self.params)[1]
        z = scaled_values(self.params, self.values)
        if not np.all(np.isfinite(g)):
            return np.full(len(g), np.nan), np.zeros(0, dtype=int), np.zeros(0)
        s, active, mu = stationarity(z, g, self.point.margins if len(self.point.margins) else None,
                                     self.point.margin_jac)
        return -s / abs(self.cost), active, mu

    def scaled_projected_gradient(self) -> np.ndarray:
        """dJ*/dz / J* projected on the feasible directions (what ``gtol`` bounds)."""
        return self.stationarity()[0]

    def summary(self) -> dict:
        """The JSON block of summary.json."""
        act = self.active()
        pg, held, mu = self.stationarity()
        mult = dict(zip(held.tolist(), mu.tolist()))
        return {
            "success": bool(self.success), "status": int(self.status), "message": self.message,
            "method": "trust-region Newton over the scaled values z = (value - low) / (high - low); "
                      "gradient and Hessian from the costates and their sensitivities (docs/ocp.md)",
            "gtol": self.gtol,
            "total_cost": self.cost, "initial_total_cost": self.initial_cost,
            "phase_costs": self.costs, "initial_phase_costs": self.initial_costs,
            "max_scaled_projected_gradient": float(np.abs(pg).max()),
            "gradient_norm": float(np.linalg.norm(self.grad)),
            "parameters": [
                {"name": p.name, "value": float(v), "initial": float(v0), "low": p.lo, "high": p.hi,
                 "active_bound": ("low" if v <= p.lo else "high") if a else None,
                 "dJ_dvalue": float(g), "scaled_projected_gradient": float(s)}
                for p, v, v0, a, g, s in zip(self.params, self.values, self.initial_values, act, self.grad, pg)],
            "posture_conditions": [
                {"name": name, "margin": float(m), "active": i in mult, "multiplier": mult.get(i)}
                for i, (name, m) in enumerate(zip(self.point.margin_names, self.point.margins))],
            "active_margin": ACTIVE_MARGIN,
            "iterations": _iterations(self.history, "error_control"),
            "presolve": self.presolve,
            "evaluations": self.evaluations, "phase_solves": self.phase_solves,
            "spare_phase_solves": self.spare_solves,
            "phase_solves_from_kept_plans": self.resumed_solves,
            "seconds": self.seconds, "history": self.history, "checks": self.checks,
        }


def minimize(problem: TransitionProblem, cur: Evaluation, opt, say, history: list, error_control: bool = True):
    """Trust-region Newton in z from the evaluated point ``cur`` (docs/ocp.md, "The outer
    method").  The model is J* + g^T s + 1/2 s^T B s with g and the Hessian from the
    costates (:meth:`TransitionProblem.hessian`), its negative eigenvalues taken by their
    magnitude (B positive definite: a direction of negative curvature is then followed
    as one of small positive curvature, within the region).  The step minimizes the
    model over the box |s|_inf <= delta within the bounds (:func:`box_step`).  A trial
    point is accepted when J* decreases by ARMIJO times the model's decrease, less the
    error control's noise allowance; delta is halved when it does not, quartered when a
    phase fails there, doubled (up to ``opt.max_step``) after a step that the region
    limited and the model predicted well (ratio > 3/4).  Status 2 when no step longer
    than MIN_STEP is accepted.  ``error_control`` False: every evaluation on the fixed
    meshes (the presolve, :func:`presolve_and_search`), and status 4 where the model's next step,
    inside the region (not cut by delta), predicts a decrease within the decrease test's
    noise allowance (the test could not tell it from none; the error-controlled search
    takes over).  Returns (point, status, message)."""
    level = "error_control" if error_control else "fixed_mesh"
    tag = "optimize" if error_control else "presolve"
    z = problem.to_z(cur.values)
    z_start = z.copy()
    g, B = _scaled_derivatives(problem, cur)
    delta = opt.max_step
    noise = NOISE * abs(cur.cost)
    it = 0
    while True:
        s_kkt, active, mu = stationarity(z, g, cur.margins, cur.margin_jac)
        crit = float(np.abs(s_kkt).max() / abs(cur.cost))
        held = {cur.margin_names[i]: float(m) for i, m in zip(active, mu)}
        history.append({"level": level, "iteration": it, "cost": cur.cost, "max_scaled_projected_gradient": crit,
                        "step_bound": delta, "evaluations": problem.evaluations,
                        "arclength_phases": list(cur.arclength_phases),
                        "active_posture_conditions": {cur.margin_names[i]: {"margin": float(cur.margins[i]),
                                                                            "multiplier": float(m)}
                                                      for i, m in zip(active, mu)}})
        moved = np.argsort(-np.abs(z - z_start))[:3]
        say(f"{tag}: iteration {it}: J* = {cur.cost:.3f}, max |dJ*/dz| / J* = {crit:.2e} (gtol {opt.gtol:g}), "
            f"step bound {delta:.3g}, {problem.evaluations} evaluations; moved most: "
            + ", ".join(f"{problem.params[i].name} {cur.values[i]:.4g}" for i in moved if z[i] != z_start[i])
            + (f"; posture conditions held: {', '.join(held)}" if held else "")
            + (f"; arclength in kappa in {', '.join(cur.arclength_phases)}" if cur.arclength_phases else ""))
        feasible = not len(cur.margins) or float(np.min(cur.margins)) >= -FEASIBILITY_TOL
        if crit <= opt.gtol and feasible:
            return cur, 0, ("converged: the projected gradient is below gtol"
                            + (f", {len(held)} posture condition(s) active" if held else ""))
        if it >= opt.max_iterations:
            return cur, 1, f"iteration limit ({opt.max_iterations}) reached"
        C, d = linearized_rows(cur.margins, cur.margin_jac)
        trial = None
        while delta >= MIN_STEP:
            lo, hi = np.maximum(-delta, -z), np.minimum(delta, 1.0 - z)
            try:
                try:
                    step = box_step(g, B, lo, hi, C, d)
                except BipOptError:  # the restoration does not fit in the region: do not get worse
                    step = box_step(g, B, lo, hi, *linearized_rows(cur.margins, cur.margin_jac, restore=False))
            except BipOptError as exc:
                say(f"{tag}:   no step of {delta:.3g} ({exc})")
                delta *= 0.25
                continue
            if np.abs(step).max() < 1e-3 * MIN_STEP:
                return cur, 2, (f"the step's subproblem gives no step (max |dJ*/dz| / J* = {crit:.2e}, "
                                f"gtol {opt.gtol:g})")
            # the model's decrease at the QP step; the move back onto curved conditions is a
            # second-order correction whose cost the Lagrangian's curvature in B already models
            predicted = -float(g @ step + 0.5 * step @ B @ step)
            if not error_control and predicted <= noise and np.abs(step).max() < 0.99 * delta:
                # the model's own step (the trust region does not cut it) gains nothing the test resolves
                return cur, 4, (f"the next step would lower J* by {predicted:.3g}, within the decrease test's "
                                f"allowance {noise:.3g} (max |dJ*/dz| / J* = {crit:.2e}, gtol {opt.gtol:g})")
            z_new = on_bounds(np.clip(z + step, 0.0, 1.0))
            if len(cur.margins):
                z_new = onto_conditions(problem, z_new)
            v_new = problem.from_z(z_new)
            # at the error-controlled level, the idle workers start the checks of v_new
            trial = problem.evaluate(v_new, error_control=error_control, hessian=True,
                                     spare=check_spares(problem, opt, v_new) if error_control else None)
            if trial.success and cur.cost - trial.cost >= ARMIJO * predicted - noise:
                break
            why = trial.message if not trial.success else f"J* = {trial.cost:.3f}, not lower enough"
            if trial.arclength_phases:
                why = f"arclength in {', '.join(trial.arclength_phases)}; " + why
            say(f"{tag}:   step of {np.abs(step).max():.3g} rejected ({why[:200]})")
            delta = min(delta, np.abs(step).max()) * (0.25 if not trial.success else 0.5)
            trial = None
        if trial is None:
            return cur, 2, (f"no step longer than {MIN_STEP:g} of the ranges lowers J* "
                            f"(max |dJ*/dz| / J* = {crit:.2e}, gtol {opt.gtol:g})")
        ratio = (cur.cost - trial.cost) / predicted if predicted > 0 else 0.0
        if ratio > 0.75 and np.abs(step).max() >= 0.99 * delta:
            delta = min(2.0 * delta, opt.max_step)
        elif ratio < 0.25:
            delta = 0.5 * np.abs(step).max()
        z, cur = z_new, trial
        g, B = _scaled_derivatives(problem, cur)
        it += 1


def _scaled_derivatives(problem, point):
    """dJ*/dz and the positive definite model Hessian in z: the Hessian of the Lagrangian
    J* - mu^T c of the active posture conditions (their multipliers from
    :func:`stationarity`, their curvature from ``problem.margin_hessians``: a condition
    that bends, as a leg's reach does, shapes the steps along it), its eigenvalues
    taken by their magnitude, floored at 1e-8 of the largest."""
    g = point.grad * problem.span
    Hz = point.hess * np.outer(problem.span, problem.span)
    if len(point.margins):
        _, active, mu = stationarity(problem.to_z(point.values), g, point.margins, point.margin_jac)
        held = [(point.margin_names[i], m) for i, m in zip(active, mu) if m > 0.0]
        if held:
            curvature = problem.margin_hessians(point.values, [name for name, _ in held])
            Hz = Hz - sum(m * Hc for (_, m), Hc in zip(held, curvature))
    lam, V = np.linalg.eigh(0.5 * (Hz + Hz.T))
    big = max(float(np.abs(lam).max()), 1e-300)
    return g, (V * np.maximum(np.abs(lam), 1e-8 * big)) @ V.T


def optimize_transitions(bip, cfg, sections, build_specs, progress=None, workers: int = 1) -> OptimizationResult:
    """Minimize the total J* of the phases ``build_specs(bip, cfg)`` over the free values of
    the transition tables ``sections`` (module docstring): the presolve on the fixed
    meshes, then the search with every evaluation error-controlled (:func:`presolve_and_search`);
    the checks of :func:`optimality_checks` follow at the optimum."""
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    params = free_parameters(cfg, sections)
    v0 = current_values(cfg, params)
    opt = cfg.optimize
    cfg = replace(cfg, solver=replace(cfg.solver, closure=opt.closure))
    problem = TransitionProblem(bip, cfg, params, build_specs, workers)
    say(f"optimize: {len(params)} free transition values ({', '.join(p.name for p in params)})")
    history = []
    start, point, status, message, presolve = presolve_and_search(problem, v0, opt, say, history)
    if status == 3:
        return OptimizationResult(False, 3, message, params, start, start, history, problem.evaluations,
                                  problem.phase_solves, time.perf_counter() - t_start, opt.gtol, presolve=presolve,
                                  spare_solves=dict(problem.spare), resumed_solves=problem.resumed)
    checks = optimality_checks(problem, point, opt, say)
    return OptimizationResult(status == 0, status, message, params, point, start, history, problem.evaluations,
                              problem.phase_solves, time.perf_counter() - t_start, opt.gtol, checks,
                              presolve=presolve, spare_solves=dict(problem.spare), resumed_solves=problem.resumed)


def presolve_and_search(problem, v0, opt, say, history: list) -> tuple:
    """(start, point, status, message, presolve) of the search from the configured values
    ``v0`` (docs/ocp.md, "The presolve").

    With ``opt.presolve == "fixed_mesh"``, :func:`minimize` first runs with every
    evaluation on the fixed meshes of ``solver.nodes`` per piece (no refinement: the
    discrete J*, smooth in the values), from ``v0`` to its own optimum, or to where its
    next step's predicted decrease is within the decrease test's allowance (status 4);
    then the error-controlled search starts there.  Only the error-controlled level decides
    ``status``: converged means the projected gradient of the continuous problem's J*
    (every phase refined to its tolerance) is below gtol.  ``start`` is the
    error-controlled solution at ``v0`` (solved in the same batch as the presolve's
    optimum); where the presolve fails, or its optimum cannot be solved with the error
    control, the search starts from ``start`` instead, as without the presolve (the
    reason in ``presolve["message"]``; its ``seconds`` include that batch).  Where ``v0``
    cannot be solved with the error control but the presolve's optimum can, the search starts
    there (``start`` then failed: no initial J* with the error control).  Status 3 when
    neither can be solved."""
    presolve = None
    coarse = None
    if opt.presolve == "fixed_mesh":
        t0 = time.perf_counter()
        n0 = problem.evaluations
        say(f"presolve: on the fixed meshes of {problem.nodes} nodes per piece (docs/ocp.md)")
        first = problem.evaluate(v0, error_control=False, fail_fast=False, hessian=True)
        if first.success:
            coarse, c_status, c_message = minimize(problem, first, opt, say, history, error_control=False)
            say(f"presolve: {c_message}")
            presolve = {"status": c_status, "message": c_message, "initial_total_cost": first.cost,
                        "total_cost": coarse.cost, "max_scaled_projected_gradient": criterion(problem, coarse)}
        else:
            presolve = {"status": 3, "message": f"at the configured transition values: {first.message}"}
        presolve.update(mesh_nodes_per_piece=problem.nodes, evaluations=problem.evaluations - n0,
                        iterations=_iterations(history, "fixed_mesh"))
    if coarse is None:
        start = problem.evaluate(v0, fail_fast=False, hessian=True, spare=check_spares(problem, opt, v0))
        begin = start
    else:
        begin, start = problem.evaluate_many([coarse.values, v0], fail_fast=False, hessian=True,
                                             spare=check_spares(problem, opt, coarse.values))
        if not begin.success:
            presolve["message"] += (f"; its optimum with the error control: {begin.message[:200]} "
                                    "(the search starts at the configured values)")
            begin = start
    if presolve is not None:
        presolve["seconds"] = time.perf_counter() - t0
    if not start.success and begin is not start:  # the presolve's optimum solves: the search goes on from it
        presolve["message"] += (f"; the configured values with the error control: {start.message[:200]} "
                                "(the search starts at the presolve's optimum; no initial J* with the error control)")
    elif not start.success:
        return start, start, 3, f"at the configured transition values: {start.message}", presolve
    point, status, message = minimize(problem, begin, opt, say, history)
    return start, point, status, message, presolve


def _iterations(history: list, level: str) -> int:
    """The last iteration number of the search ``level`` in ``history`` (0 if none)."""
    return max((h["iteration"] for h in history if h["level"] == level), default=0)
