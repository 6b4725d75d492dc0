"""Newton on a real phase: the cyclic single support of the shipped configuration
(about 3 s).  The exact node Jacobian at nodes of the solution against central
differences, and quadratic convergence seen in the residual history."""

import numpy as np
import pytest

from bip_opt.bvp import solve_collocation
from bip_opt.gait.config import load_config
from bip_opt.gait.phase import solve_phase
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.model import BipModel
from bip_opt.pmp import PhaseProblem


@pytest.fixture(scope="module")
def solved(bip):
    cfg = load_config()
    spec = cyclic_step_specs(bip, cfg)[1]
    res = solve_phase(bip, cfg, spec)
    assert res.success, res.message
    return cfg, spec, res


def test_node_jacobian_at_the_solution(solved, rng):
    """At random nodes of the converged cyclic SSP where a central-difference step of
    every component leaves the QP's active set and the penalties' activity unchanged
    (away from their switches, where the error-controlled mesh puts nodes on purpose),
    the exact Jacobian agrees with the differences to 1e-6 relative (their own error is
    ~1e-9, test_pmp.py)."""
    _, spec, res = solved
    piece = res.pieces[0]
    t = res.t - spec.t0
    ev = piece.evaluate(t, res.y, res.params, jac=True)
    act = piece.activity(t, res.y, res.params)
    checked = 0
    for j in rng.permutation(t.size):
        y = res.y[j:j + 1]
        J_fd = np.zeros((piece.ny, piece.ny))
        smooth = True
        for k in range(piece.ny):
            h = 1e-6 * (1 + abs(y[0, k]))
            yp, ym = y.copy(), y.copy()
            yp[0, k] += h
            ym[0, k] -= h
            ep = piece.evaluate(t[j:j + 1], yp, res.params)
            em = piece.evaluate(t[j:j + 1], ym, res.params)
            same = [np.array_equal(piece.activity(t[j:j + 1], yy, res.params), act[j:j + 1]) for yy in (yp, ym)]
            if not all(same):
                smooth = False
                break
            J_fd[:, k] = (ep.ydot[0] - em.ydot[0]) / (2 * h)
        if not smooth:
            continue
        err = np.abs(J_fd - ev.jac[j]).max() / np.abs(ev.jac[j]).max()
        assert err < 1e-6, (j, err)
        checked += 1
        if checked == 8:
            break
    assert checked >= 5


def test_newton_converges_quadratically(solved, rng):
    """From the solution on its error-controlled mesh with the costates perturbed by
    1 %, Newton converges in a few steps, and the observed order of its last steps, p = log(r_k+1 / r_k) / log(r_k / r_k-1), is at least 1.8 (a
    linearly converging iteration has p = 1; measured 7)."""
    from bip_opt.gait.phase import SCHEMES

    cfg, spec, res = solved
    piece = res.pieces[0]
    t = res.t - spec.t0
    Y = res.y.T.copy()
    nx = piece.nx
    problem = PhaseProblem(res.pieces, res.breaks, Y[:nx, 0], Y[:nx, -1], res.params)
    Y[nx:] *= 1 + 1e-2 * rng.normal(size=Y[nx:].shape)
    out = solve_collocation(problem, t, Y, tol=1e-7, max_iter=10, scheme=SCHEMES[cfg.solver.scheme])
    assert out.success, out.message
    assert out.niter <= 6
    hist = np.array(out.residual_history)
    assert hist.size >= 3, hist
    a, b, c = hist[-3:]  # the last steps, down to the tolerance (1e-7 relative, above round-off)
    order = np.log(c / b) / np.log(b / a)
    assert order >= 1.8, (hist, order)


def test_continuation_from_a_neighbouring_gait(solved, bip):
    """A phase of a nearby gait (0.8 m/s) started from the solution of the default one
    converges in one stage (then the error control), to the solution the full plan finds
    from scratch: both meshes meet the defect tolerance 1e-3, so J agrees to ~1e-4."""
    from bip_opt.gait.report import analyse

    _, _, res = solved
    cfg = load_config(overrides={"gait": {"speed_m_s": 0.8}})
    spec = cyclic_step_specs(bip, cfg)[1]
    near = solve_phase(bip, cfg, spec, initial=res)
    assert near.success and near.message.startswith("converged (from a neighbouring gait)")
    assert [s.label for s in near.stages][0] == "neighbour"
    scratch = solve_phase(bip, cfg, spec)
    assert scratch.success
    a, b = analyse(bip, cfg, near).entry, analyse(bip, cfg, scratch).entry
    assert a["cost"] == pytest.approx(b["cost"], rel=1e-4)
    assert a["energy_J"] == pytest.approx(b["energy_J"], rel=1e-3)


def test_a_kept_plan_goes_on_as_the_solve_from_scratch(solved, bip, tmp_path):
    """``keep_plan`` keeps the converged plan (direct stage and homotopy) before the error
    control; ``resume`` goes on from it.  The error control from a fixed-mesh solve's plan
    gives the error-controlled solve from scratch to the bit, and a fixed-mesh solve from
    an error-controlled solve's plan the fixed-mesh solve (no stage solved again).  A plan
    serves only the same robot file, spec and configuration, and the same continuation
    (the same cap of smaller steps, or one the plan did not reach); one that does not
    serve is ignored."""
    from dataclasses import replace

    from bip_opt.gait import phase

    cfg, spec, scratch = solved
    fixed = solve_phase(bip, cfg, spec, error_control=False, end_state_hessian=True, keep_plan=True)
    assert fixed.success and fixed.plan is not None and not fixed.resumed
    assert solve_phase(bip, cfg, spec, error_control=False).plan is None  # kept only when asked
    fine = solve_phase(bip, cfg, spec, resume=fixed.plan)
    assert fine.resumed and fine.success and fine.message == scratch.message
    assert np.array_equal(fine.t, scratch.t) and np.array_equal(fine.y, scratch.y)
    assert [s.label for s in fine.stages] == [s.label for s in scratch.stages]
    assert fine.accuracy["nodes_per_piece"] == scratch.accuracy["nodes_per_piece"]

    kept = solve_phase(bip, cfg, spec, keep_plan=True, end_state_hessian=True)
    back = solve_phase(bip, cfg, spec, error_control=False, end_state_hessian=True, resume=kept.plan)
    assert back.resumed and back.message == fixed.message
    assert np.array_equal(back.y, fixed.y) and np.array_equal(back.end_state_hessian, fixed.end_state_hessian)
    assert len(back.stages) == len(fixed.stages)  # the plan's own, none solved again

    plan = fixed.plan
    assert plan.serves(bip, spec, cfg, phase.MAX_INSERTED_STAGES) and plan.inserted == 0 and not plan.limited
    assert plan.serves(bip, spec, cfg, phase.FAIL_FAST_INSERTED_STAGES)  # a cap it did not reach
    capped = replace(plan, limited=True)
    assert capped.serves(bip, spec, cfg, plan.adapt) and not capped.serves(bip, spec, cfg, plan.adapt + 1)
    other = load_config(overrides={"weights": {"joint_unit_deg": cfg.weights.joint_unit_deg * 1.001}})
    assert not plan.serves(bip, spec, other, plan.adapt)
    assert not plan.serves(bip, replace(spec, duration=spec.duration * 1.001), cfg, plan.adapt)
    robot = tmp_path / "robot.urdf"  # another robot file, even with the same bytes
    robot.write_bytes(bip.urdf_path.read_bytes())
    assert not plan.serves(BipModel(robot), spec, cfg, plan.adapt)
    ignored = solve_phase(bip, cfg, spec, error_control=False, resume=replace(plan, fingerprint="another"))
    assert not ignored.resumed and np.array_equal(ignored.y, fixed.y)


def test_exact_closure_failure_falls_back_to_the_penalty(bip, monkeypatch):
    """A double support whose exact-closure plan fails is solved again with the paper's
    penalty, and the result says so; a single support is never re-solved."""
    from dataclasses import replace

    from bip_opt.gait import phase

    cfg = load_config()
    calls, adapts = [], []

    def fake(bip_, cfg_, spec, progress, chain, initial=None, error_control=True, adapt=phase.MAX_INSERTED_STAGES,
             hessian=False, keep_plan=False, resume=None, nlp_piece_intervals=None):
        calls.append(cfg_.solver.closure)
        adapts.append(adapt)
        ok = cfg_.solver.closure == "penalty" or spec.kind == "ssp"
        return phase.PhaseResult(spec, ok, ok, "converged" if ok else "stage track failed: test", [], np.zeros(1),
                                 np.zeros((1, 1)), np.zeros(1, int), [], np.zeros(2), None, 0.0, 0.0, 0.0, 1.0)

    from bip_opt.gait.phase import solve as solve_module  # the solve of one closure treatment, replaced

    monkeypatch.setattr(solve_module, "solve_configured", fake)
    dsp, ssp = cyclic_step_specs(bip, cfg)
    res = solve_phase(bip, cfg, dsp)
    assert calls == ["exact", "penalty"]
    assert res.success and res.closure == "penalty" and res.closure_fallback == "stage track failed: test"
    assert res.seconds == 2.0
    calls.clear()
    assert not solve_phase(bip, cfg, ssp).closure_fallback and calls == ["exact"]
    calls.clear()
    pen = replace(cfg, solver=replace(cfg.solver, closure="penalty"))
    res = solve_phase(bip, pen, dsp)
    assert calls == ["penalty"] and res.closure == "penalty" and res.closure_fallback is None
    # fail_fast (the outer optimization's trial points): no fallback, fewer smaller steps
    calls.clear()
    adapts.clear()
    res = solve_phase(bip, cfg, dsp, fail_fast=True)
    assert calls == ["exact"] and not res.success and res.closure == "exact" and res.closure_fallback is None
    assert adapts == [phase.FAIL_FAST_INSERTED_STAGES]


def _solution_problem(solved):
    _, spec, res = solved
    t = res.t - spec.t0
    Y = res.y.T.copy()
    nx = res.pieces[0].nx
    return PhaseProblem(res.pieces, res.breaks, Y[:nx, 0], Y[:nx, -1], res.params), t, Y


def test_segmented_replay(solved, bip):
    """The replay in segments of bounded amplification (replay.segmented_drift).  With no
    limit on the growth it is the open-loop replay: one segment, the same drift to 1e-9
    rad (the integrators' tolerance 1e-10, on a differently stacked system).  Its
    amplification is the growth of an angle error: each angle of the start state
    perturbed by 1e-5 rad and replayed open loop (replay.forward_drift, a separate
    integration) grows to amplification x 1e-5 within 2 %.  With a limit of 2 the replay
    restarts more often than once (the phase amplifies about 28x) and drifts less."""
    from bip_opt.gait.phase import SCHEMES
    from bip_opt.gait.replay import forward_drift, segmented_drift

    cfg, _, res = solved
    scheme = SCHEMES[cfg.solver.scheme]
    problem, t, Y = _solution_problem(solved)
    n = res.pieces[0].n
    open_loop = forward_drift(bip, problem, t, Y, scheme)["max_angle_deviation_rad"]
    whole = segmented_drift(bip, problem, t, Y, scheme, gain_limit=np.inf)
    assert whole["segments"] == 1
    assert whole["max_angle_deviation_rad"] == pytest.approx(open_loop, abs=1e-9)
    delta = 1e-5
    grown = []
    for k in range(n):
        Yp = Y.copy()
        Yp[k, 0] += delta
        grown.append(forward_drift(bip, problem, t, Yp, scheme)["max_angle_deviation_rad"] / delta)
    assert whole["amplification"][0] == pytest.approx(max(grown), rel=2e-2)
    assert whole["amplification"][0] > 20  # measured 28
    short = segmented_drift(bip, problem, t, Y, scheme, gain_limit=2.0)
    assert short["segments"] >= 3
    assert short["max_angle_deviation_rad"] < open_loop
    assert short["amplification"] == pytest.approx(whole["amplification"], rel=1e-6)


def test_the_tolerance_ladder_ends_in_the_segmented_replay(solved, bip, monkeypatch):
    """Where the error control can tighten no further and only the open-loop drift is
    too large, the last solution that met its tolerance is checked in segments: the
    phase converges exactly when that drift is within the limit, keeps the open loop's
    drift beside it, and a failure names both.  Forced on the default cyclic single
    support by a smallest tolerance of 1e-3 (no tightening) and two drift limits below
    its open-loop drift: one above its segmented drift (converged) and one below it (not)."""
    from dataclasses import replace as dc_replace

    from bip_opt.gait.phase import SCHEMES, accuracy
    from bip_opt.gait.phase.result import PlanOutcome
    from bip_opt.gait.replay import forward_drift, segmented_drift

    cfg, _, res = solved
    problem, t, Y = _solution_problem(solved)
    scheme = SCHEMES[cfg.solver.scheme]
    open_loop = forward_drift(bip, problem, t, Y, scheme)["max_angle_deviation_rad"]
    segmented = segmented_drift(bip, problem, t, Y, scheme)["max_angle_deviation_rad"]
    assert segmented < open_loop  # measured 2.5e-7 against 3.3e-7 rad (2 segments)
    monkeypatch.setattr(accuracy, "MIN_DEFECT_TOL", cfg.solver.tol)
    for limit, converges in ((0.5 * (segmented + open_loop), True), (0.5 * segmented, False)):
        solver = dc_replace(cfg.solver, drift_tol_rad=limit)
        out = PlanOutcome([], True, True, "converged", t.copy(), Y.copy(), res.params, None)
        ok, message, acc = accuracy.check_accuracy(bip, problem, out, solver, "cyclic_ssp", lambda s: None)
        drift = acc["forward_drift"]
        assert drift["max_angle_deviation_rad"] == pytest.approx(open_loop, rel=1e-9)  # the open loop, kept
        assert drift["check"] == "segments"
        assert drift["segmented"]["max_angle_deviation_rad"] == pytest.approx(segmented, rel=1e-9)
        assert ok is converges and acc["converged"] is converges, message
        assert acc["defect_tol_used"] == cfg.solver.tol
        if not converges:
            assert "open-loop replay drifts" in message and "in segments" in message, message


def test_a_failed_tightening_ends_in_the_segmented_replay(solved, bip, monkeypatch):
    """The other end of the ladder: the tightened tolerance's pass fails (a stand-in for
    Newton's round-off floor: the second solve_collocation reports failure).  The last
    solution that met its tolerance, the first pass's, is checked in segments: converged
    with a drift limit between its segmented and open-loop drifts, its tolerance and mesh
    those of the first pass, the failed pass kept in the stages."""
    import types
    from dataclasses import replace as dc_replace

    from bip_opt.gait.phase import SCHEMES, accuracy
    from bip_opt.gait.phase.result import PlanOutcome
    from bip_opt.gait.replay import forward_drift, segmented_drift

    cfg, _, res = solved
    problem, t, Y = _solution_problem(solved)
    scheme = SCHEMES[cfg.solver.scheme]
    open_loop = forward_drift(bip, problem, t, Y, scheme)["max_angle_deviation_rad"]
    segmented = segmented_drift(bip, problem, t, Y, scheme)["max_angle_deviation_rad"]
    real, calls = accuracy.solve_collocation, []

    def failing_second(*args, **kw):
        out = real(*args, **kw)
        calls.append(out.n_nodes)
        if len(calls) == 2:
            return types.SimpleNamespace(**{**vars(out), "success": False, "message": "stand-in failure"})
        return out

    monkeypatch.setattr(accuracy, "solve_collocation", failing_second)
    solver = dc_replace(cfg.solver, drift_tol_rad=0.5 * (segmented + open_loop))
    out = PlanOutcome([], True, True, "converged", t.copy(), Y.copy(), res.params, None)
    ok, message, acc = accuracy.check_accuracy(bip, problem, out, solver, "cyclic_ssp", lambda s: None)
    assert len(calls) == 2 and ok, message
    assert acc["defect_tol_used"] == cfg.solver.tol and acc["forward_drift"]["check"] == "segments"
    assert sum(acc["nodes_per_piece"]) == calls[0] == out.t.size
    assert [s.success for s in out.stages] == [True, False]
    assert out.stages[1].label == f"refine {cfg.solver.tol / 10:.0e}"
