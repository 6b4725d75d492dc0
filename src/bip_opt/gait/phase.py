"""Solving one phase: direct warm start, then the indirect BVP by homotopy.

The homotopy plan (docs/ocp.md) is a list of stages, each a sparse-Newton solve of
the PMP boundary value problem warm-started from the previous stage on the same
mesh:

1. ``free``: the extremal with the reaction rows of the pointwise QP relaxed and no
   state penalty, from the direct warm start's states and estimated costates;
2. ``contact``: the same with the unilateral, non-sliding reaction rows enforced;
3. ``track``: a tracking term 1/2 kappa |x - x_ws(t)|^2_W pulls the extremal towards
   the direct solution (kappa increasing), which clears the foot curve and respects
   the joint ranges;
4. ``penalty``: the state penalties switched on at the first level, then kappa
   lowered to zero, leaving the true penalized problem;
5. ``level``: the penalty factors r_S = r_h raised through the configured levels.

A stage that fails stops the plan; the phase is then reported as not converged,
with the last converged stage kept for inspection.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from ..bvp import solve_bvp_newton
from ..constraints import BellCurve
from ..model import BipModel
from ..ocp import PhaseBVP, Subphase, clearance_curves
from .. import warmstart as ws_mod
from .transitions import TransitionState

TRACK_KAPPAS_UP = (1e-4, 1e-3, 1e-2, 0.1, 1.0)
TRACK_KAPPAS_DOWN = (0.3, 0.1, 0.03, 0.01, 1e-3, 0.0)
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


def max_closure(pieces, Y) -> float | None:
    """Largest closure residual (m; the foot angle as the tip's displacement) over the mesh."""
    worst = None
    ny1 = pieces[0][0].ny
    for k, (sp, _) in enumerate(pieces):
        if sp.closure is None:
            continue
        cd = sp.closure.create_data()
        for j in range(Y.shape[1]):
            C = sp.closure.calc(cd, Y[k * ny1:k * ny1 + sp.n, j])
            c = np.abs(C[:2]).max()
            if sp.closure.nh == 3:
                c = max(c, abs(C[2]) * sp.bip.foot.sole_length)
            worst = c if worst is None else max(worst, c)
    return None if worst is None else float(worst)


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
        Mesh times (s, absolute).
    y : ndarray, shape (m, 4 nq)
        (x, w) at the mesh nodes of the last converged stage.
    pieces : list of (Subphase, duration)
    piece_index : ndarray of int, shape (m,)
    warm_cost : float
        J of the direct warm start.
    """

    spec: PhaseSpec
    success: bool
    paper_level_converged: bool
    message: str
    stages: list
    t: np.ndarray
    y: np.ndarray
    pieces: list
    piece_index: np.ndarray
    warm_cost: float
    warm_seconds: float
    r_S: float
    r_h: float
    seconds: float


def make_pieces(bip: BipModel, cfg: dict, spec: PhaseSpec):
    if spec.kind == "ssp":
        h = cfg["clearance"]["height_m"]
        curves = [BellCurve(spec.curve[0], spec.curve[1], h)] if (spec.curve and h > 0) else clearance_curves(cfg, bip)
        sp = Subphase(bip, "ssp", cfg, curves=curves, name=spec.name)
        return [(sp, spec.duration)]
    heel = Subphase(bip, "dsp", cfg, nh=2, heel_x=spec.heel_x, name=spec.name + ":heel")
    flat = Subphase(bip, "dsp", cfg, nh=3, heel_x=spec.heel_x, name=spec.name + ":flat")
    return [(heel, spec.heel_rocker), (flat, spec.duration - spec.heel_rocker)]


def _warm_start(bip, cfg, spec, pieces, r, n_nodes):
    if spec.kind == "ssp":
        w = ws_mod.ssp_warm_start(pieces[0][0], spec.start, spec.end, spec.duration, r_S=r, n_out=n_nodes)
        return [w]
    return list(ws_mod.dsp_warm_start(pieces[0][0], pieces[1][0], bip, spec.start, spec.end,
                                      spec.duration, spec.heel_rocker, spec.heel_x, r_S=r, n_out=n_nodes))


def solve_phase(bip: BipModel, cfg: dict, spec: PhaseSpec, progress=None) -> PhaseResult:
    """Solve one phase by the homotopy plan of the module docstring."""
    t_start = time.perf_counter()
    say = progress or (lambda msg: None)
    solver = cfg["solver"]
    levels = list(solver["penalty_levels"])
    paper = solver["paper_level"]
    n_nodes = solver["nodes"]
    pieces = make_pieces(bip, cfg, spec)
    say(f"{spec.name}: direct warm start")
    warms = _warm_start(bip, cfg, spec, pieces, paper, n_nodes)
    warm_cost = sum(w.cost for w in warms)
    warm_seconds = warms[0].seconds  # the DSP pieces share one direct solve and its time
    say(f"{spec.name}: warm start J = {warm_cost:.1f} in {warm_seconds:.1f} s")
    x0 = spec.start.phase_x(pieces[0][0].dyn)
    x1 = spec.end.phase_x(pieces[-1][0].dyn)
    prob = PhaseBVP(pieces, x0, x1)
    s = np.linspace(0.0, 1.0, n_nodes)
    Y = np.concatenate([np.concatenate([w.x, w.w], axis=1).T for w in warms], axis=0)
    refs = []
    for w, (_, T) in zip(warms, pieces):
        spl = CubicSpline(w.t / T - w.t[0] / T, w.x)
        refs.append(lambda ss, spl=spl: spl(ss).T)
    nq = pieces[0][0].n
    prob.set_tracking(refs, np.concatenate([np.full(nq, TRACK_ANGLE_UNIT**-2),
                                            np.full(nq, TRACK_MOMENTUM_UNIT**-2)]))
    saved_rows = [(sp.E_lo.copy(), sp.E_hi.copy()) for sp, _ in pieces]
    r_first = levels[0]
    r_h_fixed = paper if spec.kind == "dsp" else 0.0
    plan = [("free", 0.0, r_h_fixed, 0.0), ("contact", 0.0, r_h_fixed, 0.0)]
    plan += [("track", 0.0, r_h_fixed, k) for k in TRACK_KAPPAS_UP]
    plan += [("penalty", r_first, max(r_first, r_h_fixed), TRACK_KAPPAS_UP[-1])]
    plan += [("untrack", r_first, max(r_first, r_h_fixed), k) for k in TRACK_KAPPAS_DOWN]
    plan += [("level", r, max(r, r_h_fixed), 0.0) for r in levels[1:] if r > r_first]
    if spec.kind == "dsp":
        # beyond the paper's level only the closure factor grows (toward 0.01 mm)
        plan += [("closure", levels[-1], r, 0.0) for r in solver["closure_levels"] if r > levels[-1]]
    stages = []
    ok_s, ok_Y, ok_r = s, Y, (0.0, 0.0)
    paper_ok = False
    message = "converged"
    success = True
    for label, r_S, r_h, kappa in plan:
        for (sp, _), (lo, hi) in zip(pieces, saved_rows):
            if label == "free":
                sp.E_lo[:], sp.E_hi[:] = -np.inf, np.inf
            else:
                sp.E_lo[:], sp.E_hi[:] = lo, hi
        prob.r_S, prob.r_h, prob.kappa = r_S, r_h, kappa
        res = solve_bvp_newton(prob.fun, prob.jac, prob.bc, prob.bc_jac, ok_s, ok_Y,
                               tol=solver["tol"], max_iter=25)
        closure = max_closure(pieces, res.y) if res.success else None
        stages.append(Stage(label, r_S, r_h, kappa, res.success, res.niter, res.n_nodes,
                            res.max_residual, res.seconds, res.message, closure))
        extra = f", closure {1e3 * closure:.3f} mm" if closure is not None else ""
        say(f"{spec.name}: {label:8s} r_S={r_S:<8g} r_h={r_h:<8g} kappa={kappa:<7g} "
            f"{'ok' if res.success else 'FAILED'} in {res.niter} Newton steps, "
            f"defect {res.max_residual:.1e}{extra}, {res.seconds:.1f} s")
        if not res.success and label == "free":
            # the relaxed extremal is only a stepping stone: try the contact stage directly
            say(f"{spec.name}: free stage failed; trying the contact stage from the warm start")
            continue
        if not res.success:
            success = False
            message = f"stage {label} (r_S={r_S:g}, r_h={r_h:g}, kappa={kappa:g}) did not converge: {res.message}"
            break
        ok_s, ok_Y, ok_r = res.t, res.y, (r_S, r_h)
        if kappa == 0.0 and label in ("untrack", "level", "closure") and r_S >= paper:
            paper_ok = True
    for (sp, _), (lo, hi) in zip(pieces, saved_rows):
        sp.E_lo[:], sp.E_hi[:] = lo, hi
    prob.kappa = 0.0
    if success and not paper_ok:
        success = False
        message = "the plan ended below the paper's penalty level"
    t_abs, Yn, idx = _unstack(spec, pieces, ok_s, ok_Y)
    out = PhaseResult(spec, success, paper_ok, message, stages, t_abs, Yn, pieces, idx, warm_cost,
                      warm_seconds, ok_r[0], ok_r[1], time.perf_counter() - t_start)
    return out


def _unstack(spec, pieces, s, Y):
    """Absolute times and per-node (x, w) of the stacked pieces (the switch node once per piece)."""
    ny1 = pieces[0][0].ny
    ts, ys, idx = [], [], []
    t0 = spec.t0
    for k, (_, T) in enumerate(pieces):
        ts.append(t0 + s * T)
        ys.append(Y[k * ny1:(k + 1) * ny1].T)
        idx.append(np.full(s.size, k))
        t0 += T
    return np.concatenate(ts), np.concatenate(ys), np.concatenate(idx)
