"""Optimized transition states: the end states of the phases become outputs of the
optimization (Sections 7.4 and 8 of the paper; docs/ocp.md, "Optimized transitions").

The speed, the step length and the double-support fraction stay fixed; the values of
the transition tables (hip position and velocity, trunk angle and rate, rear-foot lift
and rate at toe-off, front-foot angle at heel-touch, standing postures) that have a
range ``[low, high]`` with low < high in the ``<table>_bounds`` tables are free.
Each phase stays the two-point problem it is in the fixed-transition solves (end states
built by :mod:`bip_opt.gait.transitions`, the swap map of eqs (21)-(22) closing the
cycle), so impactless heel-touch, closure and the static checks hold as they do there.

The total criterion J*(pi) = sum of the phases' optimal augmented criteria is minimized
over the free values pi by an outer trust-region Newton method with bounds.  Its
gradient comes from the costates (dJ*/dx1 = w(t1), dJ*/dx0 = -w(t0): the value function's sensitivity to the end states, docs/ocp.md):

    dJ*/dpi = sum over phases of  w(t1)^T dx1/dpi - w(t0)^T dx0/dpi,

where x0(pi), x1(pi) are the phase's end states (q, p) and their derivatives are central
differences of the posture equations (algebraic, solved to 1e-13; no BVP is
differentiated numerically).  Each trial point is solved from the direct stage with
the error control (:func:`bip_opt.gait.sequence.solve_phases`): Newton from the last
accepted solution fails at the penalties' switches (docs/ocp.md, "What was tried and
why the evaluations start from scratch").  Its Hessian comes from the costates'
sensitivities to the end states (:meth:`TransitionProblem.hessian`): the Newton
Jacobian of each converged phase, factorized once more.

The posture conditions (legs' reach, holding torques, static balance:
:func:`bip_opt.gait.transitions.posture_margins`) are constraints c(pi) >= 0 of the
search: linearized in each step, trial points moved back onto them
(:func:`onto_conditions`), their curvature in the model's Lagrangian, and the stopping
test the first-order (KKT) one, the gradient projected on the feasible cone
(:func:`stationarity`; docs/ocp.md, "Posture conditions in the steps").
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import BipOptError, ConfigError
from .config import TABLES, BOUND_TABLES
from .config import with_values as config_with_values
from .phase import phase_dynamics
from .report import PhaseOutcome
from .sequence import solve_jobs
from .transitions import posture_margins

#: the free values of each transition table: the keys of its ``<table>_bounds`` table
FREE_KEYS = {table: tuple(f.name for f in dataclasses.fields(TABLES[bounds])) for bounds, table in BOUND_TABLES.items()}
#: relative step of the central differences of the end states (fraction of each range)
STATE_FD_STEP = 1e-6
#: Armijo's sufficient-decrease factor
ARMIJO = 1e-4
#: allowance (relative to J*) in the decrease test: two error-controlled solves end on
#: different refined meshes; a choice, below the 3.5e-4 spread of J over initial meshes
#: of the mesh study (docs/results.md)
NOISE = 1e-5
#: smallest step bound (fraction of the ranges) before the search stops
MIN_STEP = 1e-4
#: relative step (fraction of each range) of the central differences of the end states'
#: Jacobians that give the posture maps' curvature in the Hessian
CURVATURE_FD_STEP = 1e-4
#: scaled posture margin (:func:`bip_opt.gait.transitions.posture_margins`) at or below
#: which a posture condition is taken as active in the stopping test: the steps end on a
#: condition they follow to round-off (after :func:`onto_conditions`), and a condition
#: held this close can lower J* by at most its multiplier times 1e-6 (0.8 micrometre of a
#: leg's reach, 2.5e-4 N m of a 250 N m bound, 1e-3 N of a sole's force)
ACTIVE_MARGIN = 1e-6
#: the most negative posture margin at a point the search may call converged (a point
#: within the reach reserve, left by a step's linearization error, is restored first)
FEASIBILITY_TOL = 1e-9


@dataclass(frozen=True)
class FreeParameter:
    """One free transition value: ``section.key`` within [lo, hi] (units of the key)."""

    section: str
    key: str
    lo: float
    hi: float

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"

    @property
    def span(self) -> float:
        return self.hi - self.lo


def free_parameters(cfg, sections) -> tuple:
    """The free values of the transition tables ``sections`` (a range with low < high)."""
    out = []
    for section in sections:
        bounds = cfg.table(f"{section}_bounds")
        for key in FREE_KEYS[section]:
            lo, hi = getattr(bounds, key)
            if hi > lo:
                out.append(FreeParameter(section, key, float(lo), float(hi)))
    if not out:
        raise ConfigError(f"{sections[0]}_bounds", None, "no free transition value: every range has low = high")
    return tuple(out)


def current_values(cfg, params) -> np.ndarray:
    """The configured values of ``params``, each checked within its range (ConfigError)."""
    vals = np.array([getattr(cfg.table(p.section), p.key) for p in params], dtype=float)
    for p, v in zip(params, vals):
        if not p.lo <= v <= p.hi:
            raise ConfigError(p.name, float(v), f"outside its range {p.section}_bounds.{p.key} = "
                              f"[{p.lo:g}, {p.hi:g}], where --optimize-transitions starts from it")
    return vals


def bounds_arrays(params) -> tuple:
    """(low, high - low) of ``params`` as arrays."""
    return np.array([p.lo for p in params]), np.array([p.span for p in params])


def scaled_values(params, values) -> np.ndarray:
    """z = (value - low) / (high - low), within 1e-12 of a bound taken on it."""
    lo, span = bounds_arrays(params)
    return on_bounds((np.asarray(values, dtype=float) - lo) / span)


def on_bounds(z) -> np.ndarray:
    """``z`` with the entries within 1e-12 of 0 or 1 set to the bound (round-off of a step
    that ends on a bound must not free the value)."""
    z = np.asarray(z, dtype=float)
    return np.where(np.isclose(z, 0.0, atol=1e-12), 0.0, np.where(np.isclose(z, 1.0, atol=1e-12), 1.0, z))


def with_values(cfg, params, values):
    """The configuration with the free values set (:func:`bip_opt.gait.config.with_values`)."""
    return config_with_values(cfg, {p.name: float(v) for p, v in zip(params, values)})


@dataclass
class Evaluation:
    """J* and its gradient at one point of the free values."""

    values: np.ndarray
    success: bool
    message: str
    cost: float = np.nan
    costs: list = field(default_factory=list)
    grad: np.ndarray | None = None
    #: (summary entry, phase arrays) of each phase (bip_opt.gait.report.analyse)
    results: list = field(default_factory=list)
    cfg: object = None
    specs: list = field(default_factory=list)
    #: d^2 J* / dpi^2 (n, n), :meth:`TransitionProblem.hessian` (None: not computed)
    hess: np.ndarray | None = None
    #: each phase's d^2 J* / d(x0, x1)^2 (bip_opt.gait.phase.end_state_hessian), or None
    end_state_hessians: list = field(default_factory=list)
    #: the posture conditions' names, scaled margins (m,) and d margin / dz (m, n)
    #: (:meth:`TransitionProblem.margin_jacobian`); empty where not computed
    margin_names: tuple = ()
    margins: np.ndarray = field(default_factory=lambda: np.zeros(0))
    margin_jac: np.ndarray | None = None

    @property
    def arclength_phases(self) -> list:
        """The phases whose homotopy went around a turning point in kappa (an "arclength"
        stage, bip_opt.gait.phase), solved or not."""
        return [spec.name for spec, r in zip(self.specs, self.results)
                if any(st["label"] == "arclength" for st in r.entry["stages"])]


def _solve_options(error_control: bool, fail_fast: bool, hessian: bool) -> dict:
    """The keywords of :func:`bip_opt.gait.phase.solve_phase` of an evaluation's phase
    solves; part of the key under which :meth:`TransitionProblem.evaluate_many` keeps a
    spare solve, so built here only (every solve keeps its plan; ``resume`` is added
    per job, outside the key: it does not change the solve)."""
    return {"error_control": bool(error_control), "fail_fast": bool(fail_fast), "end_state_hessian": bool(hessian),
            "keep_plan": True}


class TransitionProblem:
    """J*(pi), the sum of the optimal criteria of the phases ``build_specs(cfg(pi))``.

    Parameters
    ----------
    bip : BipModel
    cfg : GaitConfig
        Everything but the free values.
    params : tuple of FreeParameter
    build_specs : callable(bip, cfg) -> list of PhaseSpec
        Raises ConfigError where the transition values give no feasible posture
        (unreachable, static balance, holding torques): such a point is infeasible.
    """

    def __init__(self, bip, cfg, params, build_specs, workers: int = 1):
        self.bip, self.cfg, self.params, self.build_specs = bip, cfg, tuple(params), build_specs
        self.workers = workers
        self.closure_treatment = None
        #: nodes per piece of the fixed meshes (evaluations without error control)
        self.nodes = cfg.solver.nodes
        self.lo, self.span = bounds_arrays(self.params)
        #: the transition tables whose postures the free values move
        self.sections = tuple(dict.fromkeys(p.section for p in self.params))
        self._dyn = {kind: phase_dynamics(bip, kind) for kind in ("ssp", "dsp")}
        self.evaluations = 0
        self.phase_solves = 0
        #: phase solves of spare jobs (:class:`bip_opt.jobs.SpareJobs`):
        #: ``offered``, ``finished`` before their batch ended, ``used`` by a later batch
        self.spare = {"offered": 0, "finished": 0, "used": 0}
        self._spare_results = {}  # job key (values, phase, options) -> solved phase
        #: phase solves that went on from the kept plan of an earlier solve at the same
        #: values (:func:`bip_opt.gait.phase.solve_phase`'s ``resume``)
        self.resumed = 0
        self._plans = {}  # (values, phase) -> the PlanState of a converged plan there

    # -- end states ------------------------------------------------------------------
    def end_states(self, specs) -> list:
        """(x0, x1) of each phase in its own coordinates (q, p)."""
        return [(s.start.phase_x(self._dyn[s.kind]), s.end.phase_x(self._dyn[s.kind])) for s in specs]

    def state_jacobians(self, values) -> list:
        """(dx0/dpi, dx1/dpi), each (nx, n_free), of every phase: central differences of the
        posture equations, one-sided where one side is not a feasible posture."""
        def states_at(v):
            try:
                return self.end_states(self.build_specs(self.bip, with_values(self.cfg, self.params, v)))
            except ConfigError:
                return None

        mid = None
        cols = []
        for i, p in enumerate(self.params):
            h = STATE_FD_STEP * p.span
            step = h * np.eye(len(self.params))[i]
            a, b = states_at(values + step), states_at(values - step)
            if a is None and b is None:
                raise BipOptError(f"{p.name}: no feasible posture within {h:.1e} of {values[i]:g}")
            div = 2 * h
            if a is None or b is None:
                mid = mid or states_at(values)
                a, b, div = (a or mid), (b or mid), h
            cols.append([((x0a - x0b) / div, (x1a - x1b) / div) for (x0a, x1a), (x0b, x1b) in zip(a, b)])
        n_ph = len(cols[0])
        return [(np.stack([c[k][0] for c in cols], axis=1), np.stack([c[k][1] for c in cols], axis=1))
                for k in range(n_ph)]

    # -- posture conditions ------------------------------------------------------------
    def margins(self, values):
        """{name: scaled margin} of the posture conditions of the free tables at ``values``
        (:func:`bip_opt.gait.transitions.posture_margins`), None where a posture or the
        configuration cannot be built there."""
        try:
            cfg = with_values(self.cfg, self.params, values)
            out = {}
            for section in self.sections:
                out.update(posture_margins(self.bip, cfg, section))
            return out
        except (ConfigError, BipOptError):
            return None

    def margin_jacobian(self, values) -> tuple:
        """(names, c, dc/dz): the posture margins c (m,) at ``values`` and their derivatives
        (m, n) with respect to the scaled values z: central differences of step
        STATE_FD_STEP in z (the postures are algebraic, solved to 1e-13), one-sided
        where one side has no posture or lacks a condition."""
        values = np.asarray(values, dtype=float)
        mid = self.margins(values)
        if mid is None:
            raise BipOptError("the posture conditions cannot be evaluated at an accepted point")
        names = tuple(mid)
        c = np.array([mid[k] for k in names])

        def at(v):  # the same conditions, or None
            m = self.margins(v)
            return None if m is None or set(m) != set(names) else np.array([m[k] for k in names])

        C = np.zeros((len(names), len(self.params)))
        h = STATE_FD_STEP
        for i, p in enumerate(self.params):
            step = h * p.span * np.eye(len(self.params))[i]
            C[:, i] = _difference(at(values + step), at(values - step), lambda: c, h,
                                  f"{p.name}: the posture conditions change within {h * p.span:.1e} of "
                                  f"{values[i]:g}")
        return names, c, C

    def margin_hessians(self, values, names) -> list:
        """d^2 c / dz^2 (n, n) of each posture condition of ``names``: central differences
        of :meth:`margin_jacobian` (step CURVATURE_FD_STEP in z), symmetrized."""
        values = np.asarray(values, dtype=float)
        n = len(self.params)
        H = np.zeros((len(names), n, n))
        h = CURVATURE_FD_STEP
        for k, p in enumerate(self.params):
            rows = []
            for sign in (1.0, -1.0):
                have, _, C = self.margin_jacobian(values + sign * h * p.span * np.eye(n)[k])
                rows.append(C[[have.index(name) for name in names]])
            H[:, :, k] = (rows[0] - rows[1]) / (2 * h)
        return [0.5 * (Hi + Hi.T) for Hi in H]

    # -- J* and its gradient ---------------------------------------------------------
    def evaluate(self, values, error_control: bool = True, fail_fast: bool = True,
                 hessian: bool = False, spare=None) -> Evaluation:
        """Solve every phase at ``values`` (:func:`bip_opt.gait.sequence.solve_jobs`, from
        the direct stage or from the plan an earlier solve at ``values`` kept,
        ``self.workers`` processes), then J* and its gradient from the costates.
        Infeasible transition values, a phase that does not converge, or a double support
        whose closure treatment differs from the starting point's (the exact closure's
        fallback to the penalty is another problem) fail the evaluation.
        ``error_control`` False: the discrete problem on the fixed meshes of
        ``solver.nodes`` per piece (the presolve and the central differences).
        ``spare``: as in :meth:`evaluate_many`."""
        return self.evaluate_many([values], error_control, fail_fast, hessian, spare)[0]

    def evaluate_many(self, points, error_control=True, fail_fast: bool = True,
                      hessian: bool = False, spare=None) -> list:
        """:meth:`evaluate` at each of ``points`` (a sequence of value arrays), all their
        phases solved in one batch of ``self.workers`` processes (independent problems:
        the same results as one at a time).  ``error_control``: one bool, or one per
        point.

        ``spare``: a callable giving points ``(values, error_control)`` that a later call
        may ask for with ``fail_fast`` True and ``hessian`` False.  Their phases are solved
        by the workers this batch leaves idle (:class:`bip_opt.jobs.SpareJobs`).
        A later call takes a phase solved that way instead of solving it again, if the
        values, the phase and the options are the same.  A solve is a function of those
        alone, so it is the solve the later call would make (docs/ocp.md, "Spare work").
        """
        from ..jobs import SpareJobs

        points = [np.asarray(v, dtype=float) for v in points]
        ec = [error_control] * len(points) if isinstance(error_control, bool) else list(error_control)
        out, prepared, keyed = [None] * len(points), [], []
        for k, (values, ec_k) in enumerate(zip(points, ec)):
            self.evaluations += 1
            try:
                cfg, specs, jobs = self._jobs(values, _solve_options(ec_k, fail_fast, hessian))
            except ConfigError as exc:
                out[k] = Evaluation(values, False, f"infeasible transition: {exc}")
                continue
            prepared.append((k, cfg, specs, len(keyed)))
            keyed.extend(jobs)
        self.phase_solves += len(keyed)
        hits = {i: self._spare_results.pop(key) for i, (key, _) in enumerate(keyed) if key in self._spare_results}
        self.spare["used"] += len(hits)
        todo = [i for i in range(len(keyed)) if i not in hits]
        sides, offered = {}, []

        def meanwhile():  # the posture side, on a core the solves leave idle
            sides.update({k: self.posture_derivatives(points[k], hessian) for k, *_ in prepared})

        def make():  # with the options of a later call's defaults (fail_fast, no Hessian)
            for values, ec_k in spare():
                try:
                    offered.extend(job for job in self._jobs(values, _solve_options(ec_k, True, False))[2]
                                   if job[0] not in self._spare_results)
                except ConfigError:
                    continue
            self.spare["offered"] += len(offered)
            return [job for _, job in offered]

        def done(i, result):
            self.spare["finished"] += 1
            self._keep_plan(offered[i][0], result)
            self._spare_results[offered[i][0]] = result

        solved = solve_jobs(self.bip, [keyed[i][1] for i in todo], None, self.workers, meanwhile=meanwhile,
                            spare=SpareJobs(make, done) if spare is not None else None)
        results = [hits.get(i) for i in range(len(keyed))]
        for i, r in zip(todo, solved):
            self._keep_plan(keyed[i][0], r)
            results[i] = r
        self.resumed += sum(bool(r.entry.get("plan_resumed")) for r in results)  # a spare's too
        for k, cfg, specs, first in prepared:
            out[k] = self._assemble(points[k], cfg, specs, results[first:first + len(specs)], sides[k])
        return out

    def _jobs(self, values, options: dict) -> tuple:
        """(cfg, specs, [(key, (solve_cfg, spec, options)) per phase]) at ``values``; the
        key, (values, phase, options), names the solve.  A phase whose plan an earlier
        solve at the same values kept goes on from it (``resume`` in its options; the
        phase checks that the plan serves it).  Raises ConfigError where the values give
        no feasible posture."""
        cfg = with_values(self.cfg, self.params, values)
        specs = self.build_specs(self.bip, cfg)
        solve_cfg = cfg if options["error_control"] else replace(cfg, solver=replace(cfg.solver, nodes=self.nodes))
        v = np.asarray(values, dtype=float).tobytes()
        tag = (v, tuple(sorted(options.items())))
        jobs = []
        for spec in specs:
            plan = self._plans.get((v, spec.name))
            jobs.append(((tag, spec.name), (solve_cfg, spec, options if plan is None else dict(options, resume=plan))))
        return cfg, specs, jobs

    def _keep_plan(self, key, result):
        """Keep the plan of the solved phase ``result`` (a PhaseOutcome; its ``plan`` is
        taken out, kept here only) under its values and phase, ``key`` its job's."""
        plan, result.plan = result.plan, None
        (v, _), name = key
        if plan is not None:
            self._plans.setdefault((v, name), plan)

    def posture_derivatives(self, values, hessian: bool) -> dict:
        """The part of an evaluation at ``values`` that needs no phase solved (algebraic
        postures only): ``jac``, the end states' Jacobians (:meth:`state_jacobians`);
        ``margins``, (names, c, dc/dz) of :meth:`margin_jacobian`; with ``hessian``,
        ``shifted``, the end states' Jacobians at values +- CURVATURE_FD_STEP of each
        range (None where that is no posture), for :meth:`hessian`.  An error is kept
        in place of its value, raised where the value is used (an evaluation whose
        phases failed never uses it)."""
        values = np.asarray(values, dtype=float)
        out = {}
        for key, fn in (("jac", self.state_jacobians), ("margins", self.margin_jacobian)):
            try:
                out[key] = fn(values)
            except BipOptError as exc:
                out[key] = exc
        if hessian:
            out["shifted"] = self.shifted_jacobians(values)
        return out

    def shifted_jacobians(self, values) -> list:
        """[(X(values + h_k e_k), X(values - h_k e_k)) for each value k], X the end states'
        Jacobians (:meth:`state_jacobians`), h_k = CURVATURE_FD_STEP of its range; None
        where that is no posture."""
        def jac_or_none(v):
            try:
                return self.state_jacobians(v)
            except BipOptError:
                return None

        n = len(self.params)
        return [tuple(jac_or_none(values + sign * CURVATURE_FD_STEP * p.span * np.eye(n)[k]) for sign in (1.0, -1.0))
                for k, p in enumerate(self.params)]

    def _assemble(self, values, cfg, specs, results, side: dict) -> Evaluation:
        """The Evaluation at ``values`` from its solved phases ``results`` and its
        :meth:`posture_derivatives` ``side``."""
        phase_hess = [r.end_state_hessian for r in results]
        for spec, r in zip(specs, results):
            if not r.converged:
                return Evaluation(values, False, f"{spec.name}: {r.message}", results=results, cfg=cfg,
                                  specs=specs)
        treatment = [r.entry.get("closure_treatment") for r in results]
        if self.closure_treatment is None:
            self.closure_treatment = treatment
        elif treatment != self.closure_treatment:
            return Evaluation(values, False, f"closure treatment {treatment} differs from {self.closure_treatment} "
                              "at the start", results=results, cfg=cfg, specs=specs)
        costs = [r.augmented_cost for r in results]
        for key in ("jac", "margins"):
            if isinstance(side[key], BipOptError):
                raise side[key]
        jac = side["jac"]
        grad = _gradient(results, jac)
        hess = self.hessian(values, results, phase_hess, jac, side["shifted"]) if "shifted" in side else None
        names, c, C = side["margins"]
        return Evaluation(values, True, "converged", float(sum(costs)), costs, grad, results, cfg, specs, hess,
                          phase_hess, names, c, C)

    def hessian(self, values, results, end_state_hessians, jac=None, shifted=None) -> np.ndarray:
        """d^2 J* / dpi^2 (n, n) at ``values`` from its solved phases ``results`` and their
        ``end_state_hessians``.

        With G = (-w(t0), w(t1)) the gradient of a phase's J* with respect to its end
        states x = (x0, x1) and X = dx/dpi, dJ*/dpi = sum X^T G, so

            d^2 J*/dpi^2 = sum X^T (dG/dx) X + sum G . d^2 x/dpi^2,

        where dG/dx is the phase's end-state Hessian (the costates' sensitivity to
        its boundary conditions, :func:`bip_opt.gait.phase.end_state_hessian`) and the
        posture maps' curvature is a central difference of X at fixed costates (step
        CURVATURE_FD_STEP of each range; one-sided where one side is no posture;
        ``shifted``: those X, from :meth:`posture_derivatives`, computed here if None).
        Symmetrized; tests/test_optimize.py checks it against a central difference of
        the costate gradient on fixed meshes.
        """
        values = np.asarray(values, dtype=float)
        jac = self.state_jacobians(values) if jac is None else jac
        n = len(self.params)
        H = np.zeros((n, n))
        for Hx, (dx0, dx1) in zip(end_state_hessians, jac):
            X = np.vstack([dx0, dx1])
            H += X.T @ Hx @ X

        shifted = self.shifted_jacobians(values) if shifted is None else shifted
        for k, p in enumerate(self.params):
            h = CURVATURE_FD_STEP * p.span
            a, b = (None if X is None else _gradient(results, X) for X in shifted[k])
            H[:, k] += _difference(a, b, lambda: _gradient(results, jac), h,
                                   f"{p.name}: no feasible posture within {h:.1e} of {values[k]:g}")
        return 0.5 * (H + H.T)

    # -- scaled coordinates z = (pi - lo) / span in [0, 1] -----------------------------
    def to_z(self, values):
        return scaled_values(self.params, values)

    def from_z(self, z):
        return self.lo + self.span * np.clip(z, 0.0, 1.0)


def _difference(a, b, mid, h: float, what: str) -> np.ndarray:
    """(a - b) / 2h, a central difference of values a, b at +-h; one-sided against
    ``mid()`` where one side is None (no posture there); BipOptError ``what`` where both are."""
    if a is not None and b is not None:
        return (a - b) / (2 * h)
    if a is not None:
        return (a - mid()) / h
    if b is not None:
        return (mid() - b) / h
    raise BipOptError(what)


def _gradient(results, jac) -> np.ndarray:
    """dJ*/dpi = sum over phases of w(t1)^T dx1/dpi - w(t0)^T dx0/dpi (module docstring)."""
    return sum(r.arrays["w"][-1] @ dx1 - r.arrays["w"][0] @ dx0 for r, (dx0, dx1) in zip(results, jac))


def projected_gradient(z, g) -> np.ndarray:
    """dJ*/dz with the components that push a value held at a bound out of its range set to 0."""
    pg = np.array(g, dtype=float)
    pg[(z <= 0.0) & (pg > 0.0)] = 0.0
    pg[(z >= 1.0) & (pg < 0.0)] = 0.0
    return pg


def _qp(H, g, lo, hi, C=None, d=None) -> tuple:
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
    return _qp_slsqp(H, g, lo, hi, C, d, f"ProxSuite reports {res.info.status}")


def _qp_slsqp(H, g, lo, hi, C, d, why: str) -> tuple:
    """:func:`_qp` by SciPy's SLSQP from the feasible point nearest 0 in the box; its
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
    #: the presolve on the fixed meshes (:func:`_search`), None when off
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


def _minimize(problem: TransitionProblem, cur: Evaluation, opt, say, history: list, error_control: bool = True):
    """Trust-region Newton in z from the evaluated point ``cur`` (docs/ocp.md, "The outer
    method").  The model is J* + g^T s + 1/2 s^T B s with g and the Hessian from the
    costates (:meth:`TransitionProblem.hessian`), its negative eigenvalues taken by their
    magnitude (B positive definite: a direction of negative curvature is then followed
    as one of small positive curvature, within the region).  The step minimizes the
    model over the box |s|_inf <= delta within the bounds (:func:`_box_step`).  A trial
    point is accepted when J* decreases by ARMIJO times the model's decrease, less the
    error control's noise allowance; delta is halved when it does not, quartered when a
    phase fails there, doubled (up to ``opt.max_step``) after a step that the region
    limited and the model predicted well (ratio > 3/4).  Status 2 when no step longer
    than MIN_STEP is accepted.  ``error_control`` False: every evaluation on the fixed
    meshes (the presolve, :func:`_search`), and status 4 where the model's next step,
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
                    step = _box_step(g, B, lo, hi, C, d)
                except BipOptError:  # the restoration does not fit in the region: do not get worse
                    step = _box_step(g, B, lo, hi, *linearized_rows(cur.margins, cur.margin_jac, restore=False))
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
                                     spare=_check_spares(problem, opt, v_new) if error_control else None)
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


def _box_step(g, B, lo, hi, C=None, d=None) -> np.ndarray:
    """argmin g^T s + 1/2 s^T B s over lo <= s <= hi and C s >= d (B positive definite).

    Without the rows, or where the box's minimizer meets them, a bounded linear
    least-squares problem in the Cholesky factor, B = L L^T, |L^T s + L^-1 g|^2 / 2
    (scipy's lsq_linear, bounded-variable least squares); else the QP with the rows
    (:func:`_qp`)."""
    from scipy.optimize import lsq_linear

    L = np.linalg.cholesky(B)
    rhs = -np.linalg.solve(L, g)
    res = lsq_linear(L.T, rhs, bounds=(lo, hi), method="bvls", tol=1e-12)
    step = np.clip(res.x, lo, hi)
    if C is None or len(d) == 0 or np.all(C @ step >= d - 1e-12):
        return step
    return np.clip(_qp(B, g, lo, hi, C, d)[0], lo, hi)


def optimize_transitions(bip, cfg, sections, build_specs, progress=None, workers: int = 1) -> OptimizationResult:
    """Minimize the total J* of the phases ``build_specs(bip, cfg)`` over the free values of
    the transition tables ``sections`` (module docstring): the presolve on the fixed
    meshes, then the search with every evaluation error-controlled (:func:`_search`);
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
    start, point, status, message, presolve = _search(problem, v0, opt, say, history)
    if status == 3:
        return OptimizationResult(False, 3, message, params, start, start, history, problem.evaluations,
                                  problem.phase_solves, time.perf_counter() - t_start, opt.gtol, presolve=presolve,
                                  spare_solves=dict(problem.spare), resumed_solves=problem.resumed)
    checks = optimality_checks(problem, point, opt, say)
    return OptimizationResult(status == 0, status, message, params, point, start, history, problem.evaluations,
                              problem.phase_solves, time.perf_counter() - t_start, opt.gtol, checks,
                              presolve=presolve, spare_solves=dict(problem.spare), resumed_solves=problem.resumed)


def _search(problem, v0, opt, say, history: list) -> tuple:
    """(start, point, status, message, presolve) of the search from the configured values
    ``v0`` (docs/ocp.md, "The presolve").

    With ``opt.presolve == "fixed_mesh"``, :func:`_minimize` first runs with every
    evaluation on the fixed meshes of ``solver.nodes`` per piece (no refinement: the
    discrete J*, smooth in the values), from ``v0`` to its own optimum, or to where its
    next step's predicted decrease is within the decrease test's allowance (status 4);
    then the error-controlled search starts there.  Only the error-controlled level decides
    ``status``: converged means the projected gradient of the continuous problem's J*
    (every phase refined to its tolerance) is below gtol.  ``start`` is the
    error-controlled solution at ``v0`` (solved in the same batch as the presolve's
    optimum); where the presolve fails, or its optimum cannot be solved with the error
    control, the search starts from ``start`` instead, as without the presolve (the
    reason in ``presolve["message"]``; its ``seconds`` include that batch).  Status 3 when
    ``v0`` itself cannot be solved."""
    presolve = None
    coarse = None
    if opt.presolve == "fixed_mesh":
        t0 = time.perf_counter()
        n0 = problem.evaluations
        say(f"presolve: on the fixed meshes of {problem.nodes} nodes per piece (docs/ocp.md)")
        first = problem.evaluate(v0, error_control=False, fail_fast=False, hessian=True)
        if first.success:
            coarse, c_status, c_message = _minimize(problem, first, opt, say, history, error_control=False)
            say(f"presolve: {c_message}")
            presolve = {"status": c_status, "message": c_message, "initial_total_cost": first.cost,
                        "total_cost": coarse.cost, "max_scaled_projected_gradient": _criterion(problem, coarse)}
        else:
            presolve = {"status": 3, "message": f"at the configured transition values: {first.message}"}
        presolve.update(mesh_nodes_per_piece=problem.nodes, evaluations=problem.evaluations - n0,
                        iterations=_iterations(history, "fixed_mesh"))
    if coarse is None:
        start = problem.evaluate(v0, fail_fast=False, hessian=True, spare=_check_spares(problem, opt, v0))
        begin = start
    else:
        begin, start = problem.evaluate_many([coarse.values, v0], fail_fast=False, hessian=True,
                                             spare=_check_spares(problem, opt, coarse.values))
        if not begin.success:
            presolve["message"] += (f"; its optimum with the error control: {begin.message[:200]} "
                                    "(the search starts at the configured values)")
            begin = start
    if presolve is not None:
        presolve["seconds"] = time.perf_counter() - t0
    if not start.success:
        return start, start, 3, f"at the configured transition values: {start.message}", presolve
    point, status, message = _minimize(problem, begin, opt, say, history)
    return start, point, status, message, presolve


def _iterations(history: list, level: str) -> int:
    """The last iteration number of the search ``level`` in ``history`` (0 if none)."""
    return max((h["iteration"] for h in history if h["level"] == level), default=0)


def _criterion(problem, point) -> float:
    """max |P_T(-dJ*/dz)| / J* at ``point`` (:func:`stationarity`)."""
    s = stationarity(problem.to_z(point.values), point.grad * problem.span, point.margins, point.margin_jac)[0]
    return float(np.abs(s).max() / abs(point.cost))


def _check_points(problem, opt, values, grad, margins, margin_jac) -> tuple:
    """(points, error control per point, roles) of :func:`optimality_checks` at
    ``values``.  ``grad`` None: without the central differences' points (they are picked
    by the gradient), the others as they will be (:func:`_check_spares`)."""
    z = problem.to_z(values)
    points, fine, roles = [], [], []
    if opt.central_differences:
        points.append(np.asarray(values, dtype=float))
        fine.append(False)
        roles.append(("base", None))
        h = 1e-3
        for i in (np.argsort(-np.abs(grad * problem.span))[:opt.central_differences] if grad is not None else ()):
            zp, zm = z.copy(), z.copy()
            zp[i] = min(z[i] + h, 1.0)
            zm[i] = max(z[i] - h, 0.0)
            points += [problem.from_z(zp), problem.from_z(zm)]
            fine += [False, False]
            roles += [("plus", (i, zp[i] - zm[i])), ("minus", None)]
    rng = np.random.default_rng(opt.seed)
    s = opt.perturbation_size
    for _ in range(opt.perturbations):
        dz = s * rng.choice([-1.0, 1.0], size=z.size)
        dz = np.where(z + dz > 1.0, -np.abs(dz), np.where(z + dz < 0.0, np.abs(dz), dz))  # stay feasible
        projected = False
        C, d = linearized_rows(margins, margin_jac, restore=False)
        if C is not None:  # the nearest that keeps the linearized posture conditions met
            if not np.all(C @ dz >= d):
                dz, projected = _qp(np.eye(z.size), -dz, -z, 1.0 - z, C, d)[0], True
            dz = onto_conditions(problem, z + dz) - z  # on a curved condition, back onto it
        points.append(problem.from_z(z + dz))
        fine.append(True)
        roles.append(("perturbation", (dz, projected)))
    return points, fine, roles


def _check_spares(problem, opt, values):
    """The points :func:`optimality_checks` would solve if ``values`` were the optimum, but
    those of the central differences: a ``spare`` of :meth:`TransitionProblem.evaluate`
    (their phases solved by the idle workers of the batch that evaluates ``values``)."""
    def points():
        try:
            _, margins, margin_jac = problem.margin_jacobian(values)
        except BipOptError:  # no posture there: that evaluation fails, no checks follow
            return []
        return list(zip(*_check_points(problem, opt, values, None, margins, margin_jac)[:2]))
    return points


def optimality_checks(problem: TransitionProblem, point: Evaluation, opt, say) -> dict:
    """Checks at the optimum ``point`` (error-controlled), all their evaluations solved in
    one batch (:meth:`TransitionProblem.evaluate_many`).

    * The costate gradient against a central difference of J*, on the fixed uniform
      meshes of ``solver.nodes`` per piece (J* smooth there; the error control's meshes
      change from one solve to the next), for the values with the largest |dJ*/dz| at
      the optimum (``opt.central_differences`` of them), step 1e-3 of the range; the
      costate gradient compared is the fixed meshes' own, at the optimum.
    * ``opt.perturbations`` random feasible perturbations of every free value by
      +-``opt.perturbation_size`` of its range (inwards at a bound; where one would
      break a linearized posture condition, the nearest that does not),
      error-controlled: none should lower J*.
    """
    t_start = time.perf_counter()
    out = {"mesh_nodes_per_piece": problem.nodes, "central_difference": [], "perturbations": []}
    points, fine, roles = _check_points(problem, opt, point.values, point.grad, point.margins, point.margin_jac)
    s = opt.perturbation_size
    if not points:
        return dict(out, min_delta_cost=None, lowered=0, seconds=0.0)
    say(f"optimize: checks at the optimum, {len(points)} evaluations in one batch")
    used = problem.spare["used"]
    evals = problem.evaluate_many(points, fine)
    out["phase_solves_done_earlier"] = problem.spare["used"] - used  # by idle workers (_check_spares)
    base = None
    for k, ((role, data), e) in enumerate(zip(roles, evals)):
        if role == "base":
            base = e
            if e.success:
                out["fixed_mesh_cost"] = e.cost
                out["fixed_mesh_max_scaled_projected_gradient"] = _criterion(problem, e)
            else:
                out["message"] = f"the optimum on the fixed meshes: {e.message}"
        elif role == "plus":
            (i, step), ep, em = data, e, evals[k + 1]
            p = problem.params[i]
            row = {"name": p.name}
            if base.success and ep.success and em.success:
                g = float(base.grad[i] * p.span)
                fd = (ep.cost - em.cost) / step
                row.update(costate_dJ_dz=g, central_difference_dJ_dz=float(fd), step_z=float(step),
                           relative_difference=float(abs(fd - g) / max(abs(fd), abs(g), 1e-300)))
            else:
                row["message"] = next(x.message for x in (base, ep, em) if not x.success)[:300]
            out["central_difference"].append(row)
            say(f"optimize: check {p.name} (fixed meshes): dJ*/dz from the costates "
                f"{row.get('costate_dJ_dz', float('nan')):.6g}, central difference "
                f"{row.get('central_difference_dJ_dz', float('nan')):.6g}")
        elif role == "perturbation":
            dz, projected = data
            row = {"dz": dz.tolist(), "projected_on_posture_conditions": projected, "success": bool(e.success)}
            if e.success:
                row["delta_cost"] = float(e.cost - point.cost)
            else:
                row["message"] = e.message[:300]
            out["perturbations"].append(row)
    d = [r["delta_cost"] for r in out["perturbations"] if r["success"]]
    out["min_delta_cost"] = float(min(d)) if d else None
    out["lowered"] = int(sum(x < 0 for x in d))
    out["seconds"] = time.perf_counter() - t_start
    if opt.perturbations:
        say(f"optimize: {len(d)} random perturbations of {s:g} of each range: J* rises by at least "
            f"{out['min_delta_cost'] if d else float('nan'):.4g}, lowered {out['lowered']} times")
    return out


CYCLIC_SECTIONS = ("toe_off", "heel_touch")
END_SECTIONS = ("start", "decel_toe_off", "stop")
END_PHASES = ("start_ssp", "decel_dsp", "stop_ssp")


def _end_specs(bip, cfg):
    from .sequence import walk_specs

    return [s for s in walk_specs(bip, cfg) if s.name in END_PHASES]


def _toml(cfg, what: str, results) -> str:
    from .config import to_toml

    lines = [f"optimized gait of bip-opt {what} --optimize-transitions ({time.strftime('%Y-%m-%d %H:%M:%S')})"]
    for r in results:
        lines.append(f"{r.label}: {'converged' if r.success else 'NOT CONVERGED'} ({r.message}); "
                     f"J* {r.initial_cost:.3f} -> {r.cost:.3f}")
    lines.append("load it back with --config: the fixed-transition commands then solve the optimized gait")
    return to_toml(cfg, "\n".join(lines))


def optimized_step(bip, cfg, progress=None, workers: int = 1):
    """The cyclic step at its optimized transitions: (specs, cfg, results, extra) for
    :func:`bip_opt.gait.sequence.run` (``extra``: the summary block and the TOML)."""
    from .sequence import cyclic_step_specs

    res = optimize_transitions(bip, cfg, CYCLIC_SECTIONS, cyclic_step_specs, progress, workers)
    res.label = "cyclic step"
    block = res.summary()
    return res.point.specs, res.cfg or cfg, res.point.results, {
        "summary": {"success": res.success, "transition_optimization": {"cyclic": block}},
        "files": {"optimized_gait.toml": _toml(res.cfg or cfg, "step cyclic", [res])},
    }


def decel_toe_off_from_cyclic(cfg):
    """The configuration with every value of ``decel_toe_off`` that has a range set to
    the cyclic ``toe_off``'s, clipped to its ``decel_toe_off_bounds`` (optimize.ends_start
    = "cyclic"): where none is clipped, the decelerating double support is then the
    cyclic one, whose solution exists at the cyclic optimum (docs/ocp.md)."""
    bounds = cfg.table("decel_toe_off_bounds")
    values = {}
    for key in FREE_KEYS["decel_toe_off"]:
        lo, hi = getattr(bounds, key)
        if hi > lo:
            values[f"decel_toe_off.{key}"] = float(np.clip(getattr(cfg.toe_off, key), lo, hi))
    return config_with_values(cfg, values)


def optimized_walk(bip, cfg, progress=None, workers: int = 1):
    """The walk at optimized transitions: the cyclic step's first (``toe_off``,
    ``heel_touch``), then, the cyclic transitions held there, the start, the
    decelerated toe-off and the stop together (the three phases that touch them)."""
    from .sequence import cyclic_step_specs, walk_specs

    say = progress or (lambda m: None)
    cyc = optimize_transitions(bip, cfg, CYCLIC_SECTIONS, cyclic_step_specs, progress, workers)
    cyc.label = "cyclic step"
    runs = [cyc]
    if cyc.point.cfg is None or not cyc.point.success:
        raise BipOptError(f"the cyclic step could not be solved at its configured transitions: {cyc.message}")
    say("optimize: the start, the decelerated toe-off and the stop, at the optimized cyclic transitions")
    ends_cfg = cyc.cfg
    if cfg.optimize.ends_start == "cyclic":
        ends_cfg = decel_toe_off_from_cyclic(cyc.cfg)
        say("optimize: the decelerated toe-off starts at the optimized cyclic toe-off (optimize.ends_start)")
    ends = optimize_transitions(bip, ends_cfg, END_SECTIONS, _end_specs, progress, workers)
    ends.label = "start, deceleration and stop"
    runs.append(ends)
    if not ends.point.results:
        raise BipOptError(f"the start, deceleration and stop: {ends.message}")
    final = ends.cfg or cyc.cfg
    specs = walk_specs(bip, final)
    by_name = {}
    for run_ in runs:
        for spec, r in zip(run_.point.specs, run_.point.results):
            by_name[spec.name] = (spec, r)
    results = []
    for spec in specs:  # the cyclic phases were solved in the cyclic step's time frame
        old, r = by_name[spec.name]
        shift = spec.t0 - old.t0
        entry = dict(r.entry, t0=r.entry["t0"] + shift, t1=r.entry["t1"] + shift)
        results.append(PhaseOutcome(entry, dict(r.arrays, t=r.arrays["t"] + shift)))
    return specs, final, results, {
        "summary": {"success": all(r.success for r in runs),
                    "transition_optimization": {"cyclic": cyc.summary(), "ends": ends.summary()}},
        "files": {"optimized_gait.toml": _toml(final, "walk", runs)},
    }
