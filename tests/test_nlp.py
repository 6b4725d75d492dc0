"""The direct collocation NLP (bip_opt.gait.nlp): its expressions against the numpy
kernels of the indirect stage, its costate mapping, and the single support solved from it."""

from __future__ import annotations

import numpy as np
import pytest

from bip_opt.errors import ConfigError
from bip_opt.gait.config import load_config
from bip_opt.gait.nlp import (PieceExpressions, costates_from_multipliers, hamiltonian_costates, nlp_seed, solve_nlp,
                               solve_ssp_nlp)
from bip_opt.gait.phase import homotopy_plan, make_pieces, resolve_phase
from bip_opt.gait.sequence import cyclic_step_specs


@pytest.fixture(scope="module")
def ssp(bip):
    cfg = load_config()
    spec = cyclic_step_specs(bip, cfg)[1]
    return cfg, spec, make_pieces(bip, cfg, spec)[0][0]


def test_the_expressions_are_the_kernels_of_the_indirect_stage(ssp, rng):
    """Dynamics (Lagrange form) and the stance foot's reactions, CasADi against pmp.Piece,
    at random states, rates and accelerations."""
    cfg, spec, piece = ssp
    ex = PieceExpressions(piece, cfg.solver.paper_level)
    K = 6
    q = spec.start.phase_q("ssp") + 0.3 * rng.standard_normal((K, piece.n))
    v, a = rng.standard_normal((K, piece.n)), 3.0 * rng.standard_normal((K, piece.n))
    tau = 50.0 * rng.standard_normal((K, 6))
    kin = piece.kinematics(q)
    Q = piece.generalized_force(kin, v, a) - tau @ piece.B_act.T
    assert np.abs(np.array(ex.dynamics.map(K)(q.T, v.T, a.T, tau.T)).T - Q).max() <= 1e-10 * np.abs(Q).max()
    r0, dr_da, _ = piece.reaction_terms(kin, v)
    r = r0 + np.einsum("kri,ki->kr", dr_da, a)
    assert np.abs(np.array(ex.reactions.map(K)(q.T, v.T, a.T, tau.T)).T - r).max() <= 1e-10 * np.abs(r).max()


@pytest.fixture(scope="module")
def dsp(bip):
    cfg = load_config()
    spec = cyclic_step_specs(bip, cfg)[0]
    pieces, breaks = make_pieces(bip, cfg, spec)
    return cfg, spec, pieces, breaks


def test_the_double_support_expressions_are_the_kernels(dsp, rng):
    """Heel rocker and foot flat: dynamics with Phi^T lambda, the rear foot's reactions, the
    closure and its acceleration, against pmp.Piece."""
    cfg, spec, pieces, _ = dsp
    K = 5
    for pc in pieces:
        ex = PieceExpressions(pc, cfg.solver.paper_level)
        q = spec.start.phase_q("dsp") + 0.2 * rng.standard_normal((K, pc.n))
        v, a = rng.standard_normal((K, pc.n)), 3.0 * rng.standard_normal((K, pc.n))
        u = 40.0 * rng.standard_normal((K, pc.nu))
        kin = pc.kinematics(q)
        C, Phi = pc.closure(q)
        Q = pc.generalized_force(kin, v, a) - u[:, :6] @ pc.B_act.T - np.einsum("kji,kj->ki", Phi, u[:, 6:])
        assert np.abs(np.array(ex.dynamics.map(K)(q.T, v.T, a.T, u.T)).T - Q).max() <= 1e-10 * np.abs(Q).max()
        r0, dr_da, _ = pc.reaction_terms(kin, v)
        r = r0 + np.einsum("kri,ki->kr", dr_da, a) - u[:, 6:8]
        assert np.abs(np.array(ex.reactions.map(K)(q.T, v.T, a.T, u.T)).T - r).max() <= 1e-10 * np.abs(r).max()
        assert np.abs(np.array(ex.closure.map(K)(q.T)).T - C).max() <= 1e-12
        st = pc.node_data(np.concatenate([q, np.einsum("kij,kj->ki", kin.M, v), np.zeros((K, 2 * pc.n))], axis=1))
        c_const, dc_da, _ = pc.closure_acceleration_terms(st, v)
        cdd = c_const + np.einsum("kri,ki->kr", dc_da, a)
        got = np.array(ex.closure_acceleration.map(K)(q.T, v.T, a.T)).T
        assert np.abs(got - cdd).max() <= 1e-10 * np.abs(cdd).max()


def test_the_mapped_costates_give_the_nlps_controls(bip, ssp, dsp):
    """Maximum principle against KKT: at the NLP's midpoints, the pointwise QP of the
    indirect stage, fed the NLP's states and mapped costates, returns the NLP's torques
    and front-foot forces (the costates are right up to the closure's gauge, which does
    not move the controls)."""
    cfg = ssp[0]
    cases = [([ssp[2]], [0.0, ssp[1].duration], ssp[1]), (dsp[2], dsp[3], dsp[1])]
    for pieces, breaks, spec in cases:
        ends = [(s.phase_q(spec.kind), s.phase_qdot(spec.kind)) for s in (spec.start, spec.end)]
        res = solve_nlp(pieces, breaks, *ends, cfg.solver.paper_level, intervals=20)
        assert res.success, res.status
        params = homotopy_plan(spec.kind, cfg.solver, None)[-1]
        for k, ((t_mid, w), pc) in enumerate(zip(costates_from_multipliers(pieces, res), pieces)):
            sel = np.flatnonzero(res.piece_index == k)[1::2]
            q, v = res.q[sel], res.v[sel]
            Y = np.concatenate([q, np.einsum("kij,kj->ki", pc.kinematics(q).M, v), w], axis=1)
            u = pc.evaluate(t_mid, Y, params).u
            assert np.abs(u[:, :6] - res.tau[sel]).max() < 1e-5 * cfg.limits.torque_Nm
            if pc.nh:
                assert np.abs(u[:, 6:] - res.lam[k][1::2]).max() < 1e-5 * np.abs(res.lam[k]).max()


def test_the_double_support_from_the_nlp_needs_no_homotopy(bip, dsp):
    """The exact-closure double support: IPOPT on 20 intervals, then its costates in the
    indirect stage's gauge with the landing multipliers (align_gauge): the final stage
    converges at once, to costates and multipliers the seed already had."""
    cfg, spec, pieces, breaks = dsp
    ends = [(s.phase_q("dsp"), s.phase_qdot("dsp")) for s in (spec.start, spec.end)]
    res = solve_nlp(pieces, breaks, *ends, cfg.solver.paper_level, intervals=20)
    assert res.success and res.iterations < 100, (res.status, res.iterations)
    for k, pc in enumerate(pieces):  # the closure held at the acceleration level, from the start
        C = pc.closure(res.q[res.piece_index == k])[0]
        assert np.abs(C).max() < 1e-4
    seed = nlp_seed(spec, pieces, res)
    out = resolve_phase(bip, cfg, spec, seed, label="from the NLP")
    assert out.success, out.message
    assert out.stages[0].label == "from the NLP" and out.stages[0].niter <= 5
    from bip_opt.gait.report import analyse

    J = analyse(bip, cfg, out).augmented_cost
    print(f"J: NLP {res.cost:.3f}, indirect {J:.3f} ({(res.cost - J) / J:+.2e})")
    assert abs(res.cost - J) <= 1e-3 * J
    n2 = 2 * pieces[0].n
    scale = np.abs(out.y[:, n2:]).max(axis=0)
    for k in range(2):
        a, b = seed.piece_index == k, out.piece_index == k
        w = np.stack([np.interp(seed.t[a], out.t[b], out.y[b, n2 + j]) for j in range(n2)], axis=1)
        err = np.abs(seed.y[a, n2:] - w) / scale
        print(f"piece {k}: aligned costates within {err.max():.2e} (median {np.median(err):.1e})")
        assert np.median(err) < 5e-3 and err.max() < 0.1
    assert np.allclose(seed.junction_params, out.junction_params, rtol=0.05)


def test_the_costates_transform_as_covectors(ssp, rng):
    """w = (w_q, w_p) is the gradient of a function phi(q, p); the gradient of
    phi(q, M(q) v) in (q, v), by central differences, maps back to w."""
    _, spec, piece = ssp
    n = piece.n
    q = spec.start.phase_q("ssp")[None] + 0.2 * rng.standard_normal((1, n))
    v = rng.standard_normal((1, n))
    w = rng.standard_normal(2 * n)

    def phi(qq, vv):  # linear in (q, p): its gradient is w
        p = piece.kinematics(qq[None]).M[0] @ vv
        return w[:n] @ qq + w[n:] @ p

    h = 1e-6
    lam = np.zeros(2 * n)
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = h
        x = np.concatenate([q[0], v[0]])
        lam[i] = (phi(*np.split(x + e, 2)) - phi(*np.split(x - e, 2))) / (2 * h)
    back = hamiltonian_costates(piece, q, v, lam[None, :n], lam[None, n:])[0]
    assert np.abs(back - w).max() < 1e-7 * np.abs(w).max()


def test_the_single_support_from_the_nlp_needs_no_homotopy(bip, ssp):
    """The default cyclic single support: IPOPT converges on 20 intervals; from its states
    and mapped costates the final stage converges at once (no tracking stage), to the
    indirect solution, which the NLP's J and costates approach."""
    cfg, spec, piece = ssp
    ends = [(s.phase_q("ssp"), s.phase_qdot("ssp")) for s in (spec.start, spec.end)]
    res = solve_ssp_nlp(piece, spec.duration, *ends, cfg.solver.paper_level, intervals=20)
    assert res.success and res.status == "Solve_Succeeded", res.status
    assert res.max_constraint_violation < 1e-6
    assert np.all(np.abs(res.tau) <= cfg.limits.torque_Nm + 1e-6)
    assert np.all(res.reactions[0][:, 1:] >= cfg.gait.min_normal_force_N - 1e-6)  # both sole ends loaded
    out = resolve_phase(bip, cfg, spec, nlp_seed(spec, [piece], res), label="from the NLP")
    assert out.success, out.message
    assert out.stages[0].label == "from the NLP" and out.stages[0].niter <= 5
    assert not any(s.label.startswith("track") for s in out.stages)
    from bip_opt.gait.report import analyse

    J = analyse(bip, cfg, out).augmented_cost
    print(f"J: NLP {res.cost:.3f}, indirect {J:.3f} ({(res.cost - J) / J:+.2e})")
    assert abs(res.cost - J) <= 1e-3 * J  # the discretization error of 20 intervals
    ((t_mid, w_mid),) = costates_from_multipliers([piece], res)
    ti = out.t - spec.t0
    n2 = 2 * piece.n
    w_ind = np.stack([np.interp(t_mid, ti, out.y[:, n2 + j]) for j in range(n2)], axis=1)
    err = np.abs(w_mid - w_ind) / np.abs(out.y[:, n2:]).max(axis=0)
    print(f"costates: max {err.max():.3f}, median {np.median(err):.1e} of each component's largest value")
    assert np.median(err) < 2e-3 and err.max() < 0.2


def test_the_direct_key_is_validated():
    assert load_config().solver.direct == "polynomial"
    with pytest.raises(ConfigError, match="solver.direct"):
        load_config(overrides={"solver": {"direct": "ipopt"}})
    with pytest.raises(ConfigError, match="solver.nlp_intervals"):
        load_config(overrides={"solver": {"nlp_intervals": 1}})
    with pytest.raises(ConfigError, match=r"solver.nlp_max_intervals.* = 10.*solver.nlp_intervals = 20"):
        load_config(overrides={"solver": {"nlp_max_intervals": 10}})


def test_solve_phase_with_the_nlp_start_records_it(bip, ssp):
    """solver.direct = "nlp": the phase solver starts from the NLP and says so in its
    result and in the summary entry."""
    from bip_opt.gait.phase import solve_phase
    from bip_opt.gait.report import analyse

    _, spec, _ = ssp
    cfg = load_config(overrides={"solver": {"direct": "nlp"}})
    res = solve_phase(bip, cfg, spec)
    assert res.success and "from the direct NLP" in res.message, res.message
    entry = analyse(bip, cfg, res).entry
    nlp = entry["direct_nlp"]
    assert nlp["status"] == "Solve_Succeeded" and nlp["intervals"] == 20 and nlp["iterations"] > 0
    assert entry["converged"] and entry["warm_start_cost"] == nlp["cost"]


def test_a_gait_that_cannot_be_walked_is_certified_and_named(bip):
    """The feasibility NLP (contact rows and torque box with slacks, their sum minimized):
    the default cyclic double support is feasible; at V = 0.875 m/s, L = 0.45 m (a point
    of the gait map that no solver path converges at) the front foot's tip would have
    to pull on the ground just after the foot lands flat."""
    from bip_opt.gait.nlp import infeasibility

    verdicts = {}
    for V, L in ((0.75, 0.5), (0.875, 0.45)):
        cfg = load_config(overrides={"gait": {"speed_m_s": V, "step_length_m": L}})
        spec = cyclic_step_specs(bip, cfg)[0]
        pieces, breaks = make_pieces(bip, cfg, spec)
        ends = [(s.phase_q("dsp"), s.phase_qdot("dsp")) for s in (spec.start, spec.end)]
        verdicts[V] = infeasibility(pieces, breaks, *ends, cfg.solver.paper_level)
    assert verdicts[0.75]["verdict"] == "feasible" and verdicts[0.75]["violated"] == []
    v = verdicts[0.875]
    assert v["verdict"] == "infeasible" and v["status"] == "Solve_Succeeded", v
    worst = v["violated"][0]
    print(worst)
    assert worst["constraint"] == "N_B6 >= N_min (front tip)" and worst["unit"] == "N" and worst["largest"] > 50.0
    assert cfg.gait.heel_rocker_s <= worst["first_s"] < 0.1  # right after the landing at the switch


def test_an_infeasible_phase_is_said_so_in_its_result_and_row():
    """mark_infeasible: a phase no path solved, with the certificate, says "infeasible" and
    names the rows; the sweep's row is then "infeasible", not "not converged"."""
    from types import SimpleNamespace

    from bip_opt.gait.phase import mark_infeasible

    verdict = {"verdict": "infeasible", "total_slack": 219.0, "violated": [
        {"constraint": "N_B6 >= N_min (front tip)", "largest": 210.1, "points": 4, "first_s": 0.053, "last_s": 0.073}]}
    res = SimpleNamespace(success=False, message="stage track did not converge", infeasible=None)
    mark_infeasible(res, {"feasibility": verdict})
    assert res.infeasible is verdict
    assert res.message.startswith("infeasible (certified locally): N_B6 >= N_min (front tip) short by up to 210 N "
                                  "at 4 points")
    solved = SimpleNamespace(success=True, message="converged", infeasible=None)
    mark_infeasible(solved, {"feasibility": verdict})
    assert solved.infeasible is None  # a solved phase is never called infeasible
    unsure = SimpleNamespace(success=False, message="m", infeasible=None)
    mark_infeasible(unsure, {"feasibility": dict(verdict, verdict="unknown")})
    assert unsure.infeasible is None and unsure.message == "m"


def test_a_certified_phase_makes_the_row_certified_infeasible():
    """sweep.point_row: a phase with the certificate makes the point "certified infeasible",
    distinct from "infeasible" (out of reach before solving) and from "not converged"."""
    from bip_opt.gait.sweep import CERTIFIED, Point, point_row

    def entry(name, converged, infeasible=False):
        return {"name": name, "converged": converged, "infeasible": infeasible, "message": "m", "energy_J": 1.0,
                "cost": 1.0, "max_abs_torque_Nm": [1.0], "max_tangential_ratio": {"a": 0.1},
                "max_closure_residual_m": None, "start": "scratch", "newton_iterations": 1, "solve_seconds": 1.0}

    p = Point("V0.875_L0.45_k0.25", 0.875, 0.45, 0.25, None, None)
    rows = {}
    for label, dsp in (("certified", entry("cyclic_dsp", False, True)), ("plain", entry("cyclic_dsp", False)),
                       ("solved", entry("cyclic_dsp", True))):
        out = {"phases": [{"entry": dsp}, {"entry": entry("cyclic_ssp", True)}], "seconds": 1.0}
        rows[label] = point_row(p, out, (None, None), 104.81, 9.81)["status"]
    assert rows == {"certified": CERTIFIED, "plain": "not converged", "solved": "converged"}
    assert CERTIFIED != "infeasible"


def test_the_rows_and_the_running_cost_are_the_kernels(ssp, dsp, rng):
    """The contact rows (E r, then the front foot's A_c u, the flat foot's tip row in N) and the
    running cost 1/2 u^T D u + r_S / 2 |psi_S|^2, penalties active, against pmp.Piece."""
    cfg = ssp[0]
    r_S = cfg.solver.paper_level
    K = 6
    exercised = []
    for pc, spec in [(ssp[2], ssp[1])] + [(pc, dsp[1]) for pc in dsp[2]]:
        ex = PieceExpressions(pc, r_S)
        q = spec.start.phase_q(spec.kind) + 1.0 * rng.standard_normal((K, pc.n))  # joint ranges violated
        v, a = rng.standard_normal((K, pc.n)), 3.0 * rng.standard_normal((K, pc.n))
        u = 60.0 * rng.standard_normal((K, pc.nu))
        kin = pc.kinematics(q)
        r0, dr_da, _ = pc.reaction_terms(kin, v)
        r = r0 + np.einsum("kri,ki->kr", dr_da, a)
        if pc.nh:
            r = r - u[:, 6:8]
        rows = [r @ pc.E.T]
        if pc.A_c.size:
            front = u @ pc.A_c.T
            if pc.nh == 3:  # the tip row bounds lambda_3 = ell N_B6: in N in the NLP
                front[:, -1] /= pc.ell
            rows.append(front)
        want = np.concatenate(rows, axis=1)
        got = np.array(ex.rows.map(K)(q.T, v.T, a.T, u.T)).T
        assert np.abs(got - want).max() <= 1e-10 * np.abs(want).max()
        pen = sum(0.5 * f * (vv * vv).sum(axis=1) for f, vv, _ in pc.penalty_terms(kin, r_S, 0.0))
        L = 0.5 * (u * u * pc.D).sum(axis=1) + pen
        exercised.append(bool(np.any(pen > 0)))
        got_L = np.array(ex.running_cost.map(K)(q.T, v.T, a.T, u.T)).ravel()
        assert np.abs(got_L - L).max() <= 1e-10 * np.abs(L).max()
    assert all(exercised), exercised  # the penalties are active at some of the points of every piece


#: the LQ problem's start: the bound u >= -1 is active on [0, t_s], t_s = 0.31
LQ_X0 = 0.9


def _lq_with_a_switching_bound():
    """min int_0^1 (u^2 + x^2)/2 dt, dx/dt = u, x(0) = x0, x(1) = 0, u >= -1.

    The bound holds on [0, t_s] (u = -1, x = x0 - t), then u = w, x = c sinh(1 - t) with
    u and x continuous at t_s: c cosh(1 - t_s) = 1, c sinh(1 - t_s) = x0 - t_s.  The
    costate (H = w u - L maximized, dw/dt = -dH/dx = x): w = -c cosh(1 - t) after t_s,
    and before it w(t) = -1 - int_t^t_s x ds.  Convex, so these conditions are the optimum.
    """
    from scipy.optimize import brentq

    t_s = brentq(lambda s: np.tanh(1.0 - s) - (LQ_X0 - s), 1e-6, LQ_X0)
    c = 1.0 / np.cosh(1.0 - t_s)

    def w(t):
        t = np.asarray(t, dtype=float)
        before = -1.0 - (LQ_X0 * (t_s - t) - 0.5 * (t_s**2 - t**2))
        return np.where(t <= t_s, before, -c * np.cosh(1.0 - t))

    return t_s, w


@pytest.mark.parametrize("N", [20, 40, 80])
def test_the_quadrature_rows_multipliers_are_the_costate_on_an_lq_problem_with_a_switching_bound(N):
    """The covector mapping behind costates_from_multipliers, on the transcription itself
    (nlp.hermite_simpson, the Simpson weights, IPOPT's sign): the multipliers of the
    quadrature rows against the analytic costate at the midpoints, second order away from
    the bound's switch (not a mesh point), and within 1e-2 h at the intervals near it."""
    import casadi as ca

    from bip_opt.gait.nlp import hermite_simpson, simpson_weights

    t_s, w_exact = _lq_with_a_switching_bound()
    assert 0.2 < t_s < 0.8  # the bound is active on a real arc
    K, h = 2 * N + 1, 1.0 / N
    X, U = ca.MX.sym("X", 1, K), ca.MX.sym("U", 1, K)
    J = ca.mtimes(0.5 * (X**2 + U**2), ca.DM(simpson_weights(K) * h / 6.0))
    g = hermite_simpson(X, U, h)
    lbx = np.concatenate([np.r_[LQ_X0, np.full(K - 2, -np.inf), 0.0], np.full(K, -1.0)])
    ubx = np.concatenate([np.r_[LQ_X0, np.full(K - 2, np.inf), 0.0], np.full(K, np.inf)])
    solver = ca.nlpsol("lq", "ipopt", {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": J, "g": g},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-12})
    sol = solver(x0=np.zeros(2 * K), lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
    assert solver.stats()["success"]
    lam = np.array(sol["lam_g"]).ravel().reshape(N, 2)[:, 1]  # per interval: interpolation, quadrature row
    t_mid = (np.arange(N) + 0.5) * h
    err = np.abs(lam - w_exact(t_mid))
    far = np.abs(t_mid - t_s) > 1.5 * h
    # measured: 1.4e-4, 5.6e-6, 7.7e-6 at N = 20, 40, 80 (|w| <= 1.3; the opposite sign would be off by 2 |w|)
    assert err[far].max() <= 5e-4 * (20 / N) ** 2
    assert err.max() <= 1e-2 * h  # the intervals near the switch: the costate's kink
    u = np.array(sol["x"]).ravel()[K:]
    assert np.all(u[: 2 * int(0.8 * t_s / h)] <= -1.0 + 1e-6)  # the bound is active before t_s ...
    assert np.all(u[int(2 * (t_s / h + 1.5)):] > -1.0 + 1e-4)  # ... and not after it


@pytest.fixture(scope="module")
def neighbour_pair(bip):
    """Both phases of the cyclic step at the default gait (V = 0.75 m/s) and at V = 0.875
    m/s, the NLP start; the second solved from the first (continuation) and from scratch."""
    from bip_opt.gait.phase import solve_phase
    from bip_opt.gait.sweep import build_point, seed_of, solve_from_neighbour, user_settings

    settings = user_settings(load_config(overrides={"solver": {"direct": "nlp"}}))
    a, b = (build_point(bip, settings, V, 0.5, 0.25) for V in (0.75, 0.875))
    out = {}
    for sa, sb in zip(a.specs, b.specs):
        seed = solve_phase(bip, a.cfg, sa)
        out[sb.kind] = (seed, solve_from_neighbour(bip, b.cfg, sb, seed_of(seed)), solve_phase(bip, b.cfg, sb), b.cfg)
    return out


@pytest.mark.parametrize("kind", ["dsp", "ssp"])
def test_continuation_in_the_gait_starts_the_nlp_from_the_neighbours_and_lands_where_scratch_does(
        neighbour_pair, bip, kind):
    """A phase of a neighbouring gait (one grid step in V) started from the neighbour's NLP
    solution and multipliers: converged from it (the sweep's "neighbour" start), with no
    homotopy, to the J of the solve from scratch within the error control's accuracy."""
    from bip_opt.gait.report import analyse

    seed, cont, scratch, cfg = neighbour_pair[kind]
    assert seed.success and seed.nlp_motion is not None
    assert scratch.success and cont.result.success, (scratch.message, cont.result.message)
    assert cont.start == "neighbour"
    assert cont.result.direct_nlp["start"] == "neighbour" and cont.result.direct_nlp["success"]
    assert "neighbouring gait's direct NLP" in cont.result.message
    J_cont, J_scratch = (analyse(bip, cfg, r).entry["cost"] for r in (cont.result, scratch))
    assert abs(J_cont - J_scratch) <= 1e-3 * abs(J_scratch)


def test_a_seed_keeps_its_nlp_solution_through_the_continuation_file(neighbour_pair, tmp_path):
    """continuation.npz keeps the NLP's motion and IPOPT's multipliers (seed_arrays), and the
    seed read back starts a neighbour's NLP as the seed in memory does."""
    from bip_opt.gait.sweep import seed_arrays, seed_from_arrays, seed_of

    for kind in ("dsp", "ssp"):
        seed = seed_of(neighbour_pair[kind][0])
        np.savez(tmp_path / f"{kind}.npz", **seed_arrays(seed))
        with np.load(tmp_path / f"{kind}.npz", allow_pickle=False) as z:
            back = seed_from_arrays(seed.spec, z).nlp_motion
        m = seed.nlp_motion
        for name in ("t", "q", "v", "a", "tau", "piece_index", "lam_x", "lam_g"):
            assert np.array_equal(getattr(back, name), getattr(m, name)), name
        assert len(back.lam) == len(m.lam) and all(np.array_equal(x, y) for x, y in zip(back.lam, m.lam))


def test_a_final_stage_that_fails_from_the_nlp_is_tried_again_from_a_finer_nlp(bip):
    """V = 0.75 m/s, L = 0.45 m: from the 20-interval NLP the exact closure's final stage
    fails (a line search, measured); from the NLP on 40 intervals it converges, with no
    homotopy and no penalty fallback, and the attempts are recorded."""
    from bip_opt.gait.phase import solve_phase

    cfg = load_config(overrides={"gait": {"step_length_m": 0.45}, "solver": {"direct": "nlp"}})
    spec = cyclic_step_specs(bip, cfg)[0]
    res = solve_phase(bip, cfg, spec)
    assert res.success and res.closure == "exact" and res.closure_fallback is None, res.message
    att = res.direct_nlp["attempts"]
    assert [a["intervals"] for a in att] == [20, 40]
    assert [a["final_stage"] for a in att] == [False, True]
    assert res.direct_nlp["intervals"] == 40 and res.nlp_motion is not None
    assert "no homotopy" in res.message and res.accuracy["max_defect_states"] <= cfg.solver.tol


def test_a_converged_nlp_whose_indirect_stage_fails_is_written_marked_direct(bip):
    """The NLP converges, the indirect stage does not (here: a mesh limit, 45 nodes, that its
    error control cannot meet, from the NLP and from the polynomial start alike): the phase
    is not converged, and its motion is the NLP's own, marked "direct NLP" in the result
    and the summary entry."""
    from bip_opt.gait.phase import solve_phase
    from bip_opt.gait.report import analyse

    cfg = load_config(overrides={"solver": {"direct": "nlp", "max_nodes": 45}})
    spec = cyclic_step_specs(bip, cfg)[1]
    res = solve_phase(bip, cfg, spec)
    assert not res.success and res.solution == "direct NLP", res.message
    assert res.direct_nlp["success"] and "the direct NLP's own solution is written" in res.message
    n = res.pieces[0].n
    assert np.array_equal(res.y[:, :n], res.nlp_motion.q)  # the NLP's states at its points
    assert np.allclose(res.t - spec.t0, res.nlp_motion.t)
    entry = analyse(bip, cfg, res).entry
    assert entry["solution"] == "direct NLP" and entry["converged"] is False
