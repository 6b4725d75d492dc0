"""Solving one phase: direct warm start, then the indirect BVP by homotopy.

The direct stage (:mod:`bip_opt.warmstart`) solves the penalized problem at the
paper's level over polynomial motions, on the mesh the indirect stage uses, and
gives states and estimated costates.  The homotopy plan (docs/ocp.md) is then a list
of immutable stages (:class:`bip_opt.pmp.StageParams`), each a sparse-Newton solve of
the maximum-principle BVP warm-started from the previous stage on the same mesh:

1. ``track``: the penalized problem (r_S = r_h = the paper's level) with a tracking
   term 1/2 kappa |x - x_ws(t)|^2_W that holds the extremal near the direct solution,
   kappa = 1;
2. ``untrack``: kappa lowered to 0, leaving the true penalized problem;
3. ``closure`` (double support): the closure factor r_h alone raised through the
   configured levels.

The continuation adapts its step: when a stage fails, a stage between it and the
last converged one is inserted (from the warm start: ten times more tracking), up to
MAX_INSERTED_STAGES times.  A stage that still fails stops the plan; the phase is
then reported as not converged, with the last converged stage kept for inspection.
"""

from __future__ import annotations

import copy
import hashlib
import math
import pickle
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from threadpoolctl import threadpool_limits

from ..bvp import HermiteSimpson, Trapezoid, arclength, boundary_sensitivity, junction_intervals, solve_collocation
from ..model import BipModel
from ..planar import PlanarChain
from ..pmp import PhaseProblem, Piece, PieceSpec, StageParams, Tracking, phase_mesh
from ..warmstart import warm_start
from .replay import forward_drift
from .transitions import TransitionState

TRACK_KAPPA_START = 1.0
TRACK_KAPPA_START_EXACT = 1000.0
TRACK_KAPPA_MAX = 1e5
TRACK_KAPPAS_DOWN = (0.3, 0.1, 0.03, 0.01, 1e-3, 0.0)
NEWTON_MAX_ITER = 25
FIRST_STAGE_MAX_ITER = 25
#: Newton's round-off floor (bvp.solve_collocation ``xtol``): a stage or mesh pass whose
#: whole Newton correction is <= 1e-8 of the iterate, with the residual within 10 Newton
#: tolerances, is converged (docs/ocp.md, "Newton's round-off floor").  1e-8 is 1e-5 of the defect tolerance (1e-3) and of the replay's (1e-3 rad):
#: a correction that small changes neither check.  Measured at such stalls of refined
#: double supports: rel 2e-5 against 1e-5 with corrections 1.6e-11, 2.3e-10 and 1.9e-9
#: (the last at a trial point of the transition search, 2026-12-17, which the first
#: value, 1e-9, failed)
NEWTON_XTOL = 1e-8
CLOSURE_TOL_M = 1e-5  # the exact closure is held to 0.01 mm along the whole double support
MIN_DEFECT_TOL = 1e-7
SCHEMES = {"hermite-simpson": HermiteSimpson, "trapezoid": Trapezoid}
MAX_INSERTED_STAGES = 8
#: with ``fail_fast`` (trial points of the outer optimization): fewer smaller steps
FAIL_FAST_INSERTED_STAGES = 2
#: path steps of the arclength continuation around a turning point in kappa
ARCLENGTH_MAX_STEPS = 200
#: tracking weights: 1 / (0.01 rad)^2 on angles, 1 / (1 N m s)^2 on momenta
TRACK_ANGLE_UNIT = 0.01
TRACK_MOMENTUM_UNIT = 1.0


@dataclass
class PhaseSpec:
    """What a phase is: kind, times, end states and contact geometry."""

    name: str
    kind: str
    t0: float
    duration: float
    start: TransitionState
    end: TransitionState
    heel_x: float = 0.0
    heel_rocker: float = 0.0
    origin_x: float = 0.0
    #: SSP: abscissae (a, b) of the clearance curve (27), from the swing foot's lift-off
    #: point to its landing point, in the phase frame (m)
    curve: tuple | None = None


@dataclass
class Stage:
    label: str
    r_S: float
    r_h: float
    kappa: float
    success: bool
    niter: int
    nodes: int
    max_residual: float
    seconds: float
    message: str
    max_closure_residual_m: float | None = None
    residual_history: list = field(default_factory=list)
    #: node evaluations (all, with the Jacobian), seconds in right-hand sides (QPs and
    #: Jacobians included), QPs, Jacobians, sparse LU factorizations and solves
    work: dict = field(default_factory=dict)


def max_closure(pieces, breaks, t, Y) -> float | None:
    """Largest closure residual (m; the foot angle as the tip's displacement) over the mesh."""
    worst = None
    k_of = np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, len(pieces) - 1)
    for k, piece in enumerate(pieces):
        if not piece.nh:
            continue
        sel = k_of == k
        C, _ = piece.closure(Y[: piece.n, sel].T)
        c = np.abs(C[:, :2]).max(axis=1)
        if piece.nh == 3:
            c = np.maximum(c, np.abs(C[:, 2]) * piece.ell)
        worst = float(c.max()) if worst is None else max(worst, float(c.max()))
    return worst


@dataclass
class PhaseResult:
    """Outcome of :func:`solve_phase`.

    Attributes
    ----------
    success : bool
        The whole plan converged, the final level included.
    paper_level_converged : bool
    message : str
    stages : list of Stage
    t : ndarray, shape (m,)
        Times (s, absolute in the sequence) of the nodes of each piece in turn (a
        switch node appears once per piece, with that piece's one-sided values).
    y : ndarray, shape (m, 4 nq)
        (x, w) at those nodes, from the last converged stage.
    piece_index : ndarray of int, shape (m,)
    pieces : list of Piece
    breaks : ndarray
        Piece boundaries (s, phase time).
    params : StageParams
        The last converged stage.
    warm_cost : float
        J of the direct warm start.
    warm_objective : float
        The direct problem's objective (J + state penalties + control-set violations).
    warm_converged : bool or None
        Whether the direct stage met its own convergence test within its evaluation cap
        (``warmstart.warm_start``'s ``max_nfev``); None when there was no direct stage.
        It is a starting point only; a capped direct stage is not a smooth function of
        the end states, so neighbouring gaits start their homotopies from different
        motions (docs/results.md).
    warm_evaluations : int
        Residual evaluations of the direct stage (0 without one).
    """

    spec: PhaseSpec
    success: bool
    paper_level_converged: bool
    message: str
    stages: list
    t: np.ndarray
    y: np.ndarray
    piece_index: np.ndarray
    pieces: list
    breaks: np.ndarray
    params: StageParams
    warm_cost: float
    warm_objective: float
    warm_seconds: float
    seconds: float
    #: error control of the final solution (_accuracy): scheme, tolerances, nodes per
    #: piece, defects of states and costates, replay drift, closure between the nodes
    accuracy: dict | None = None
    #: double support: "exact" or "penalty" (the configured one, or "penalty" when the
    #: exact closure failed and the phase fell back to the paper's penalty)
    closure: str | None = None
    #: why the exact closure was given up (None when it was not)
    closure_fallback: str | None = None
    #: multipliers of the junctions (the landing conditions), for a warm start
    junction_params: np.ndarray | None = None
    #: d^2 J* / d(x0, x1)^2, (2 nx, 2 nx), of the final solution (``end_state_hessian``
    #: of :func:`solve_phase`; None when not asked for or not converged)
    end_state_hessian: np.ndarray | None = None
    warm_converged: bool | None = None
    warm_evaluations: int = 0
    #: the converged plan before the error control (``keep_plan`` of :func:`solve_phase`),
    #: for a later solve of the same problem (``resume``); None when not kept
    plan: "PlanState | None" = None
    #: solver.direct = "nlp": the direct collocation NLP's figures (status, iterations, seconds, cost), or None
    direct_nlp: dict | None = None
    #: not solved, and the feasibility NLP's local certificate that no motion meets the contact
    #: rows and the torque box between the end states (:func:`mark_infeasible`), or None
    infeasible: dict | None = None
    #: the plan was not solved here but taken from an earlier solve (``resume``)
    resumed: bool = False
    #: solver.direct = "nlp": the direct NLP's solution (:class:`bip_opt.gait.nlp.NLPResult`), which
    #: starts the NLP of a neighbouring gait (continuation), or None
    nlp_motion: object = None
    #: what ``y`` is: "indirect" (the maximum principle's BVP), "direct NLP" (the NLP converged and the
    #: indirect stage failed from every start: :func:`direct_solution`) or "feasibility NLP" (a certified
    #: infeasible phase: the motion closest to meeting the rows)
    solution: str = "indirect"

    @property
    def r_S(self) -> float:
        return self.params.r_S

    @property
    def r_h(self) -> float:
        return self.params.r_h


def plan_fingerprint(bip: BipModel, spec: PhaseSpec, cfg) -> str:
    """What a phase's plan is a function of: the robot (its URDF file's path and bytes),
    the spec and the whole configuration (sha-256 of the spec's pickle and the
    configuration's repr, both exact in every float; the configuration's tables are
    classes made at run time, which pickle cannot name).  The planar chain is taken to
    be the one :func:`make_pieces` builds from the robot."""
    path = Path(bip.urdf_path)
    return hashlib.sha256(str(path).encode() + path.read_bytes() + pickle.dumps(spec, protocol=4)
                          + repr(cfg).encode()).hexdigest()


@dataclass(frozen=True)
class PlanState:
    """A phase solve's converged plan (direct stage and homotopy), taken before its error
    control: what :func:`solve_phase` needs (``resume``) to go on from there as the solve
    that made it did, without solving the plan again (docs/ocp.md, "A plan solved once").

    ``fingerprint``: :func:`plan_fingerprint` of the spec and configuration it solved;
    ``adapt``, ``inserted``, ``limited``: the continuation's cap on smaller steps, the
    steps it inserted, and whether it was refused one at the cap; ``cache``: the
    problem's active-set guesses at the plan's end (:class:`bip_opt.pmp.PhaseProblem`);
    ``warm``: (J, objective, seconds, converged, evaluations) of the direct stage;
    ``seconds``: the plan's, direct stage included.
    """

    fingerprint: str
    adapt: int
    inserted: int
    limited: bool
    stages: tuple
    t: np.ndarray
    Y: np.ndarray
    p: np.ndarray | None
    params: StageParams
    cache: dict
    warm: tuple
    seconds: float

    def serves(self, bip: BipModel, spec: PhaseSpec, cfg, adapt: int) -> bool:
        """Whether solving ``spec`` of ``bip`` under ``cfg`` with at most ``adapt`` smaller
        steps makes this plan: the same problem, and the same continuation (the cap the
        plan was made with, or any cap it did not reach)."""
        same_steps = adapt == self.adapt or (not self.limited and self.inserted <= adapt)
        return same_steps and self.fingerprint == plan_fingerprint(bip, spec, cfg)


def piece_spec(bip: BipModel, cfg: dict, kind: str, nh: int = 0, heel_x: float = 0.0, curve=None) -> PieceSpec:
    """The numbers of one piece, read from the configuration."""
    g, lim, w = cfg.gait, cfg.limits, cfg.weights
    h = cfg.clearance.height_m
    curves = ((float(curve[0]), float(curve[1]), h),) if (kind == "ssp" and curve is not None and h > 0) else ()
    points = ("A6", "B6") + (("M6",) if cfg.clearance.mid_sole else ()) if curves else ()
    return PieceSpec(
        kind=kind, nh=nh, heel_x=heel_x, D_tau=w.D_tau, D_lambda=w.D_lambda, closure=cfg.solver.closure,
        friction=g.friction_coefficient, n_min=g.min_normal_force_N, torque_max=lim.torque_Nm,
        rear_knee_max=math.radians(lim.rear_knee_max_deg),
        front_knee_min=math.radians(lim.front_knee_min_deg),
        joint_unit=math.radians(w.joint_unit_deg), clearance_unit=1e-3 * w.clearance_unit_mm,
        closure_unit=1e-3 * w.closure_unit_mm, curves=curves, points=points,
    )


def make_pieces(bip: BipModel, cfg: dict, spec: PhaseSpec, chain: PlanarChain | None = None):
    """(pieces, breaks) of a phase: the single support, or heel rocker then foot flat."""
    chain = chain or PlanarChain(bip)
    if spec.kind == "ssp":
        L = cfg.gait.step_length_m
        curve = spec.curve or (-L, L - bip.foot.sole_length)
        return [Piece(bip, chain, piece_spec(bip, cfg, "ssp", curve=curve))], np.array([0.0, spec.duration])
    pieces = [Piece(bip, chain, piece_spec(bip, cfg, "dsp", nh, spec.heel_x)) for nh in (2, 3)]
    return pieces, np.array([0.0, spec.heel_rocker, spec.duration])


def _pieces_and_ends(bip: BipModel, cfg, spec: PhaseSpec, chain: PlanarChain | None = None) -> tuple:
    """(pieces, breaks, x0, x1) of a phase: :func:`make_pieces` and its end states (q, p)."""
    pieces, breaks = make_pieces(bip, cfg, spec, chain)
    dyn = _dynamics(bip, spec.kind)
    return pieces, breaks, spec.start.phase_x(dyn), spec.end.phase_x(dyn)


def homotopy_plan(kind: str, solver: dict, tracking: Tracking) -> list:
    """The stages of :func:`solve_phase` (module docstring), as immutable StageParams.

    The penalized problem itself (r_S = r_h = ``solver.paper_level``) from the first
    stage, with the tracking term at kappa = 1, then kappa down to 0, then (double
    support) the closure factor alone up through ``solver.closure_levels``.
    """
    r = solver.paper_level
    # the direct stage's costates ignore the closure's multipliers (they are determined
    # only up to them, docs/ocp.md): with the exact closure the extremal starts farther
    # from them and the tracking starts stronger (measured on the walk's two double
    # supports: kappa = 1 and 10 fail on both, 100 on the cyclic one, 1000 converges)
    k0 = TRACK_KAPPA_START_EXACT if (kind == "dsp" and solver.closure == "exact") else TRACK_KAPPA_START
    plan = [StageParams("track", r, r, k0, tracking=tracking)]
    plan += [StageParams("track", r, r, k, tracking=tracking) for k in (100.0, 10.0, 1.0) if k < k0]
    plan += [StageParams("untrack", r, r, k, tracking=tracking if k > 0 else None) for k in TRACK_KAPPAS_DOWN]
    if kind == "dsp" and solver.closure == "penalty":
        plan += [StageParams("closure", r, r_h) for r_h in solver.closure_levels if r_h > r]
    return plan


def intermediate_stage(prev: StageParams | None, failed: StageParams) -> StageParams | None:
    """A stage between the last converged one and one that failed (adaptive continuation).

    From the warm start (``prev`` None) the tracking is made ten times stronger (up to
    kappa = TRACK_KAPPA_MAX); between two stages the parameter that changed (kappa or
    r_h) is interpolated geometrically (kappa -> 0 goes through kappa_prev / 10).
    None when no smaller step exists.
    """
    if prev is None:
        if failed.kappa <= 0 or failed.kappa * 10 > TRACK_KAPPA_MAX:
            return None
        return replace(failed, kappa=failed.kappa * 10)
    if failed.kappa != prev.kappa:
        k = prev.kappa / 10 if failed.kappa == 0 else math.sqrt(prev.kappa * failed.kappa)
        if not (min(prev.kappa, failed.kappa) < k < max(prev.kappa, failed.kappa)) or abs(k - prev.kappa) < 1e-3 * prev.kappa:
            return None
        return replace(failed, kappa=k, tracking=failed.tracking or prev.tracking)
    if failed.r_h != prev.r_h and prev.r_h > 0:
        r = math.sqrt(prev.r_h * failed.r_h)
        if abs(r / prev.r_h - 1) < 0.05:
            return None
        return replace(failed, r_h=r)
    return None


def solve_phase(bip: BipModel, cfg, spec: PhaseSpec, progress=None, chain=None,
                blas_threads: int | None = 1, initial: PhaseResult | None = None,
                error_control: bool = True, fail_fast: bool = False,
                end_state_hessian: bool = False, keep_plan: bool = False,
                resume: PlanState | None = None) -> PhaseResult:
    """Solve one phase by the homotopy plan of the module docstring.

    Parameters
    ----------
    bip : BipModel
    cfg : GaitConfig
    spec : PhaseSpec
    progress : callable, optional
        Called with one line of text per event.
    chain : PlanarChain, optional
        Built from ``bip`` when absent.
    blas_threads : int or None
        BLAS threads during the solve (threadpoolctl); None leaves them as they are.
        The default 1: the solver's linear algebra is many small matrices, which extra
        threads only slow down, and ``--jobs N`` processes must not oversubscribe the
        cores (docs/results.md measures both).
    initial : PhaseResult, optional
        A solved phase of the same kind from a neighbouring gait (continuation across
        gait parameters): its solution, mapped onto this phase in normalized time,
        starts the final stage directly (no direct stage, no homotopy).  If that does
        not converge, the phase is solved from the direct stage as usual.
    error_control : bool
        False: the solution of the discrete equations on the initial mesh
        (``solver.nodes`` per piece), without refinement, replay or closure checks
        between the nodes (``accuracy`` None; ``success`` says only that the plan
        converged there).  The mesh then depends on the phase's times alone, so J* is
        a smooth function of the end states: what a finite difference of J* and the
        outer optimization of :mod:`bip_opt.gait.optimize` need.
    fail_fast : bool
        Give up sooner: at most FAIL_FAST_INSERTED_STAGES smaller continuation steps, no
        fallback to the penalty (the outer optimization's trial points: a failure there
        shortens the step, and the closure treatment stays that of the start).
    end_state_hessian : bool
        Also the Hessian of J* with respect to the end states of a converged solution
        (:func:`end_state_hessian`, into ``PhaseResult.end_state_hessian``).
    keep_plan : bool
        Keep the converged plan, before the error control, in ``PhaseResult.plan``.
    resume : PlanState, optional
        The kept plan of an earlier solve of this phase: where it :meth:`~PlanState.serves`
        this solve (the same spec, configuration and continuation), the solve goes on
        from it (the error control, or none, and the Hessian) instead of solving the
        direct stage and the homotopy again; otherwise it is ignored.  Not with
        ``initial``.
    """
    args = (bip, cfg, spec, progress, chain, initial, error_control, fail_fast, end_state_hessian, keep_plan, resume)
    if blas_threads is None:
        return _solve_with_fallback(*args)
    with threadpool_limits(limits=blas_threads):
        return _solve_with_fallback(*args)


def end_state_hessian(problem: PhaseProblem, t, Y, p, scheme) -> np.ndarray:
    """d^2 J* / d(x0, x1)^2 of a solution (t, Y, p) of the phase's collocation equations.

    J*'s gradient with respect to the end states is (-w(t0), w(t1)) (../shared/notes);
    its derivatives are the costates' sensitivities to the boundary conditions
    (:func:`bip_opt.bvp.boundary_sensitivity`, the Newton Jacobian at the solution).

    Returns
    -------
    ndarray, shape (2 nx, 2 nx)
        Rows (dJ*/dx0, dJ*/dx1) = (-w(t0), w(t1)), columns (x0, x1), units of J* per
        unit of (q, p) squared.  Symmetric up to the discretization's accuracy (the
        Hessian of the discrete problem's value is symmetric; tests/test_optimize.py).
    """
    nx, ny = problem.nx, problem.ny
    dbc = np.zeros((ny, 2 * nx))
    dbc[:nx, :nx] = -np.eye(nx)
    if problem.terminal_gauge is None:
        dbc[nx:, nx:] = -np.eye(nx)
    else:  # P (y_b - x1) = 0, G w_b = 0
        P, _ = problem.terminal_gauge
        dbc[nx:nx + P.shape[0], nx:] = -P
    dy, _ = boundary_sensitivity(problem, t, Y, () if p is None else p, dbc, scheme)
    dw0, dw1 = dy[:, nx:, 0].T, dy[:, nx:, -1].T  # (nx, 2 nx): rows w, columns (x0, x1)
    return np.vstack([-dw0, dw1])


def _solve_with_fallback(bip, cfg, spec, progress, chain, initial, error_control=True,
                         fail_fast=False, hessian=False, keep_plan=False, resume=None) -> PhaseResult:
    """The phase with the configured closure; a double support whose exact closure fails
    is solved again with the paper's penalty (``closure_fallback`` says why).

    The exact closure's BVP is the harder one to start (docs/ocp.md): of the twelve
    one-change cases of benchmarks/bench_robustness.py, one fails from the direct stage
    while its penalty version converges.  The fallback's result is the penalized
    problem's, with its closure residual reported (mm, not 0.01 mm).
    """
    res = _solve_phase(bip, cfg, spec, progress, chain, initial, error_control,
                       adapt=FAIL_FAST_INSERTED_STAGES if fail_fast else MAX_INSERTED_STAGES, hessian=hessian,
                       keep_plan=keep_plan, resume=resume)
    if spec.kind != "dsp":
        return res
    res.closure = cfg.solver.closure
    if res.success or res.infeasible is not None or cfg.solver.closure != "exact" or fail_fast:
        return res  # certified infeasible: the penalty's contact rows and torque box are the same
    say = progress or (lambda msg: None)
    say(f"{spec.name}: the exact closure failed ({res.message[:120]}); solving with the paper's penalty")
    pen = replace(cfg, solver=replace(cfg.solver, closure="penalty"))
    again = _solve_phase(bip, pen, spec, progress, chain, initial if initial and initial.closure == "penalty" else None,
                         error_control, hessian=hessian, keep_plan=keep_plan)
    again.closure, again.closure_fallback = "penalty", res.message
    again.seconds += res.seconds
    if again.direct_nlp is None:  # the NLP of the exact closure's attempt (the penalty has none)
        again.direct_nlp = res.direct_nlp
    if res.infeasible is not None and not again.success:  # the exact problem's verdict stands
        again.direct_nlp = res.direct_nlp
        again.infeasible = res.infeasible
        again.message = res.message
    if res.solution == "direct NLP" and not again.success:  # the exact problem's NLP solution is the answer
        res.closure, res.closure_fallback = "exact", None
        res.message += f"; the penalty closure: {again.message[:200]}"
        res.seconds += again.seconds
        return res
    return again


@dataclass
class _PlanOutcome:
    stages: list
    success: bool
    paper_ok: bool
    message: str
    t: np.ndarray
    Y: np.ndarray
    params: StageParams | None
    failed: tuple | None  # (problem, BVPResult) of the stage that ended the plan
    p: np.ndarray | None = None  # the junctions' parameters
    inserted: int = 0  # smaller continuation steps inserted
    limited: bool = False  # a smaller step was refused at the cap ``adapt``


def _run_plan(problem: PhaseProblem, todo: list, t, Y, solver, name: str, say, adapt: int = MAX_INSERTED_STAGES,
              p0=None) -> _PlanOutcome:
    """Solve the stages of ``todo`` in turn from (t, Y) (junction parameters ``p0``),
    inserting at most ``adapt`` smaller steps on failure."""
    todo = list(todo)
    out = _PlanOutcome([], True, False, "converged", t, Y, None, None, p=p0)
    scheme = SCHEMES[solver.scheme]
    inserted = 0
    while todo:
        params = todo.pop(0)
        stage_problem = problem.with_params(params)
        # from the direct stage, a failing first stage is given up early (a smaller step follows)
        max_iter = NEWTON_MAX_ITER if out.params is not None else FIRST_STAGE_MAX_ITER
        res = solve_collocation(stage_problem, out.t, out.Y, tol=solver.newton_tol, max_iter=max_iter,
                                scheme=scheme, p0=out.p, xtol=NEWTON_XTOL)
        _record_stage(out, problem, stage_problem, params, res, name, say)
        if not res.success:
            between = intermediate_stage(out.params, params)
            if between is not None and inserted >= adapt:
                out.limited, between = True, None
            if between is not None:
                inserted += 1
                out.inserted = inserted
                say(f"{name}: smaller continuation step: kappa={between.kappa:g}, r_h={between.r_h:g}")
                todo[:0] = [between, params]
                continue
            rescued, note = _around_turning_point(problem, out, params, solver, scheme, name, say)
            if rescued is None:
                out.success = False
                out.message = (f"stage {params.label} (r_S={params.r_S:g}, r_h={params.r_h:g}, "
                               f"kappa={params.kappa:g}) did not converge: {res.message}{note}")
                out.failed = (stage_problem, res)
                return out
            res = rescued
        out.t, out.Y, out.params, out.p = res.t, res.y, params, res.p
        if params.kappa == 0.0 and params.r_S >= solver.paper_level:
            out.paper_ok = True
    return out


def _record_stage(out: _PlanOutcome, problem: PhaseProblem, stage_problem: PhaseProblem, params: StageParams, res,
                  name: str, say, how: str = "") -> None:
    """Append the Stage of the solve ``res`` of ``params`` to ``out`` and say its line."""
    closure = max_closure(problem.pieces, problem.breaks, res.t, res.y) if res.success else None
    out.stages.append(Stage(params.label, params.r_S, params.r_h, params.kappa, res.success, res.niter,
                            res.n_nodes, res.max_residual, res.seconds, res.message, closure,
                            [float(r) for r in res.residual_history],
                            dict(stage_problem.stats, linear_solve_seconds=res.linear_solve_seconds)))
    extra = f", closure {1e3 * closure:.3f} mm" if closure is not None else ""
    say(f"{name}: {params.label:8s} r_S={params.r_S:<8g} r_h={params.r_h:<8g} "
        f"kappa={params.kappa:<7g} {'ok' if res.success else 'FAILED'}{how} in {res.niter} Newton steps, "
        f"defect {res.max_residual:.1e}{extra}, {res.seconds:.1f} s")


def _around_turning_point(problem: PhaseProblem, out: _PlanOutcome, params: StageParams, solver, scheme, name: str,
                          say) -> tuple:
    """The stage ``params`` that natural continuation in kappa could not reach from the
    last converged stage ``out.params``: pseudo-arclength continuation in kappa
    (:func:`bip_opt.bvp.arclength`) on the same mesh, then Newton at ``params.kappa``
    from the path's point there, both recorded as stages of ``out`` ("arclength", then
    the stage's own label).  Only for a decrease of kappa at the same penalty factors
    and tracking reference: a turning point of the path in kappa (docs/ocp.md, "The
    homotopy plan").  Returns (converged BVPResult or None, a note for the message)."""
    prev = out.params
    if (prev is None or prev.tracking is None or params.r_S != prev.r_S or params.r_h != prev.r_h
            or not params.kappa < prev.kappa):
        return None, ""
    tracking = prev.tracking
    arc = arclength(lambda k: problem.with_params(replace(params, kappa=k, tracking=tracking)), out.t, out.Y,
                    out.p, prev.kappa, params.kappa, tol=solver.newton_tol, scheme=scheme,
                    max_steps=ARCLENGTH_MAX_STEPS)
    out.stages.append(Stage("arclength", params.r_S, params.r_h, params.kappa, arc.success, arc.newton_steps,
                            int(out.t.size), math.nan, arc.seconds, arc.message, None,
                            [float(k) for k in arc.lam_path]))
    say(f"{name}: arclength in kappa from {prev.kappa:g} towards {params.kappa:g}: {arc.message} "
        f"(kappa between {min(arc.lam_path):.4g} and {max(arc.lam_path):.4g}, {arc.newton_steps} Newton steps), "
        f"{arc.seconds:.1f} s")
    if not arc.success:
        return None, f"; arclength continuation from kappa={prev.kappa:g}: {arc.message}"
    stage_problem = problem.with_params(params)
    res = solve_collocation(stage_problem, out.t, arc.y, tol=solver.newton_tol, max_iter=NEWTON_MAX_ITER,
                            scheme=scheme, p0=arc.p, xtol=NEWTON_XTOL)
    _record_stage(out, problem, stage_problem, params, res, name, say, how=" from the arclength path")
    if not res.success:
        return None, f"; from the arclength path's point at kappa={params.kappa:g}: {res.message}"
    return res, ""


def neighbour_guess(initial: PhaseResult, breaks) -> tuple:
    """(t, Y) on this phase's pieces from a solved phase of another gait: each piece's
    nodes mapped in normalized time, values copied (Newton restores the end states)."""
    t_old = initial.t - initial.spec.t0
    parts_t, parts_y = [], []
    for k in range(len(breaks) - 1):
        sel = np.flatnonzero(initial.piece_index == k)
        a, b = initial.breaks[k], initial.breaks[k + 1]
        s = (t_old[sel] - a) / (b - a)
        tk = breaks[k] + s * (breaks[k + 1] - breaks[k])
        yk = initial.y[sel]
        tk[0] = breaks[k]
        tk[-1] = breaks[k + 1] if k == len(breaks) - 2 else np.nextafter(breaks[k + 1], -np.inf)
        parts_t.append(tk)
        parts_y.append(yk)
    return np.concatenate(parts_t), np.concatenate(parts_y).T


def resolve_phase(bip, cfg, spec: PhaseSpec, initial: PhaseResult, progress=None, chain=None,
                  error_control: bool = True, label: str = "warm", hessian: bool = False) -> PhaseResult:
    """Solve a phase from a solved phase of the same kind (another end state or gait):
    its nodes mapped onto this phase in normalized time, its junction multipliers, then
    the final stage only (no direct stage, no homotopy) and, with ``error_control``,
    the error control of :func:`solve_phase`.

    Without ``error_control`` the solution is that of the discrete collocation
    equations on ``initial``'s mesh (``accuracy`` None).

    There is no fallback: a failed solve is returned with ``success`` False (its
    ``y`` is ``initial``'s guess).  The caller decides (a smaller step, or
    :func:`solve_phase`).  ``hessian``: as ``end_state_hessian`` of :func:`solve_phase`.
    """
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    solver = cfg.solver
    if initial.spec.kind != spec.kind:
        raise ValueError(f"initial guess of a {initial.spec.kind} phase for a {spec.kind} phase")
    pieces, breaks, x0, x1 = _pieces_and_ends(bip, cfg, spec, chain)
    final = homotopy_plan(spec.kind, cfg.solver, None)[-1]
    t0, Y0 = neighbour_guess(initial, breaks)
    problem = PhaseProblem(pieces, breaks, x0, x1, final, landing=_landing(cfg, spec))
    p0 = initial.junction_params
    if p0 is not None and np.size(p0) != sum(problem.junction_params):
        p0 = None  # another closure treatment: other junction conditions
    todo = [replace(final, label=label)]
    out = _run_plan(problem, todo, t0, Y0, solver, spec.name, say, adapt=0, p0=p0)
    acc = None
    ok, msg = out.success, out.message
    if ok and error_control:
        ok, msg, acc = _accuracy(bip, problem, out, solver, spec.name, say)
    elif ok:
        msg = "converged on the fixed mesh (no error control)"
    hess = (end_state_hessian(problem.with_params(out.params), out.t, out.Y, out.p, SCHEMES[solver.scheme])
            if hessian and ok else None)
    t_abs, Yn, idx = _unstack(spec, breaks, out.t, out.Y)
    res = PhaseResult(spec, ok, out.paper_ok and ok, msg, out.stages, t_abs, Yn, idx, pieces, breaks,
                      out.params if out.params is not None else final, np.nan, np.nan, 0.0,
                      time.perf_counter() - t_start, acc, junction_params=out.p, end_state_hessian=hess)
    if spec.kind == "dsp":
        res.closure = cfg.solver.closure
    return res


def _solve_phase(bip, cfg, spec, progress, chain, initial=None, error_control=True,
                 adapt: int = MAX_INSERTED_STAGES, hessian: bool = False, keep_plan: bool = False,
                 resume: PlanState | None = None) -> PhaseResult:
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    solver = cfg.solver
    if resume is not None and initial is None and resume.serves(bip, spec, cfg, adapt):
        say(f"{spec.name}: the plan of an earlier solve of this phase ({resume.seconds:.1f} s), "
            + ("then the error control" if error_control else "on its mesh"))
        pieces, breaks, x0, x1 = _pieces_and_ends(bip, cfg, spec, chain)
        problem = PhaseProblem(pieces, breaks, x0, x1, resume.params, cache=copy.deepcopy(resume.cache),
                               landing=_landing(cfg, spec))
        # copies: the plan may serve again (in this process, with one worker)
        out = _PlanOutcome(list(resume.stages), True, True, "converged", resume.t.copy(), resume.Y.copy(),
                           resume.params, None, p=None if resume.p is None else np.array(resume.p),
                           inserted=resume.inserted, limited=resume.limited)
        res = _finish_phase(bip, cfg, spec, say, problem, out, resume.warm, error_control, hessian, None,
                            resume.seconds + time.perf_counter() - t_start, resume if keep_plan else None)
        res.resumed = True
        return res
    paper = solver.paper_level
    # solver.direct = "nlp": the NLP from the neighbour's NLP solution, then from scratch; then the
    # neighbour's indirect solution; then the polynomial direct stage and the homotopy
    nlp_mode = solver.direct == "nlp" and (spec.kind == "ssp" or solver.closure == "exact")
    nlp, verdict = None, None
    from_nlp = None  # the result from a converged NLP whose final stage failed: its solution is the answer then
    if initial is not None and nlp_mode and getattr(initial, "nlp_motion", None) is not None:
        say(f"{spec.name}: the direct NLP from a neighbouring gait's")
        res, nlp, verdict = _solve_from_nlp(bip, cfg, spec, say, chain, error_control, hessian, t_start,
                                            guess=initial.nlp_motion)
        if res is not None and (res.success or res.infeasible is not None):
            if res.success:
                res.message = "converged (from a neighbouring gait's direct NLP, no homotopy)"
            return res
        from_nlp = res
        say(f"{spec.name}: the NLP from the neighbour's did not converge ({nlp['message']}); from scratch")
    if nlp_mode:
        res, nlp, verdict = _solve_from_nlp(bip, cfg, spec, say, chain, error_control, hessian, t_start,
                                            verdict=verdict)
        if res is not None and (res.success or res.infeasible is not None):
            return res
        from_nlp = res if res is not None else from_nlp
        say(f"{spec.name}: the NLP start did not converge ({nlp['message']})")
    if initial is not None:
        say(f"{spec.name}: from the solution of a neighbouring gait")
        res = resolve_phase(bip, cfg, spec, initial, progress, chain, error_control, label="neighbour",
                            hessian=hessian)
        if res.success:
            res.message = "converged (from a neighbouring gait)"
            res.direct_nlp = nlp
            return res
        say(f"{spec.name}: the neighbour's solution did not converge; solving from the direct stage")
    pieces, breaks, x0, x1 = _pieces_and_ends(bip, cfg, spec, chain)
    nq = pieces[0].n
    t, switch = phase_mesh(breaks, solver.nodes)
    say(f"{spec.name}: direct warm start")
    ws = warm_start(bip, pieces, breaks, t, spec.start, spec.end, paper, heel_x=spec.heel_x)
    say(f"{spec.name}: warm start J = {ws.cost:.1f} in {ws.seconds:.1f} s"
        + (f" (largest control-set violation {ws.max_violation:.3g})" if ws.max_violation > 1e-6 else ""))
    x_ws = ws.x
    if spec.kind == "dsp" and solver.closure == "exact":
        x_ws = project_to_closure(pieces, breaks, t, ws.x)
    Y = np.concatenate([x_ws, ws.w], axis=1).T
    ref = CubicSpline(t, x_ws, axis=0)
    tracking = Tracking(ref, np.concatenate([np.full(nq, TRACK_ANGLE_UNIT**-2),
                                             np.full(nq, TRACK_MOMENTUM_UNIT**-2)]))
    todo = homotopy_plan(spec.kind, solver, tracking)
    problem = PhaseProblem(pieces, breaks, x0, x1, todo[0], landing=_landing(cfg, spec))
    out = _run_plan(problem, todo, t, Y, solver, spec.name, say, adapt)
    warm = (ws.cost, ws.objective, ws.seconds, ws.success, ws.nfev)
    plan = None
    if out.success and out.paper_ok and keep_plan:  # before the error control changes out and the cache
        plan = PlanState(plan_fingerprint(bip, spec, cfg), adapt, out.inserted, out.limited, tuple(out.stages),
                         out.t.copy(), out.Y.copy(), None if out.p is None else np.array(out.p), out.params,
                         copy.deepcopy(problem.cache), warm, time.perf_counter() - t_start)
    if not out.success:
        out.message += _binding_note(*out.failed, ws)
    res = _finish_phase(bip, cfg, spec, say, problem, out, warm, error_control, hessian,
                        replace(todo[-1], kappa=0.0, tracking=None), time.perf_counter() - t_start, plan)
    res.direct_nlp = nlp
    if not res.success:
        mark_infeasible(res, nlp)
    if not res.success and from_nlp is not None:
        return direct_solution(from_nlp, res)
    return res


def direct_solution(from_nlp: PhaseResult, failed: PhaseResult) -> PhaseResult:
    """The result of a phase whose NLP converged but whose indirect stage failed from every
    start: the NLP's own solution (``from_nlp``, the failed final stage's start: the NLP's
    states and mapped costates), marked ``solution = "direct NLP"``, not converged, with
    the indirect stage's failure (``failed``) in its message and stages."""
    from_nlp.success = False
    from_nlp.solution = "direct NLP"
    from_nlp.stages = list(from_nlp.stages) + list(failed.stages)
    from_nlp.seconds = max(from_nlp.seconds, failed.seconds)
    from_nlp.message = ("not converged: the direct NLP's own solution is written (a direct collocation on "
                        f"{from_nlp.direct_nlp['intervals']} intervals, not the maximum principle's); the "
                        f"indirect stage: {failed.message}")
    return from_nlp


def mark_infeasible(res: PhaseResult, nlp: dict | None) -> None:
    """A phase that no path solved, whose feasibility NLP certified (locally) that the
    contact rows and the torque box cannot all hold between its end states: its result
    says "infeasible", naming the rows left short (``res.infeasible``, the message)."""
    v = (nlp or {}).get("feasibility") or {}
    if v.get("verdict") != "infeasible" or res.success:
        return
    res.infeasible = v
    worst = "; ".join(f"{d['constraint']} short by up to {d['largest']:.3g} {d.get('unit', 'N')} at {d['points']} "
                      f"points ({d['first_s']:.3f}-{d['last_s']:.3f} s)" for d in v["violated"][:3])
    res.message = (f"infeasible (certified locally): {worst} (the least integral of the contact rows' and the torque "
                   f"box's shortfalls between these end states is {v['total_slack']:.3g} N s, a local minimum of "
                   f"the feasibility NLP); the solver: {res.message}")


def _solve_from_nlp(bip, cfg, spec, say, chain, error_control, hessian, t_start, guess=None, verdict=None):
    """(result or None, the NLP's figures, the feasibility verdict or None) of a phase
    started from the direct collocation
    NLP (:mod:`bip_opt.gait.nlp`): its states and mapped costates, then the final stage
    and the error control as :func:`resolve_phase` does (no homotopy).  When the final
    stage fails from it, the NLP is solved again on twice the intervals, up to
    ``solver.nlp_max_intervals``, and the final stage tried from that (``attempts``).

    ``guess``: a neighbouring gait's NLP solution, which starts IPOPT (the final stage is
    then labelled "neighbour").  When the NLP fails and the feasibility NLP certifies
    that the contact rows and the torque box cannot all hold, the result is that
    verdict (``infeasible``; its motion the feasibility problem's, the closest one) and
    nothing else is tried: no start of the same constraints can meet them.  ``verdict``:
    the (verdict, motion) of an earlier attempt at the same phase, used instead of
    solving the feasibility NLP again (it does not depend on the NLP's start)."""
    from .nlp import infeasibility, nlp_intervals, nlp_seed, solve_nlp

    pieces, breaks, _, _ = _pieces_and_ends(bip, cfg, spec, chain)
    ends = [(s.phase_q(spec.kind), s.phase_qdot(spec.kind)) for s in (spec.start, spec.end)]
    landing = _landing(cfg, spec)
    # from a neighbour: on its mesh (its NLP may have been refined), so that its multipliers fit
    intervals = cfg.solver.nlp_intervals if guess is None else max(cfg.solver.nlp_intervals, nlp_intervals(guess))
    nlp = solve_nlp(pieces, breaks, *ends, cfg.solver.paper_level, intervals=intervals, landing=landing, guess=guess)
    info = {"solver": "IPOPT (CasADi), Hermite-Simpson", "intervals": intervals,
            "start": "cubic" if guess is None else "neighbour",
            "success": nlp.success, "status": nlp.status, "iterations": nlp.iterations, "seconds": nlp.seconds,
            "cost": nlp.cost, "max_constraint_violation": nlp.max_constraint_violation, "message": nlp.status,
            "violated": list(nlp.violated), "attempts": []}
    if nlp.violated:
        worst = nlp.violated[0]
        info["message"] = (f"{nlp.status}: {worst['constraint']} violated by up to {worst['largest']:.3g} at "
                           f"{worst['points']} points ({worst['first_s']:.3f}-{worst['last_s']:.3f} s)")
    say(f"{spec.name}: direct NLP {nlp.status}, J = {nlp.cost:.1f} in {nlp.iterations} IPOPT iterations, "
        f"{nlp.seconds:.1f} s")
    if not nlp.success:  # can the contact rows and the torque box be met at all? (the elastic NLP)
        if verdict is None:
            verdict = infeasibility(pieces, breaks, *ends, cfg.solver.paper_level,
                                    intervals=cfg.solver.nlp_intervals, landing=landing, motion=True)
            say(f"{spec.name}: the feasibility NLP: {verdict[0]['verdict']} (least slack integral "
                f"{verdict[0]['total_slack']:.3g} N s)")
        v, closest = verdict
        info["feasibility"] = v
        if v["verdict"] != "infeasible":
            return None, info, verdict
        seed = nlp_seed(spec, pieces, closest, landing)
        final = homotopy_plan(spec.kind, cfg.solver, None)[-1]
        res = PhaseResult(spec, False, False, f"the direct NLP: {info['message']}", [], seed.t, seed.y, seed.piece_index, pieces,
                          seed.breaks, final, nlp.cost, nlp.cost, nlp.seconds, time.perf_counter() - t_start,
                          warm_converged=False, direct_nlp=info, solution="feasibility NLP")
        if spec.kind == "dsp":
            res.closure = cfg.solver.closure
        mark_infeasible(res, info)
        return res, info, verdict
    label = "from the NLP" if guess is None else "neighbour"
    while True:  # the final stage from the NLP's solution; if it fails, the NLP on a mesh twice as fine
        seed = nlp_seed(spec, pieces, nlp, landing)
        res = resolve_phase(bip, cfg, spec, seed, say, chain, error_control, label=label, hessian=hessian)
        info["attempts"].append({"intervals": intervals, "status": nlp.status, "iterations": nlp.iterations,
                                 "seconds": nlp.seconds, "cost": nlp.cost, "final_stage": bool(res.success)})
        if res.success or 2 * intervals > cfg.solver.nlp_max_intervals:
            break
        say(f"{spec.name}: the final stage failed from the NLP on {intervals} intervals; the NLP on {2 * intervals}")
        finer = solve_nlp(pieces, breaks, *ends, cfg.solver.paper_level, intervals=2 * intervals, landing=landing)
        say(f"{spec.name}: direct NLP {finer.status}, J = {finer.cost:.1f} in {finer.iterations} IPOPT iterations, "
            f"{finer.seconds:.1f} s")
        if not finer.success:
            info["attempts"].append({"intervals": 2 * intervals, "status": finer.status,
                                     "iterations": finer.iterations, "seconds": finer.seconds, "cost": finer.cost,
                                     "final_stage": None})
            break
        nlp, intervals = finer, 2 * intervals
        info.update(intervals=intervals, status=nlp.status, iterations=nlp.iterations, cost=nlp.cost,
                    max_constraint_violation=nlp.max_constraint_violation,
                    seconds=sum(a["seconds"] for a in info["attempts"]) + nlp.seconds)
    res.nlp_motion = nlp
    if not res.success:  # the NLP's own solution (not the failed Newton iterate), should it be the answer
        res.t, res.y, res.piece_index, res.breaks = seed.t, seed.y, seed.piece_index, seed.breaks
    res.warm_cost, res.warm_objective, res.warm_seconds = nlp.cost, nlp.cost, nlp.seconds
    res.warm_converged = nlp.success
    res.seconds = time.perf_counter() - t_start
    res.direct_nlp = info
    if res.success:
        res.message = "converged (from the direct NLP, no homotopy)"
    else:
        info["message"] = f"the final stage from its solution: {res.message[:200]}"
    return res, info, verdict


def _finish_phase(bip, cfg, spec, say, problem: PhaseProblem, out: _PlanOutcome, warm: tuple, error_control: bool,
                  hessian: bool, last_params, seconds_before: float, plan: PlanState | None = None) -> PhaseResult:
    """The PhaseResult of a solved plan ``out`` of ``problem``: the error control (or
    none), the end-state Hessian; ``last_params`` stand for the stage of a plan that
    converged none; ``seconds_before``: the plan's seconds."""
    t_start = time.perf_counter()
    solver = cfg.solver
    success, message = out.success, out.message
    acc = None
    if success and not out.paper_ok:
        success = False
        message = "the plan ended below the paper's penalty level"
    elif success and not error_control:
        message = "converged on the initial mesh (no error control)"
    elif success:
        success, message, acc = _accuracy(bip, problem, out, solver, spec.name, say)
    params = out.params if out.params is not None else last_params
    hess = None
    if hessian and success:
        hess = end_state_hessian(problem.with_params(params), out.t, out.Y, out.p, SCHEMES[solver.scheme])
    t_abs, Yn, idx = _unstack(spec, problem.breaks, out.t, out.Y)
    w_cost, w_objective, w_seconds, w_converged, w_evaluations = warm
    return PhaseResult(spec, success, out.paper_ok, message, out.stages, t_abs, Yn, idx, problem.pieces,
                       problem.breaks, params, w_cost, w_objective, w_seconds,
                       seconds_before + time.perf_counter() - t_start, acc, junction_params=out.p,
                       end_state_hessian=hess, warm_converged=w_converged, warm_evaluations=w_evaluations, plan=plan)


def project_to_closure(pieces, breaks, t, X, iterations: int = 4):
    """States on the closure manifold: at each node of a piece with a closure, the
    configuration moved (Gauss-Newton, least change) to C(q) = 0 and the velocity
    projected onto Phi v = 0, the momentum p = M v recomputed.

    The direct stage meets the closure only in the penalized sense (mm); with the exact
    closure the BVP's motion stays on C = dC/dt = 0, so its first stage starts there.

    Parameters
    ----------
    pieces, breaks : as in :class:`PhaseProblem`
    t : ndarray, shape (m,)
    X : ndarray, shape (m, 2 n)
        (q, p) at the nodes; not modified.

    Returns
    -------
    ndarray, shape (m, 2 n)
    """
    X = np.array(X, dtype=float)
    k_of = np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, len(pieces) - 1)
    for k, piece in enumerate(pieces):
        sel = np.flatnonzero(k_of == k)
        if not piece.nh or sel.size == 0:
            continue
        n = piece.n
        q, p = X[sel, :n], X[sel, n:]
        M = piece.kinematics(q)["M"]
        v = np.linalg.solve(M, p[..., None])[..., 0]
        for _ in range(iterations):
            C, Phi = piece.closure(q)
            q = q - np.einsum("kij,kj->ki", np.linalg.pinv(Phi), C)
        C, Phi = piece.closure(q)
        v = v - np.einsum("kij,kj->ki", np.linalg.pinv(Phi), np.einsum("kij,kj->ki", Phi, v))
        M = piece.kinematics(q)["M"]
        X[sel, :n], X[sel, n:] = q, np.einsum("kij,kj->ki", M, v)
    return X


def _accuracy(bip, problem: PhaseProblem, out: _PlanOutcome, solver, name: str, say):
    """Error control of the converged plan's solution (docs/ocp.md): refine the mesh until
    the continuous defect of every interval, states and costates, is <= ``solver.tol``;
    then replay the controls open loop (``replay.forward_drift``) and measure the
    closure between the nodes; while the drift exceeds ``solver.drift_tol_rad`` (or the
    closure 0.01 mm), divide the defect tolerance by ten and refine on.  Fails when
    the mesh limit ``solver.max_nodes`` comes first.

    Updates ``out`` (t, Y, p, stages); returns (success, message, accuracy dict).
    """
    scheme = SCHEMES[solver.scheme]
    final = problem.with_params(out.params)
    tol = solver.tol
    acc = {"scheme": solver.scheme, "order": scheme.order, "tol": solver.tol, "drift_tol_rad": solver.drift_tol_rad,
           "closure_tol_m": CLOSURE_TOL_M if final.pieces[-1].nc else None, "max_nodes": solver.max_nodes}
    while True:
        stage_problem = final.with_params(replace(out.params, label="refine"))

        def report(n_pass, nodes, niter, d):
            say(f"{name}: refine   mesh {nodes} nodes, {niter} Newton steps, defect states {d[0]:.1e} "
                f"costates {d[1]:.1e} (tol {tol:.0e})")

        res = solve_collocation(stage_problem, out.t, out.Y, tol=min(solver.newton_tol, 0.01 * tol),
                                max_iter=NEWTON_MAX_ITER, refine=True, mesh_tol=tol, max_nodes=solver.max_nodes,
                                max_refinements=60, scheme=scheme, p0=out.p, progress=report, xtol=NEWTON_XTOL)
        work = dict(stage_problem.stats, linear_solve_seconds=res.linear_solve_seconds)
        closure = max_closure(final.pieces, final.breaks, res.t, res.y) if res.success else None
        out.stages.append(Stage(f"refine {tol:.0e}", out.params.r_S, out.params.r_h, 0.0, res.success, res.niter,
                                res.n_nodes, res.max_residual, res.seconds, res.message, closure,
                                [float(r) for r in res.residual_history], work))
        acc["defect_tol_used"] = tol
        if not res.success:
            acc["converged"] = False
            return False, f"error control at defect tolerance {tol:.0e} did not converge: {res.message}", acc
        out.t, out.Y, out.p = res.t, res.y, res.p
        k_of = final.piece_of(res.t)
        acc["nodes_per_piece"] = [int(np.sum(k_of == k)) for k in range(len(final.pieces))]
        acc["max_defect_states"], acc["max_defect_costates"] = res.defect_by_group
        drift = forward_drift(bip, stage_problem, res.t, res.y, scheme)
        acc["forward_drift"] = drift
        dev = drift.get("max_angle_deviation_rad", np.inf)
        cl = between_closure(final, res.t, res.y, scheme) if final.pieces[-1].nc else None
        acc["max_closure_between_nodes_m"] = cl
        say(f"{name}: replay   drift {dev:.2e} rad (limit {solver.drift_tol_rad:g})"
            + (f", closure {1e3 * cl:.4f} mm between the nodes (limit {1e3 * CLOSURE_TOL_M:g})" if cl is not None else ""))
        if dev <= solver.drift_tol_rad and (cl is None or cl <= CLOSURE_TOL_M):
            acc["converged"] = True
            return True, "converged", acc
        if tol / 10 < MIN_DEFECT_TOL:
            acc["converged"] = False
            what = (f"the open-loop replay drifts {dev:.2e} rad (limit {solver.drift_tol_rad:g})"
                    if dev > solver.drift_tol_rad else f"the closure reaches {1e3 * cl:.4f} mm")
            return False, f"{what} with the defect at {tol:.0e}, the smallest tolerance tried", acc
        tol /= 10


def between_closure(problem: PhaseProblem, t, Y, scheme) -> float:
    """Largest closure residual (m) at the nodes and at the defect points of every interval
    of the solution's interpolant, over the pieces with a closure."""
    from ..bvp import DEFECT_POINTS

    sys = scheme(t, problem.ny, (), junction_intervals(t, problem.junction_times), problem.junction_params)
    pp = sys.interpolant(problem, Y)
    reg = np.flatnonzero(sys.regular)
    tau = np.concatenate([t, (t[reg, None] + DEFECT_POINTS[None, :] * sys.h[reg, None]).ravel()])
    return max_closure(problem.pieces, problem.breaks, tau, pp(tau))


def _binding_note(problem: PhaseProblem, res, ws) -> str:
    """What binds at the failed iterate, and what the direct stage could not meet."""
    parts = []
    if np.all(np.isfinite(res.y)):
        found = {}
        for k, piece in enumerate(problem.pieces):
            sel = np.flatnonzero(problem.piece_of(res.t) == k)
            for name, b in piece.binding(res.t[sel], res.y[:, sel].T, problem.params).items():
                e = found.setdefault(name, dict(b))
                e["nodes"] = max(e["nodes"], b["nodes"]) if e is not b else e["nodes"]
                e["slack"] = max(e["slack"], b["slack"])
        def rank(item):
            return (-item[1]["slack"], -item[1]["nodes"])
        items = sorted(found.items(), key=rank)[:4]
        if items:
            parts.append("binding at the last iterate: " + "; ".join(
                f"{n} ({'needs ' + format(b['slack'], '.3g') + ' N of slack, ' if b['slack'] > 0 else ''}"
                f"active at {b['nodes']} nodes, from t = {b['t']:.3f} s)" for n, b in items))
    if ws.violations:
        parts.append("the direct stage could not meet " + "; ".join(
            f"{n} (by {v:.3g} at t = {tt:.3f} s)" for n, v, tt in ws.violations[:3]))
    return (". " + ". ".join(parts)) if parts else ""


def _landing(cfg, spec) -> bool:
    """With the exact closure the foot lands flat and at rest at the heel-rocker switch."""
    return spec.kind == "dsp" and cfg.solver.closure == "exact"


def _dynamics(bip, kind):
    from ..constraints import Closure
    from ..dynamics import HamiltonianDynamics

    return HamiltonianDynamics(bip, kind, Closure(bip, 0.0, 3) if kind == "dsp" else None)


def _unstack(spec, breaks, t, Y):
    """Absolute times and per-node (x, w), each piece's nodes in turn (a switch node once
    per piece: the left copy t_s^- ends the piece before it, the right copy starts the next)."""
    k_of = np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, len(breaks) - 2)
    ts, ys, idx = [], [], []
    for k in range(len(breaks) - 1):
        sel = np.flatnonzero(k_of == k)
        if k + 1 < len(breaks) - 1 and not np.any(t == np.nextafter(breaks[k + 1], -np.inf)):
            sel = np.append(sel, sel[-1] + 1)  # a shared switch node (no junction copies yet)
        ts.append(spec.t0 + t[sel])
        ys.append(Y[:, sel].T)
        idx.append(np.full(sel.size, k))
    return np.concatenate(ts), np.concatenate(ys), np.concatenate(idx)
