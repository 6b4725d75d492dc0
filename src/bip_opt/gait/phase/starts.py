"""Starts of the indirect stage other than the polynomial one: a solved phase of another
gait (:func:`resolve_phase`), and the direct NLP (:func:`solve_from_nlp`: its solution and
mapped costates, a finer NLP when the final stage fails from it, the feasibility verdict
when it fails, its own solution when every indirect start fails).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ...pmp import PhaseProblem
from .finish import finish
from .plan import homotopy_plan, run_plan
from .result import PhaseResult
from .spec import PhaseSpec, lands_flat, pieces_and_ends
from ...errors import ArgumentError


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
        raise ArgumentError(f"initial guess of a {initial.spec.kind} phase for a {spec.kind} phase")
    pieces, breaks, x0, x1 = pieces_and_ends(bip, cfg, spec, chain)
    final = homotopy_plan(spec.kind, cfg.solver, None)[-1]
    t0, Y0 = neighbour_guess(initial, breaks)
    problem = PhaseProblem(pieces, breaks, x0, x1, final, landing=lands_flat(cfg, spec))
    p0 = initial.junction_params
    if p0 is not None and np.size(p0) != sum(problem.junction_params):
        p0 = None  # another closure treatment: other junction conditions
    todo = [replace(final, label=label)]
    out = run_plan(problem, todo, t0, Y0, solver, spec.name, say, adapt=0, p0=p0)
    res = finish(bip, cfg, spec, problem, out, say, error_control=error_control, hessian=hessian,
                 seconds_before=time.perf_counter() - t_start, last_params=final)
    if spec.kind == "dsp":
        res.closure = cfg.solver.closure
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


def _say_nlp(say, spec, nlp) -> None:
    say(f"{spec.name}: direct NLP {nlp.status}, J = {nlp.cost:.1f} in {nlp.iterations} IPOPT iterations, "
        f"{nlp.seconds:.1f} s")


def _mesh(intervals) -> dict:
    """``intervals`` of a summary entry (their total), with ``piece_intervals`` where they were
    given per piece."""
    if np.isscalar(intervals):
        return {"intervals": int(intervals)}
    return {"intervals": int(sum(intervals)), "piece_intervals": [int(n) for n in intervals]}


def _attempt(nlp, intervals, final_stage: bool | None) -> dict:
    """An entry of ``direct_nlp.attempts``: an NLP tried and whether the final stage converged
    from it (None: not tried, the NLP failed)."""
    return {**_mesh(intervals), "status": nlp.status, "iterations": nlp.iterations, "seconds": nlp.seconds,
            "cost": nlp.cost, "final_stage": final_stage}


#: IPOPT's iteration limit of the direct NLP (solve_nlp's default), and over obstacles: their
#: stiffer penalty (docs/gait.md, "Obstacles") took 808 iterations on the cyclic single support
#: over a box at 20 intervals, where 500 stopped it (benchmarks/results/obstacles.json)
NLP_MAX_ITER = 500
NLP_MAX_ITER_OBSTACLES = 3000

def solve_from_nlp(bip, cfg, spec, say, chain, error_control, hessian, t_start, guess=None, verdict=None,
                   piece_intervals=None):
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
    solving the feasibility NLP again (it does not depend on the NLP's start).
    ``piece_intervals``: the NLP's intervals per piece instead of ``solver.nlp_intervals``
    shared by the pieces' durations (a finer NLP doubles each)."""
    from ..nlp import infeasibility, nlp_seed, solve_nlp

    pieces, breaks, _, _ = pieces_and_ends(bip, cfg, spec, chain)
    ends = [(s.phase_q(spec.kind), s.phase_qdot(spec.kind)) for s in (spec.start, spec.end)]
    landing = lands_flat(cfg, spec)
    # from a neighbour too on the configured mesh: a neighbour's refined NLP would otherwise pass its
    # finer mesh on to every later point (the neighbour's multipliers start IPOPT where the sizes fit)
    intervals = cfg.solver.nlp_intervals if piece_intervals is None else tuple(int(n) for n in piece_intervals)
    max_iter = NLP_MAX_ITER_OBSTACLES if spec.obstacles else NLP_MAX_ITER
    nlp = solve_nlp(pieces, breaks, *ends, cfg.solver.paper_level, intervals=intervals, landing=landing, guess=guess,
                    max_iter=max_iter)
    info = {"solver": "IPOPT (CasADi), Hermite-Simpson", **_mesh(intervals),
            "start": "cubic" if guess is None else "neighbour",
            "success": nlp.success, "status": nlp.status, "iterations": nlp.iterations, "seconds": nlp.seconds,
            "cost": nlp.cost, "max_constraint_violation": nlp.max_constraint_violation, "message": nlp.status,
            "violated": list(nlp.violated), "attempts": []}
    if nlp.violated:
        worst = nlp.violated[0]
        info["message"] = (f"{nlp.status}: {worst['constraint']} violated by up to {worst['largest']:.3g} at "
                           f"{worst['points']} points ({worst['first_s']:.3f}-{worst['last_s']:.3f} s)")
    _say_nlp(say, spec, nlp)
    if not nlp.success:  # can the contact rows and the torque box be met at all? (the elastic NLP)
        if verdict is None:
            verdict = infeasibility(pieces, breaks, *ends, cfg.solver.paper_level, intervals=intervals,
                                    landing=landing, motion=True)
            say(f"{spec.name}: the feasibility NLP: {verdict[0]['verdict']} (least slack integral "
                f"{verdict[0]['total_slack']:.3g} N s)")
        v, closest = verdict
        info["feasibility"] = v
        if v["verdict"] != "infeasible":
            return None, info, verdict
        seed = nlp_seed(spec, pieces, closest, landing)
        final = homotopy_plan(spec.kind, cfg.solver, None)[-1]
        res = PhaseResult(spec=spec, success=False, paper_level_converged=False,
                          message=f"the direct NLP: {info['message']}", stages=[], t=seed.t, y=seed.y,
                          piece_index=seed.piece_index, pieces=pieces, breaks=seed.breaks, params=final,
                          warm_cost=nlp.cost, warm_objective=nlp.cost, warm_seconds=nlp.seconds,
                          seconds=time.perf_counter() - t_start, warm_converged=False, direct_nlp=info,
                          solution="feasibility NLP")
        if spec.kind == "dsp":
            res.closure = cfg.solver.closure
        mark_infeasible(res, info)
        return res, info, verdict
    label = "from the NLP" if guess is None else "neighbour"
    while True:  # the final stage from the NLP's solution; if it fails, the NLP on a mesh twice as fine
        seed = nlp_seed(spec, pieces, nlp, landing)
        res = resolve_phase(bip, cfg, spec, seed, say, chain, error_control, label=label, hessian=hessian)
        info["attempts"].append(_attempt(nlp, intervals, bool(res.success)))
        twice = 2 * intervals if np.isscalar(intervals) else tuple(2 * n for n in intervals)
        if res.success or np.sum(twice) > cfg.solver.nlp_max_intervals:
            break
        say(f"{spec.name}: the final stage failed from the NLP on {_mesh(intervals)['intervals']} intervals; "
            f"the NLP on {_mesh(twice)['intervals']}")
        finer = solve_nlp(pieces, breaks, *ends, cfg.solver.paper_level, intervals=twice, landing=landing,
                          max_iter=max_iter)
        _say_nlp(say, spec, finer)
        if not finer.success:
            info["attempts"].append(_attempt(finer, twice, None))
            break
        nlp, intervals = finer, twice
        info.update(**_mesh(intervals), status=nlp.status, iterations=nlp.iterations, cost=nlp.cost,
                    max_constraint_violation=nlp.max_constraint_violation)
    info["seconds"] = sum(a["seconds"] for a in info["attempts"])  # every NLP tried
    res.nlp_motion = nlp
    if not res.success:  # the NLP's own solution (not the failed Newton iterate), should it be the answer
        res.t, res.y, res.piece_index, res.breaks = seed.t, seed.y, seed.piece_index, seed.breaks
    res.warm_cost, res.warm_objective, res.warm_seconds = nlp.cost, nlp.cost, info["seconds"]
    res.warm_converged = nlp.success
    res.seconds = time.perf_counter() - t_start
    res.direct_nlp = info
    if res.success:
        res.message = "converged (from the direct NLP, no homotopy)"
    else:
        info["message"] = f"the final stage from its solution: {res.message[:200]}"
    return res, info, verdict
