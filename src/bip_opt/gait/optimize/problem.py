"""J*(pi) and its derivatives (:class:`TransitionProblem`): the phases solved at given values
(in the workers of :mod:`bip_opt.jobs`), the costate gradient, the Hessian from the costates'
sensitivities, the posture conditions and their derivatives."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ...errors import BipOptError, ConfigError
from ..phase import break_gradient, phase_dynamics, piece_end_times
from ..sequence import solve_jobs
from ..transitions import posture_margins
from .settings import CURVATURE_FD_STEP, MIN_FOOT_FLAT_S, STATE_FD_STEP, TIMING_KEYS
from .values import bounds_arrays, scaled_values, with_values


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


def _nlp_intervals(cfg, spec) -> tuple:
    """The NLP's intervals per piece of phase ``spec`` (:func:`bip_opt.gait.nlp.piece_intervals`)."""
    from ..nlp import piece_intervals
    from ..phase.spec import piece_end_times

    return tuple(piece_intervals(np.r_[0.0, piece_end_times(spec)], cfg.solver.nlp_intervals))


def solve_options(error_control: bool, fail_fast: bool, hessian: bool, timing: bool = False) -> dict:
    """The keywords of :func:`bip_opt.gait.phase.solve_phase` of an evaluation's phase
    solves; part of the key under which :meth:`TransitionProblem.evaluate_many` keeps a
    spare solve, so built here only (every solve keeps its plan; ``resume`` is added
    per job, outside the key: it does not change the solve).  ``timing``: a duration is
    free, the Hessians are taken in the pieces' end times too."""
    return {"error_control": bool(error_control), "fail_fast": bool(fail_fast),
            "end_state_hessian": ("breaks" if timing else True) if hessian else False, "keep_plan": True}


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
        #: the transition tables whose postures the free values move (the cyclic step's
        #: timing moves the toe-off and heel-touch hips that follow it, "auto")
        tables = []
        for p in self.params:
            tables.extend(("toe_off", "heel_touch") if p.section == "gait" else (p.section,))
        self.sections = tuple(dict.fromkeys(tables))
        #: a duration is free (docs/ocp.md, "Free timing"): the phases' Hessians are then
        #: taken in their pieces' end times too
        self.timing = any(p.name in TIMING_KEYS for p in self.params)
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
        """(x0, x1, b) of each phase: its end states in its own coordinates (q, p) and its
        pieces' end times from its start (s)."""
        return [(s.start.phase_x(self._dyn[s.kind]), s.end.phase_x(self._dyn[s.kind]), piece_end_times(s))
                for s in specs]

    def state_jacobians(self, values) -> list:
        """(dx0/dpi, dx1/dpi, db/dpi), (nx, n_free), (nx, n_free) and (n_b, n_free), of every
        phase: central differences of the posture equations and of the durations (linear
        in the free values), one-sided where one side is not a feasible posture."""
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
            cols.append([tuple((ea - eb) / div for ea, eb in zip(pa, pb)) for pa, pb in zip(a, b)])
        n_ph = len(cols[0])
        return [tuple(np.stack([c[k][i] for c in cols], axis=1) for i in range(3)) for k in range(n_ph)]

    # -- posture conditions ------------------------------------------------------------
    def margins(self, values):
        """{name: scaled margin} of the posture conditions of the free tables at ``values``
        (:func:`bip_opt.gait.transitions.posture_margins`) and of the heel rocker within its
        double support where a duration is free (:func:`timing_margins`), None where a
        posture or the configuration cannot be built there."""
        try:
            cfg = with_values(self.cfg, self.params, values)
            out = {}
            for section in self.sections:
                out.update(posture_margins(self.bip, cfg, section))
            out.update(timing_margins(cfg, {p.name for p in self.params}))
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
                      hessian: bool = False, spare=None, mesh_at=None) -> list:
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

        ``mesh_at``: values whose fixed meshes the points without error control keep (with
        ``solver.direct = "nlp"``, the NLP's intervals per piece at ``mesh_at``, where a
        point's own durations would share them differently: a central difference of J* in
        a duration, :func:`bip_opt.gait.nlp.piece_intervals`).
        """
        from ...jobs import SpareJobs

        points = [np.asarray(v, dtype=float) for v in points]
        kept = self._nlp_piece_intervals(mesh_at) if mesh_at is not None else {}
        ec = [error_control] * len(points) if isinstance(error_control, bool) else list(error_control)
        out, prepared, keyed = [None] * len(points), [], []
        for k, (values, ec_k) in enumerate(zip(points, ec)):
            self.evaluations += 1
            try:
                cfg, specs, jobs = self._jobs(values, solve_options(ec_k, fail_fast, hessian, self.timing),
                                              {} if ec_k else kept)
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
                    offered.extend(job for job in self._jobs(values, solve_options(ec_k, True, False, self.timing))[2]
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

    def _jobs(self, values, options: dict, kept: dict | None = None) -> tuple:
        """(cfg, specs, [(key, (solve_cfg, spec, options)) per phase]) at ``values``; the
        key, (values, phase, options), names the solve.  A phase whose plan an earlier
        solve at the same values kept goes on from it (``resume`` in its options; the
        phase checks that the plan serves it).  ``kept``: {phase name: NLP intervals per
        piece} of another point (:meth:`_nlp_piece_intervals` of ``mesh_at`` in
        :meth:`evaluate_many`); a phase whose own differ gets these,
        ``nlp_piece_intervals`` in its options and key.  Raises ConfigError where the
        values give no feasible posture."""
        cfg = with_values(self.cfg, self.params, values)
        specs = self.build_specs(self.bip, cfg)
        solve_cfg = cfg if options["error_control"] else replace(cfg, solver=replace(cfg.solver, nodes=self.nodes))
        kept = kept or {}
        v = np.asarray(values, dtype=float).tobytes()
        tag = (v, tuple(sorted(options.items())))
        jobs = []
        for spec in specs:
            plan = self._plans.get((v, spec.name))
            opts = options if plan is None else dict(options, resume=plan)
            counts = kept.get(spec.name)
            if counts is not None and counts != _nlp_intervals(cfg, spec):
                opts = dict(opts, nlp_piece_intervals=counts)
                jobs.append(((tag, spec.name, counts), (solve_cfg, spec, opts)))
            else:
                jobs.append(((tag, spec.name), (solve_cfg, spec, opts)))
        return cfg, specs, jobs

    def _nlp_piece_intervals(self, values) -> dict:
        """{phase name: the NLP's intervals per piece at ``values``} of the double supports
        (a single support's one piece has all of them), with
        ``solver.direct = "nlp"`` and the exact closure (else no double support solves an
        NLP); {} otherwise."""
        solver = self.cfg.solver
        if solver.direct != "nlp" or solver.closure != "exact":  # a double support solves no NLP otherwise
            return {}
        cfg = with_values(self.cfg, self.params, values)
        return {s.name: _nlp_intervals(cfg, s) for s in self.build_specs(self.bip, cfg) if s.kind == "dsp"}

    def _keep_plan(self, key, result):
        """Keep the plan of the solved phase ``result`` (a PhaseOutcome; its ``plan`` is
        taken out, kept here only) under its values and phase, ``key`` its job's."""
        plan, result.plan = result.plan, None
        (v, _), name, *counts = key
        if plan is not None and not counts:  # a solve on another point's NLP mesh keeps no plan: its
            self._plans.setdefault((v, name), plan)  # mesh is not the one a later solve at v would have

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
        for Hx, (dx0, dx1, db) in zip(end_state_hessians, jac):
            if Hx.shape[0] == dx0.shape[0] + dx1.shape[0] + db.shape[0]:  # in the end times too
                X = np.vstack([dx0, dx1, db])
            elif np.any(db):
                raise BipOptError("a phase's duration moves with the free values, but its Hessian was taken in "
                                  "its end states alone (solve_options(timing=True))")
            else:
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


def timing_margins(cfg, free: set) -> dict:
    """The heel rocker within its double support, a condition of the search where the
    double support's duration or epsilon is free (docs/ocp.md, "Free timing"):
    ``gait.foot_flat_in_cyclic_dsp`` = (T_DS - epsilon - MIN_FOOT_FLAT_S) / T_DS with
    T_DS = k L / V, and ``decel_toe_off.foot_flat_in_decel_dsp`` likewise for the
    decelerating double support; >= 0 where met (linear in the durations)."""
    eps = cfg.gait.heel_rocker_s
    out = {}
    if free & {"gait.dsp_fraction", "gait.heel_rocker_s"}:
        T = cfg.gait.dsp_duration_s
        out["gait.foot_flat_in_cyclic_dsp"] = (T - eps - MIN_FOOT_FLAT_S) / T
    if "decel_toe_off.dsp_duration_s" in free:
        T = cfg.decel_toe_off.dsp_duration_s
        out["decel_toe_off.foot_flat_in_decel_dsp"] = (T - eps - MIN_FOOT_FLAT_S) / T
    return out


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
    """dJ*/dpi = sum over phases of w(t1)^T dx1/dpi - w(t0)^T dx0/dpi, plus dJ*/db db/dpi
    where the free values move the pieces' end times b (dJ*/db from the Hamiltonian,
    :func:`bip_opt.gait.phase.break_gradient`; module docstring)."""
    out = 0.0
    for r, (dx0, dx1, db) in zip(results, jac):
        out = out + (r.arrays["w"][-1] @ dx1 - r.arrays["w"][0] @ dx0)
        if np.any(db):
            out = out + break_gradient(r.arrays["t"], r.arrays["hamiltonian"]) @ db
    return out
