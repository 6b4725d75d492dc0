"""What a phase solve returns: the stages solved (:class:`Stage`), the
:class:`PhaseResult`, the converged plan kept for a later solve (:class:`PlanState`), and
the outcome of running a plan (:class:`PlanOutcome`).
"""

from __future__ import annotations

import hashlib
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...bvp import interval_index
from ...model import BipModel
from ...pmp import StageParams
from .spec import PhaseSpec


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
    #: error control of the final solution (check_accuracy): scheme, tolerances, nodes per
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


def unstack(spec, breaks, t, Y):
    """Absolute times and per-node (x, w), each piece's nodes in turn (a switch node once
    per piece: the left copy t_s^- ends the piece before it, the right copy starts the next)."""
    k_of = interval_index(breaks, t)
    ts, ys, idx = [], [], []
    for k in range(len(breaks) - 1):
        sel = np.flatnonzero(k_of == k)
        if k + 1 < len(breaks) - 1 and not np.any(t == np.nextafter(breaks[k + 1], -np.inf)):
            sel = np.append(sel, sel[-1] + 1)  # a shared switch node (no junction copies yet)
        ts.append(spec.t0 + t[sel])
        ys.append(Y[:, sel].T)
        idx.append(np.full(sel.size, k))
    return np.concatenate(ts), np.concatenate(ys), np.concatenate(idx)


@dataclass
class PlanOutcome:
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
