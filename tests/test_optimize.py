"""Optimized transition states (docs/ocp.md, "Optimized transitions"): the costate
gradient of the total criterion and its Hessian from the costates' sensitivities against
central differences on fixed meshes, the periodicity of an optimized cycle, its TOML
loaded back, the bounds' errors, and the trust-region Newton search on stand-ins."""

import dataclasses
import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from bip_opt.errors import ConfigError
from bip_opt.gait import optimize as O
from bip_opt.gait.config import Optimize, load_config, with_values
from bip_opt.gait.report import PhaseOutcome
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.gait.transitions import TransitionState, swap_legs

CLI = [sys.executable, "-m", "bip_opt.cli"]


def test_costate_gradient_and_hessian_match_central_differences_on_a_short_mesh(bip):
    """dJ*/dz from the costates (w(t1) dx1/dz - w(t0) dx0/dz over both phases) against
    (J*(z + h) - J*(z - h)) / 2h, and the Hessian from the costates' sensitivities
    (TransitionProblem.hessian) against the central difference of that gradient, both
    phases solved on fixed 21-node meshes (the double support with the penalty closure,
    as the optimization solves it); each phase's end-state Hessian is symmetric."""
    cfg = load_config(overrides={"solver": {"nodes": 21, "closure": "penalty"}})
    params = O.free_parameters(cfg, O.CYCLIC_SECTIONS)
    problem = O.TransitionProblem(bip, cfg, params, cyclic_step_specs, workers=2)
    v0 = O.current_values(cfg, params)
    base = problem.evaluate(v0, error_control=False, hessian=True)
    assert base.success, base.message
    assert len(base.end_state_hessians) == 2
    for Hx in base.end_state_hessians:
        assert np.abs(Hx - Hx.T).max() <= SYMMETRY_TOL * np.abs(Hx).max()
    g = base.grad * problem.span
    Hz = base.hess * np.outer(problem.span, problem.span)
    h = 1e-3
    names = ("toe_off.hip_x_m", "heel_touch.trunk_angle_deg")
    z = problem.to_z(v0)
    points = [v0]
    for name in names:
        for sign in (1.0, -1.0):
            zz = z.copy()
            zz[[p.name for p in params].index(name)] += sign * h
            points.append(problem.from_z(zz))
    # all in one batch of the two workers (the checks' way): the same solutions as one at a time
    batch = problem.evaluate_many(points, error_control=False)
    assert all(e.success for e in batch), [e.message for e in batch]
    assert batch[0].cost == base.cost and np.array_equal(batch[0].grad, base.grad)
    for k, name in enumerate(names):
        i = [p.name for p in params].index(name)
        pair = batch[1 + 2 * k:3 + 2 * k]
        costs, grads = [e.cost for e in pair], [e.grad * problem.span for e in pair]
        fd = (costs[0] - costs[1]) / (2 * h)
        assert abs(g[i]) > 100.0  # a gradient far from zero: the check is not 0 = 0
        assert abs(fd - g[i]) <= REL_TOL * abs(fd), (name, g[i], fd)
        fd_col = (grads[0] - grads[1]) / (2 * h)
        assert np.abs(fd_col).max() > 1e5  # a curvature far from zero
        assert np.abs(fd_col - Hz[:, i]).max() <= HESS_REL_TOL * np.abs(fd_col).max(), (name, Hz[:, i], fd_col)


def test_timing_gradient_from_the_hamiltonian_and_its_hessian_match_central_differences(bip):
    """Free timing (docs/ocp.md, "Free timing"): dJ*/dk and dJ*/d(epsilon) from the
    Hamiltonian at the pieces' ends (dJ*/db_j = H(b_j+) - H(b_j-), dJ*/dT = -H(T-)) against
    central differences of J*, and the Hessian's columns (the costates' and the
    Hamiltonian's sensitivities to the mesh's times) against central differences of that
    gradient; the cyclic step on fixed 21-node meshes, the double support with the exact
    closure (free timing requires it).  The hips are given as numbers (their "auto" values
    at the defaults), so that k moves the timing alone."""
    cfg = load_config(overrides={"solver": {"nodes": 21, "closure": "exact"}, "optimize": {"closure": "exact"},
                                 "toe_off": {"hip_x_m": -0.36}, "heel_touch": {"hip_x_m": 0.015},
                                 "gait_bounds": {"dsp_fraction": [0.2, 0.3], "heel_rocker_s": [0.03, 0.07]}})
    params = O.free_parameters(cfg, ("gait",))
    assert [p.name for p in params] == ["gait.dsp_fraction", "gait.heel_rocker_s"]
    problem = O.TransitionProblem(bip, cfg, params, cyclic_step_specs, workers=2)
    assert problem.timing
    v0 = O.current_values(cfg, params)
    z = problem.to_z(v0)
    h = 1e-3
    points = [v0] + [problem.from_z(z + sign * h * np.eye(2)[i]) for i in range(2) for sign in (1.0, -1.0)]
    base, *pairs = problem.evaluate_many(points, error_control=False, hessian=True)
    assert base.success and all(e.success for e in pairs), [e.message for e in [base] + pairs]
    assert [Hx.shape for Hx in base.end_state_hessians] == [(30, 30), (25, 25)]  # (x0, x1, b), b: 2 and 1 times
    g = base.grad * problem.span
    Hz = base.hess * np.outer(problem.span, problem.span)
    for i, p in enumerate(params):
        a, b = pairs[2 * i], pairs[2 * i + 1]
        fd = (a.cost - b.cost) / (2 * h)
        assert abs(fd) > 500.0  # far from zero: the check is not 0 = 0
        assert abs(g[i] - fd) <= TIMING_REL_TOL * abs(fd), (p.name, g[i], fd)
        col = (a.grad - b.grad) * problem.span / (2 * h)
        assert np.abs(col - Hz[:, i]).max() <= HESS_REL_TOL * np.abs(col).max(), (p.name, Hz[:, i], col)
    # the Hamiltonian is constant on each piece of this autonomous problem, to the mesh's accuracy
    for r in base.results:
        for lo, hi in r.entry["hamiltonian_range_per_piece_J_s"]:
            assert hi - lo <= 1e-3 * abs(hi)


#: measured 2026-12-24: 1.9e-2 (gait.dsp_fraction) and 2.2e-2 (gait.heel_rocker_s)
#: relative, the Hessian's columns 5e-4 and 1e-2 (docs/ocp.md, "Free timing"); the issue's
#: bound is 3 %
TIMING_REL_TOL = 0.03
#: measured 2026-12-16 (docs/ocp.md): 5e-4 (toe_off.hip_x_m) and 4e-3
#: (heel_touch.trunk_angle_deg) relative, 2e-2 on toe_off.hip_vx_m_s; the costates of the
#: 21-node Hermite-Simpson solution approximate the continuous ones, they are not the
#: exact gradient of the discrete J* (docs/ocp.md)
REL_TOL = 0.02
#: measured 2026-12-17: the largest difference of the Hessian's column from the central
#: difference of the costate gradient, relative to the column's largest entry, 2.2e-3
#: (toe_off.hip_x_m) and 3.1e-3 (heel_touch.trunk_angle_deg); the central difference's
#: own error is O(h^2) and the penalties' switches make the gradient only piecewise smooth
HESS_REL_TOL = 0.01
#: measured 2026-12-17: 5.0e-4 (double support) and 1.9e-4 (single support) relative
SYMMETRY_TOL = 5e-3


def _state(entry, which):
    x = np.array(entry[f"x_{which}"])
    return TransitionState(which, x[:7], x[7:])


def test_optimized_cycle_is_periodic_and_its_toml_loads_back(bip, tmp_path):
    """One outer iteration from the default gait through the command line (21-node
    initial meshes to keep it short): J* lower than at the configured transitions, the
    cycle closed by the leg swap, summary and exit code saying "not converged" (gtol is
    not met in one iteration), and the printed TOML giving the same cyclic step through the
    fixed-transition command."""
    cfg_file = tmp_path / "short.toml"
    # no presolve (it is tested on the stand-in, test_the_presolve_...): the error-controlled
    # level alone, to keep the test short
    cfg_file.write_text("[solver]\nnodes = 21\n[optimize]\nmax_iterations = 1\nmax_step = 0.005\n"
                        "central_differences = 0\nperturbations = 0\npresolve = \"none\"\n")
    out = tmp_path / "opt"
    r = subprocess.run(CLI + ["step", "cyclic", "--optimize-transitions", "--config", str(cfg_file),
                              "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 1, r.stderr  # not converged: the iteration limit
    assert "transition optimization (cyclic) did not converge" in r.stderr
    s = json.loads((out / "summary.json").read_text())
    block = s["transition_optimization"]["cyclic"]
    assert s["success"] is False and block["success"] is False and block["status"] == 1
    assert block["iterations"] == 1 and block["evaluations"] >= 2
    assert "in 1 iterations," in r.stdout  # no presolve: the search's own iteration counted
    assert all(ph["converged"] for ph in s["phases"])  # the phases themselves are solved
    assert block["total_cost"] < block["initial_total_cost"]
    assert abs(sum(ph["augmented_cost"] for ph in s["phases"]) - block["total_cost"]) < 1e-9 * block["total_cost"]
    names = [p["name"] for p in block["parameters"]]
    assert len(names) == 15 and "heel_touch.front_toe_up_deg" in names
    for p in block["parameters"]:
        assert p["low"] <= p["value"] <= p["high"]
    # the posture conditions at the point reached, as margins (both postures, both legs)
    cond = {c["name"]: c for c in block["posture_conditions"]}
    for section in ("toe_off", "heel_touch"):
        assert {f"{section}.stance_leg_reach", f"{section}.swing_leg_reach"} <= set(cond)
    opt_at = load_config(out / "optimized_gait.toml")
    from bip_opt.gait.transitions import posture_margins
    assert cond["toe_off.stance_leg_reach"]["margin"] == pytest.approx(
        posture_margins(bip, opt_at, "toe_off")["toe_off.stance_leg_reach"], abs=1e-12)
    assert all(c["active"] == (c["margin"] <= block["active_margin"]) for c in cond.values())
    dsp, ssp = s["phases"]
    # periodic: the double support ends in the single support's start with the legs swapped,
    # and starts where the single support ends (heel-touch)
    swapped = swap_legs(bip, _state(ssp, "start"))
    end = _state(dsp, "end")
    assert np.abs(end.theta - swapped.theta).max() < 1e-6
    assert np.abs(end.theta_dot - swapped.theta_dot).max() < 1e-5
    assert np.abs(np.array(dsp["x_start"]) - np.array(ssp["x_end"])).max() < 1e-5
    # the TOML loads back: the fixed-transition command solves the same cyclic step
    toml = out / "optimized_gait.toml"
    opt_cfg = load_config(toml)
    for p in block["parameters"]:
        section, key = p["name"].split(".")
        assert getattr(opt_cfg.table(section), key) == p["value"]
    again = tmp_path / "again"
    r2 = subprocess.run(CLI + ["step", "cyclic", "--config", str(toml), "--out", str(again), "--quiet"],
                        capture_output=True, text=True, timeout=600)
    assert r2.returncode == 0, r2.stderr
    s2 = json.loads((again / "summary.json").read_text())
    for a, b in zip(s["phases"], s2["phases"]):
        assert abs(a["augmented_cost"] - b["augmented_cost"]) <= 1e-9 * a["augmented_cost"]
    opt_toml = tomllib.loads(toml.read_text())
    assert opt_toml["optimize"]["max_iterations"] == 1 and opt_toml["solver"]["closure"] == "penalty"
    # the checks are off here (they are tested on a stand-in, and against the phases in the
    # gradient test above); the block still says what was run
    assert block["checks"]["central_difference"] == [] and block["checks"]["perturbations"] == []
    assert block["presolve"] is None and [h["level"] for h in block["history"]] == ["error_control"] * 2
    assert block["history"][0]["cost"] == block["initial_total_cost"]


def test_bounds_are_checked_with_the_key_the_value_and_the_limit():
    with pytest.raises(ConfigError, match=r"toe_off_bounds\.hip_x_m.*low = -0.2 must not exceed high = -0.3"):
        load_config(overrides={"toe_off_bounds": {"hip_x_m": [-0.2, -0.3]}})
    with pytest.raises(ConfigError, match=r"heel_touch_bounds\.front_toe_up_deg.*\[0, 90\)"):
        load_config(overrides={"heel_touch_bounds": {"front_toe_up_deg": [-1.0, 10.0]}})
    with pytest.raises(ConfigError, match=r"start_bounds\.hip_y_m.*two numbers"):
        load_config(overrides={"start_bounds": {"hip_y_m": [0.8]}})
    with pytest.raises(ConfigError, match=r"optimize\.max_step"):
        load_config(overrides={"optimize": {"max_step": 2.0}})
    with pytest.raises(ConfigError, match=r"optimize\.presolve.*'coarse'.*\"fixed_mesh\" or \"none\""):
        load_config(overrides={"optimize": {"presolve": "coarse"}})
    assert load_config().optimize.presolve == "fixed_mesh"
    cfg = load_config(overrides={"toe_off": {"hip_y_m": 0.9}})
    with pytest.raises(ConfigError, match=r"toe_off\.hip_y_m.*outside its range toe_off_bounds\.hip_y_m"):
        O.current_values(cfg, O.free_parameters(cfg, O.CYCLIC_SECTIONS))


def test_the_free_timing_example_and_the_timing_ranges_checked_before_any_solve(bip):
    """examples/free_timing.toml frees the five durations; a free duration with the penalty
    closure, a heel rocker that could outlast the shortest double support, and k outside
    (0, 1) are refused at load or before the search, each naming its key."""
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "free_timing.toml"
    cfg = load_config(example)
    names = {p.name for p in O.free_parameters(cfg, O.CYCLIC_SECTIONS) + O.free_parameters(cfg, O.END_SECTIONS)}
    assert O.TIMING_KEYS <= names
    assert cfg.decel_toe_off.dsp_duration_s == pytest.approx(0.25 * 0.5 / 0.75) and "decel_toe_off.dsp_duration_s" in cfg.auto
    penalty = load_config(example, overrides={"optimize": {"closure": "penalty"}})
    with pytest.raises(ConfigError, match=r"optimize\.closure.*'penalty'.*exact.*gait\.dsp_fraction"):
        O.free_parameters(penalty, O.CYCLIC_SECTIONS)
    # the heel rocker within the double support: a linear condition of the search, its margin
    # (T_DS - epsilon - MIN_FOOT_FLAT_S) / T_DS with T_DS = k L / V, and its derivatives
    wide = load_config(example, overrides={"gait_bounds": {"heel_rocker_s": [0.02, 0.09]}})
    params = O.free_parameters(wide, ("gait",))
    problem = O.TransitionProblem(bip, wide, params, cyclic_step_specs)
    names, c, C = problem.margin_jacobian(np.array([0.25, 0.05]))
    i = names.index("gait.foot_flat_in_cyclic_dsp")
    T = 0.25 * 0.5 / 0.75
    assert c[i] == pytest.approx((T - 0.05 - O.MIN_FOOT_FLAT_S) / T)
    dk, deps = (0.05 + O.MIN_FOOT_FLAT_S) / T / 0.25 * 0.28, -1.0 / T * 0.07  # d c / dz: spans 0.28 and 0.07
    assert C[i] == pytest.approx([dk, deps], rel=1e-6)
    with pytest.raises(ConfigError, match=r"gait_bounds\.dsp_fraction.*must lie in \(0, 1\)"):
        load_config(example, overrides={"gait_bounds": {"dsp_fraction": [0.2, 1.0]}})
    with pytest.raises(ConfigError, match=r"decel_toe_off\.dsp_duration_s.*must exceed gait\.heel_rocker_s"):
        load_config(overrides={"decel_toe_off": {"dsp_duration_s": 0.04}})


def test_fixed_values_and_auto_values():
    """low = high fixes a value; setting a value resolves the "auto" ones that follow it."""
    cfg = load_config(overrides={"toe_off_bounds": {"hip_vy_m_s": [0.0, 0.0]}})
    names = [p.name for p in O.free_parameters(cfg, O.CYCLIC_SECTIONS)]
    assert "toe_off.hip_vy_m_s" not in names and len(names) == 14
    cfg = load_config(overrides={"decel_toe_off": {"hip_x_m": "auto"}})
    moved = with_values(cfg, {"heel_touch.hip_x_m": cfg.heel_touch.hip_x_m + 0.01})
    assert moved.decel_toe_off.hip_x_m == pytest.approx(cfg.decel_toe_off.hip_x_m + 0.01)
    assert "heel_touch.hip_x_m" not in moved.auto and "decel_toe_off.hip_x_m" in moved.auto
    all_fixed = {f"{s}_bounds": {k: [0.0, 0.0] for k in O.FREE_KEYS[s]} for s in O.CYCLIC_SECTIONS}
    with pytest.raises(ConfigError, match="no free transition value"):
        O.free_parameters(load_config(overrides=all_fixed), O.CYCLIC_SECTIONS)


def test_optimized_walk_assembles_both_optimizations(bip, monkeypatch):
    """The walk's glue, with the optimizations replaced by a stand-in that "solves" each
    phase as a record of its spec: the cyclic step is optimized first, the start,
    deceleration and stop then at its optimized transitions; the five phases come back in
    the walk's order on the walk's time line (the cyclic ones were solved in the step's
    own frame), with the TOML of the final configuration."""
    calls = []

    class Fake:
        def __init__(self, cfg, sections, build_specs):
            self.label, self.success, self.message = "", True, "converged"
            self.initial_cost, self.cost = 2.0, 1.0
            moved = {f"{sections[0]}.hip_y_m": getattr(cfg.table(sections[0]), "hip_y_m") - 0.001}
            self.cfg = with_values(cfg, moved)
            specs = build_specs(bip, self.cfg)
            results = [PhaseOutcome({"name": s.name, "t0": s.t0, "t1": s.t0 + s.duration, "converged": True},
                                    {"t": np.linspace(s.t0, s.t0 + s.duration, 5)}) for s in specs]
            self.point = O.Evaluation(np.zeros(1), True, "converged", 1.0, [1.0] * len(specs), np.zeros(1),
                                      results, self.cfg, specs)

        def summary(self):
            return {"success": True}

    def fake(bip_, cfg, sections, build_specs, progress=None, workers=1):
        calls.append((sections, cfg.toe_off.hip_y_m, cfg.start.hip_y_m, cfg.decel_toe_off.hip_y_m))
        return Fake(cfg, sections, build_specs)

    monkeypatch.setattr(O.run, "optimize_transitions", fake)
    cfg = load_config()
    specs, final, results, extra = O.optimized_walk(bip, cfg, workers=1)
    assert [c[0] for c in calls] == [O.CYCLIC_SECTIONS, O.END_SECTIONS]
    assert calls[1][1] == pytest.approx(cfg.toe_off.hip_y_m - 0.001)  # the ends see the optimized cycle
    # optimize.ends_start = "cyclic": the decelerated toe-off starts at the optimized cyclic one
    assert calls[1][3] == pytest.approx(cfg.toe_off.hip_y_m - 0.001)
    assert [s.name for s in specs] == ["start_ssp", "cyclic_dsp", "cyclic_ssp", "decel_dsp", "stop_ssp"]
    assert final.toe_off.hip_y_m == pytest.approx(cfg.toe_off.hip_y_m - 0.001)
    assert final.start.hip_y_m == pytest.approx(cfg.start.hip_y_m - 0.001)
    for spec, r in zip(specs, results):
        assert r.entry["name"] == spec.name
        assert r.entry["t0"] == pytest.approx(spec.t0) and r.arrays["t"][0] == pytest.approx(spec.t0)
    assert results[1].entry["t0"] == pytest.approx(cfg.start.duration_s)  # shifted from the step's 0
    assert set(extra["summary"]["transition_optimization"]) == {"cyclic", "ends"}
    toml = extra["files"]["optimized_gait.toml"]
    assert tomllib.loads(toml)["start"]["hip_y_m"] == pytest.approx(final.start.hip_y_m)


def test_the_ends_search_starts_at_the_cyclic_toe_off_within_its_own_bounds():
    """optimize.ends_start = "cyclic": every decelerated toe-off value with a range takes the
    cyclic toe-off's value, clipped to decel_toe_off_bounds (the cyclic hip speed 1.05 m/s
    is above the decelerated bound 1.0); the other tables are unchanged."""
    cfg = with_values(load_config(), {"toe_off.hip_vx_m_s": 1.05, "toe_off.hip_y_m": 0.85})
    out = O.decel_toe_off_from_cyclic(cfg)
    assert out.decel_toe_off.hip_vx_m_s == 1.0 and out.decel_toe_off.hip_y_m == 0.85
    for key in O.FREE_KEYS["decel_toe_off"]:
        lo, hi = getattr(cfg.decel_toe_off_bounds, key)
        if key == "dsp_duration_s":  # not a toe-off value: the decelerating double support's own
            assert out.decel_toe_off.dsp_duration_s == cfg.decel_toe_off.dsp_duration_s
            continue
        assert getattr(out.decel_toe_off, key) == min(max(getattr(cfg.toe_off, key), lo), hi)
    assert out.toe_off == cfg.toe_off and out.start == cfg.start and out.stop == cfg.stop


def test_spare_solves_are_taken_only_for_the_same_values_phase_and_options(bip, monkeypatch):
    """TransitionProblem.evaluate_many with ``spare``: the spare points' phases go to
    solve_jobs as SpareJobs with the checks' options (fail_fast, no Hessian), and a later
    batch takes a finished one instead of solving it only when the values, the phase
    and the options are equal; each is taken once.  solve_jobs is replaced by a
    recorder whose "solves" are tokens."""
    cfg = load_config()
    params = O.free_parameters(cfg, O.CYCLIC_SECTIONS)
    problem = O.TransitionProblem(bip, cfg, params, cyclic_step_specs, workers=2)
    batches = []

    def fake_solve_jobs(bip_, jobs, progress=None, workers=1, blas_threads=1, meanwhile=None, spare=None):
        # an outcome without a kept plan, its entry naming the phase, the options and the batch
        token = lambda job: PhaseOutcome({"phase": job[1].name, "options": tuple(sorted(job[2].items())),  # noqa: E731
                                          "batch": len(batches) - 1}, {})
        batches.append({"jobs": [(j[1].name, j[2]) for j in jobs], "spare": []})
        meanwhile()
        if spare is not None:
            for k, job in enumerate(spare.make()):
                batches[-1]["spare"].append((job[1].name, job[2]))
                spare.done(k, token(job))
        return [token(j) for j in jobs]

    monkeypatch.setattr(O.problem, "solve_jobs", fake_solve_jobs)
    monkeypatch.setattr(O.TransitionProblem, "_assemble", lambda self, values, cfg, specs, results, side: results)
    v0 = O.current_values(cfg, params)
    vp = problem.from_z(problem.to_z(v0) + 1e-3)
    vq = problem.from_z(problem.to_z(v0) - 1e-3)
    checks = {"fail_fast": True, "end_state_hessian": False, "keep_plan": True}
    trial = problem.evaluate(v0, hessian=True, spare=lambda: [(v0, False), (vp, True)])
    assert [name for name, _ in batches[0]["jobs"]] == ["cyclic_dsp", "cyclic_ssp"]
    assert batches[0]["spare"] == [(n, dict(checks, error_control=e)) for e in (False, True)
                                   for n in ("cyclic_dsp", "cyclic_ssp")]
    assert all(r.entry["batch"] == 0 for r in trial)
    later = problem.evaluate_many([v0, vp, vq], [False, True, True])
    assert [name for name, _ in batches[1]["jobs"]] == ["cyclic_dsp", "cyclic_ssp"]  # vq's only
    assert [r.entry["batch"] for e in later for r in e] == [0, 0, 0, 0, 1, 1]  # v0's and vp's from batch 0's spares
    assert problem.spare == {"offered": 4, "finished": 4, "used": 4} and problem.phase_solves == 8
    # taken once; and other options (a Hessian) are another solve
    again = problem.evaluate_many([v0, vp], [False, True], hessian=True)
    assert len(batches[2]["jobs"]) == 4 and [r.entry["batch"] for e in again for r in e] == [2, 2, 2, 2]
    assert problem.spare["used"] == 4


def test_a_later_solve_at_the_same_values_goes_on_from_the_kept_plan(bip, monkeypatch):
    """Every evaluation's solve keeps its plan (keep_plan); a later job for the same values
    and phase, with any options, gets that plan as ``resume`` (outside the spare key),
    one at other values does not, and the plan leaves the arrays (not a phase file's).
    solve_jobs is replaced by a recorder whose plans are tokens."""
    cfg = load_config()
    params = O.free_parameters(cfg, O.CYCLIC_SECTIONS)
    problem = O.TransitionProblem(bip, cfg, params, cyclic_step_specs, workers=2)
    batches = []

    def fake_solve_jobs(bip_, jobs, progress=None, workers=1, blas_threads=1, meanwhile=None, spare=None):
        batches.append([(j[1].name, j[2]) for j in jobs])
        meanwhile()
        return [PhaseOutcome({"plan_resumed": "resume" in j[2]}, {}, plan=("plan", j[1].name, len(batches) - 1))
                for j in jobs]

    monkeypatch.setattr(O.problem, "solve_jobs", fake_solve_jobs)
    monkeypatch.setattr(O.TransitionProblem, "_assemble", lambda self, values, cfg, specs, results, side: results)
    v0 = O.current_values(cfg, params)
    vp = problem.from_z(problem.to_z(v0) + 1e-3)
    first = problem.evaluate(v0, error_control=False, hessian=True)
    assert all(o["keep_plan"] and "resume" not in o for _, o in batches[0])
    assert all(r.plan is None for r in first)  # kept by the problem, not carried by the results
    problem.evaluate_many([v0, vp], fail_fast=False)
    resumed = {(name, o.get("resume")) for name, o in batches[1]}
    assert resumed == {("cyclic_dsp", ("plan", "cyclic_dsp", 0)), ("cyclic_ssp", ("plan", "cyclic_ssp", 0)),
                       ("cyclic_dsp", None), ("cyclic_ssp", None)}
    assert problem.resumed == 2
    # the first plan kept at a point stays its plan; vp's is now kept too
    problem.evaluate_many([v0, vp], error_control=False)
    assert sorted(o["resume"][2] for _, o in batches[2]) == [0, 0, 1, 1] and problem.resumed == 6


class _Quadratic:
    """A stand-in TransitionProblem in z itself (span 1): J = 1 + sum a_i (z_i - c_i)^2 +
    b (z_0 - c_0)^3 / 3, its exact gradient and Hessian, and trial points beyond
    z_1 > ``wall`` that "cannot be solved".  Its "fixed meshes" (``error_control``
    False) have their minimizer at c + ``coarse_shift``, as a discretization moves it;
    ``fine_gap`` (low, high): error-controlled points with z_0 in it cannot be solved."""

    def __init__(self, a, c, wall=np.inf, b=0.0, disc=None, coarse_shift=0.0, fine_gap=(np.inf, np.inf)):
        self.a, self.c, self.wall, self.b = np.asarray(a, float), np.asarray(c, float), wall, b
        self.coarse_shift, self.fine_gap = coarse_shift, fine_gap
        self.levels = []
        #: (centre, radius): a "posture condition" R^2 - |z - o|^2 >= 0 beyond which no
        #: point can be solved, given as a margin with its exact derivative
        self.disc = disc
        self.params = tuple(O.FreeParameter("t", f"v{i}", 0.0, 1.0) for i in range(len(a)))
        self.span = np.ones(len(a))
        self.evaluations = 0
        #: spare points offered (values bytes, error control), and those a later call took
        self.offered, self.spare = set(), {"offered": 0, "finished": 0, "used": 0}

    def to_z(self, v):
        return np.asarray(v, float)

    def margins(self, v):
        """{name: margin} of the disc."""
        o, R = np.asarray(self.disc[0], float), self.disc[1]
        return {"t.disc": R ** 2 - float((np.asarray(v) - o) @ (np.asarray(v) - o))}

    def margin_jacobian(self, v):
        """(names, margins, d margins / dz) of the disc: exact; none without it."""
        if self.disc is None:
            return (), np.zeros(0), None
        o = np.asarray(self.disc[0], float)
        return ("t.disc",), np.array(list(self.margins(v).values())), -2.0 * (np.asarray(v) - o)[None, :]

    def margin_hessians(self, v, names):
        return [-2.0 * np.eye(len(self.a)) for _ in names]

    def from_z(self, z):
        return np.asarray(z, float)

    nodes = 0  # the fixed meshes of the checks: the stand-in has none

    def evaluate_many(self, points, error_control=True, fail_fast=True, hessian=False, spare=None, mesh_at=None):
        ec = [error_control] * len(points) if isinstance(error_control, bool) else error_control
        keys = [(np.asarray(v, float).tobytes(), bool(e)) for v, e in zip(points, ec)]
        if fail_fast and not hessian:  # the options of the spare points
            self.spare["used"] += sum(k in self.offered for k in keys)
        out = [self._evaluate(v, e, hessian) for v, e in zip(points, ec)]
        if spare is not None:
            more = {(np.asarray(v, float).tobytes(), bool(e)) for v, e in spare()}
            self.spare["offered"] += len(more)
            self.offered |= more
        return out

    def evaluate(self, v, error_control=True, fail_fast=True, hessian=False, spare=None):
        return self.evaluate_many([v], error_control, fail_fast, hessian, spare)[0]

    def _evaluate(self, v, error_control, hessian):
        self.evaluations += 1
        self.levels.append(error_control)
        if v[1] > self.wall or (error_control and self.fine_gap[0] < v[0] < self.fine_gap[1]):
            return O.Evaluation(v, False, "phase x: the stand-in cannot be solved here")
        margin = {}
        if self.disc is not None:
            names, m, C = self.margin_jacobian(v)
            if m[0] < -2e-3:  # a reserve, as the legs' reach has (transitions.REACH_RESERVE_M)
                return O.Evaluation(v, False, "infeasible transition: outside the stand-in's disc")
            margin = dict(margin_names=names, margins=m, margin_jac=C)
        r = v - self.c - (0.0 if error_control else self.coarse_shift)
        cubic = np.zeros_like(r)
        cubic[0] = self.b * r[0]
        hess = np.diag(2.0 * self.a + 2.0 * cubic) if hessian else None
        return O.Evaluation(v, True, "ok", 1.0 + float(self.a @ r ** 2) + self.b * r[0] ** 3 / 3,
                            grad=2.0 * self.a * r + cubic * r, hess=hess, **margin)


def _options(**kw):
    base = dict(max_iterations=60, gtol=1e-6, max_step=0.05, central_differences=0, perturbations=0,
                perturbation_size=0.01, seed=0, closure="penalty", ends_start="cyclic", presolve="none")
    return Optimize(**{**base, **kw})


@pytest.mark.parametrize("c", [(0.3, 0.7, 0.45), (1.4, 0.7, -0.2)])
def test_trust_region_newton_reaches_the_minimum_or_the_active_bound(c):
    """On an ill-scaled function with a cubic term (so the Hessian changes along the way)
    the search converges (status 0) to the minimizer clipped to the box: interior, or
    with values held at their bounds (their projected gradient zero)."""
    prob = _Quadratic([1.0, 3000.0, 4.0], c, b=0.5)
    start = prob.evaluate(np.array([0.5, 0.2, 0.9]), hessian=True)
    history = []
    point, status, message = O.minimize(prob, start, _options(), lambda m: None, history)
    assert status == 0, message
    assert np.allclose(point.values, np.clip(c, 0.0, 1.0), atol=1e-4)
    assert history[-1]["max_scaled_projected_gradient"] <= 1e-6


def test_the_presolve_leaves_convergence_to_the_error_controlled_search():
    """O.presolve_and_search with the presolve: the fixed-mesh level goes to its own minimizer (c +
    shift) until its next step's predicted decrease is within the decrease test's
    allowance (NOISE of the start's J*; status 4), the error-controlled level goes on from
    there to the true one (c), which alone decides the status; it needs fewer
    error-controlled evaluations than the search without the presolve (4 against 14).
    The start is the error-controlled point at the configured values.  Where
    the presolve's optimum cannot be solved with the error control, the search starts at
    the configured values instead and says so."""
    c, shift, v0 = np.array([0.3, 0.7, 0.45]), np.array([0.02, -0.01, 0.015]), np.array([0.9, 0.1, 0.1])
    runs = {}
    for presolve in ("fixed_mesh", "none"):
        prob = _Quadratic([1.0, 300.0, 4.0], c, b=0.5, coarse_shift=shift)
        history = []
        start, point, status, message, info = O.presolve_and_search(prob, v0, _options(presolve=presolve), lambda m: None,
                                                         history)
        assert status == 0, message
        assert np.allclose(point.values, c, atol=1e-4) and start.values is v0 and start.cost == prob.evaluate(v0).cost
        assert history[-1]["level"] == "error_control" and history[-1]["max_scaled_projected_gradient"] <= 1e-6
        runs[presolve] = (prob.levels, history, info)
    levels, history, info = runs["fixed_mesh"]
    assert info["status"] == 4 and "within the decrease test's allowance" in info["message"]
    assert 1e-6 < info["max_scaled_projected_gradient"] < 1e-3  # stopped short of gtol, near the minimum
    coarse_end = [h for h in history if h["level"] == "fixed_mesh"][-1]
    allowance = O.NOISE * info["initial_total_cost"]
    assert 1.0 <= coarse_end["cost"] <= 1.0 + 1e-3 * allowance  # the fixed meshes' own minimum
    assert sum(levels) < sum(runs["none"][0])  # fewer error-controlled evaluations
    assert info["evaluations"] == sum(not x for x in levels)
    # the presolve's optimum (z_0 = 0.32) cannot be solved with the error control
    prob = _Quadratic([1.0, 300.0, 4.0], c, b=0.5, coarse_shift=shift, fine_gap=(0.31, 0.33))
    history = []
    start, point, status, message, info = O.presolve_and_search(prob, v0, _options(presolve="fixed_mesh"), lambda m: None,
                                                     history)
    assert info["status"] == 4 and "the search starts at the configured values" in info["message"]
    fine = [h for h in history if h["level"] == "error_control"]
    assert fine[0]["cost"] == start.cost and point.cost < start.cost


def test_a_minimum_behind_unsolvable_points_ends_in_status_2():
    """When the steps run into points no phase can be solved at, the region shrinks; where
    no step longer than MIN_STEP is left it stops with status 2 (not converged) at a
    solvable point below the start, the gradient still large."""
    prob = _Quadratic([1.0, 30.0], (0.6, 0.9), wall=0.5)
    start = prob.evaluate(np.array([0.1, 0.1]), hessian=True)
    history = []
    point, status, message = O.minimize(prob, start, _options(), lambda m: None, history)
    assert status == 2 and "no step longer than" in message, message
    assert point.success and point.values[1] <= 0.5 and point.cost < start.cost
    assert history[-1]["max_scaled_projected_gradient"] > 1.0


def test_a_posture_condition_is_followed_to_a_kkt_point():
    """A minimum beyond a curved "posture condition" (a disc, nonlinear, the points past it
    unsolvable): linearized in the steps, it is followed to the constrained minimum, where
    the search converges (status 0) by the KKT test: the gradient is a non-negative
    multiple of the condition's inward normal, the condition is active and its
    multiplier is reported.  Without the condition's margins the same problem stalls."""
    o, R = np.array([0.2, 0.2]), 0.25
    prob = _Quadratic([1.0, 30.0], (0.9, 0.8), disc=(o, R))
    start = prob.evaluate(np.array([0.2, 0.1]), hessian=True)
    history = []
    point, status, message = O.minimize(prob, start, _options(max_iterations=100), lambda m: None, history)
    assert status == 0 and "posture condition" in message, message
    r = point.values - o
    assert abs(R - np.linalg.norm(r)) <= 1e-5  # on the circle
    g = point.grad
    assert g @ r < 0 and abs(g[0] * r[1] - g[1] * r[0]) <= 1e-5 * np.linalg.norm(g) * R  # g = -mu * 2 r
    mu = history[-1]["active_posture_conditions"]["t.disc"]["multiplier"]
    assert mu == pytest.approx(np.linalg.norm(g) / (2 * R), rel=1e-4)
    # a minimum beyond both the disc and a bound: the value held at its bound stays exactly
    # there while the trial points are moved back onto the disc
    held = _Quadratic([1.0, 30.0], (0.9, 1.5), disc=((0.5, 0.9), R))
    point, status, message = O.minimize(held, held.evaluate(np.array([0.5, 0.8]), hessian=True),
                                         _options(max_iterations=100), lambda m: None, [])
    assert status == 0, message
    assert point.values[1] == 1.0 and point.values[0] == pytest.approx(0.5 + np.sqrt(R ** 2 - 0.01), abs=1e-6)
    # the same problem with the condition known only as unsolvable points
    blind = _Quadratic([1.0, 30.0], (0.9, 0.8), disc=(o, R))
    blind_start = dataclasses.replace(blind.evaluate(np.array([0.2, 0.1]), hessian=True), margin_names=(),
                                      margins=np.zeros(0), margin_jac=None)
    blind.evaluate = lambda v, _e=blind.evaluate, **kw: dataclasses.replace(
        _e(v, **kw), margin_names=(), margins=np.zeros(0), margin_jac=None)
    _, status_blind, _ = O.minimize(blind, blind_start, _options(max_iterations=100), lambda m: None, [])
    assert status_blind != 0


def test_the_checks_take_the_spare_points_of_the_optimum_s_own_evaluation():
    """The error-controlled evaluations offer the checks' points as spare work for idle
    workers (optimize.check_spares).  A later batch takes a spare solve only for equal
    values, so those points must be the checks' own, bit for bit, but for the central
    differences' (picked by the gradient, not known yet).  At an optimum on a curved
    posture condition (perturbations moved back onto it) the checks take exactly the base
    point and every perturbation from the offered ones."""
    o, R = np.array([0.2, 0.2]), 0.25
    prob = _Quadratic([1.0, 30.0], (0.9, 0.8), disc=(o, R))
    opt = _options(max_iterations=100, central_differences=2, perturbations=3)
    _, point, status, message, _ = O.presolve_and_search(prob, np.array([0.2, 0.1]), opt, lambda m: None, [])
    assert status == 0 and "posture condition" in message, message
    out = O.optimality_checks(prob, point, opt, lambda m: None)
    assert len(out["central_difference"]) == 2 and len(out["perturbations"]) == 3
    assert any(np.abs(r["dz"]).max() < 0.01 for r in out["perturbations"])  # some moved onto the disc
    assert out["phase_solves_done_earlier"] == 1 + 3
    # the stand-in counts points; the offered ones of the rejected trials were never taken
    assert prob.spare["used"] == 4 and prob.spare["offered"] > 4


def test_stationarity_is_the_projection_on_the_feasible_cone():
    """O.stationarity: without active conditions it is minus the projected gradient; with
    a linear condition s_0 + s_1 <= 0 active, -g = (1, 1) is all normal (s = 0, mu = 1)
    and -g = (1, -1) all tangent (s = -g, mu = 0); a value at a bound and a condition
    together give the Moreau projection computed by hand."""
    z = np.array([0.5, 0.5, 0.0])
    g = np.array([-1.0, 2.0, 3.0])
    s, active, mu = O.stationarity(z, g)
    assert np.array_equal(s, -O.projected_gradient(z, g)) and active.size == 0
    C = np.array([[-1.0, -1.0, 0.0]])
    s, active, mu = O.stationarity(z, np.array([-1.0, -1.0, 0.0]), np.array([0.0]), C)
    assert np.allclose(s, 0.0, atol=1e-10) and list(active) == [0] and mu[0] == pytest.approx(1.0)
    s, _, mu = O.stationarity(z, np.array([-1.0, 1.0, 0.0]), np.array([0.0]), C)
    assert np.allclose(s, [1.0, -1.0, 0.0], atol=1e-10) and mu[0] == pytest.approx(0.0, abs=1e-10)
    # -g = (2, 0, -1): z_2 at its low bound keeps s_2 >= 0; the condition s_0 + s_1 <= 0
    # leaves the projection of (2, 0) on the half-plane: (1, -1)
    s, _, mu = O.stationarity(z, np.array([-2.0, 0.0, 1.0]), np.array([0.5 * O.ACTIVE_MARGIN]), C)
    assert np.allclose(s, [1.0, -1.0, 0.0], atol=1e-9) and mu[0] == pytest.approx(1.0)
    # an inactive condition (margin above ACTIVE_MARGIN) is not part of the cone
    s, active, _ = O.stationarity(z, np.array([-1.0, -1.0, 0.0]), np.array([10 * O.ACTIVE_MARGIN]), C)
    assert active.size == 0 and np.allclose(s, [1.0, 1.0, 0.0])


def test_box_step_with_rows_solves_the_constrained_model_problem():
    """_box_step with rows C s >= d against a hand solution: B = diag(1, 4), g = (-1, -1),
    s_0 + s_1 <= 0.3 in a box that does not bind: s = (0.3 - mu, ...) from the Lagrange
    conditions s_i = (1 - mu) / b_i, so mu = 1 - 0.3 / 1.25 and s = (0.24, 0.06)."""
    B, g = np.diag([1.0, 4.0]), np.array([-1.0, -1.0])
    s = O.box_step(g, B, -np.ones(2), np.ones(2), np.array([[-1.0, -1.0]]), np.array([-0.3]))
    assert np.allclose(s, [0.24, 0.06], atol=1e-9)
    # rows that the box's minimizer meets leave it unchanged
    s_box = O.box_step(g, B, -np.ones(2), np.ones(2))
    s_rows = O.box_step(g, B, -np.ones(2), np.ones(2), np.array([[-1.0, -1.0]]), np.array([-5.0]))
    assert np.array_equal(s_box, s_rows) and np.allclose(s_box, [1.0, 0.25])


def test_the_step_qp_falls_back_where_proxsuite_reports_a_feasible_problem_infeasible():
    """A step problem (B from a search, one linearized row, s = 0 feasible) that ProxSuite
    0.8 reports PRIMAL_INFEASIBLE: O.qp_step still solves it (SciPy's SLSQP), and the answer
    meets the KKT conditions: the row and the box hold, the free components' model
    gradient is the row's multiple, with a non-negative multiplier."""
    H = np.array([[0.09851044, 0.00152684, -0.01864835, -0.05079464],
                  [0.00152684, 0.10938838, -0.02826852, 0.00229205],
                  [-0.01864835, -0.02826852, 0.09887036, 0.04279954],
                  [-0.05079464, 0.00229205, 0.04279954, 0.10523218]])
    g = np.array([-4.80325629, -3.7915511, -7.4245725, -2.68106553])
    lo = np.array([-2.82859744e-03, -3.39811155e-02, -2.21699710e-05, -np.inf])
    hi = np.array([0.06080007, 0.00929905, 0.02420944, 0.08039918])
    C, d = np.array([[1.11894406, 0.76126376, -1.57687561, -0.47243416]]), np.array([-0.00066953])
    s, mu = O.qp_step(H, g, lo, hi, C, d)
    assert np.all(s >= lo - 1e-12) and np.all(s <= hi + 1e-12) and C[0] @ s >= d[0] - 1e-9
    r = g + H @ s - C[0] * mu[0]  # zero where a component is free, outward at its bound
    free = (s > lo + 1e-8) & (s < hi - 1e-8)
    assert mu[0] >= 0.0 and np.allclose(r[free], 0.0, atol=1e-6)
    assert np.all(r[np.isclose(s, lo, atol=1e-8)] >= -1e-6) and np.all(r[np.isclose(s, hi, atol=1e-8)] <= 1e-6)
    # the same minimizer as an independent check: SLSQP from another start
    from scipy.optimize import minimize
    ref = minimize(lambda x: g @ x + 0.5 * x @ H @ x, np.clip(hi, lo, hi), jac=lambda x: g + H @ x,
                   bounds=[(a if np.isfinite(a) else None, b) for a, b in zip(lo, hi)],
                   constraints=[{"type": "ineq", "fun": lambda x: C @ x - d}], method="SLSQP",
                   options={"ftol": 1e-15})
    assert np.allclose(s, ref.x, atol=1e-6)


def test_optimality_checks_on_a_stand_in():
    """The checks at an optimum (optimize.optimality_checks) on the stand-in, whose J is known:
    the central differences of the largest gradient components against the exact gradient;
    perturbations at its minimum all raise J, and those into points that cannot be solved
    are rows with the reason."""
    a, c, b = np.array([2.0, 0.5, 1.0]), np.array([0.3, 0.7, 0.45]), 3.0
    q = _Quadratic(a, c, b=b)
    off = q.evaluate(c + np.array([0.1, -0.05, 0.2]))
    out = O.optimality_checks(q, off, _options(central_differences=2), lambda m: None)
    rows = out["central_difference"]
    assert [r["name"] for r in rows] == ["t.v0", "t.v2"]  # the two largest |dJ/dz|: 0.4 + 0.03 (cubic), 0.4
    for r in rows:
        i = int(r["name"][-1])
        # the cubic term's central difference is exact but for b h^2 / 3 (h = 1e-3)
        exact = off.grad[i] + (b * 1e-6 / 3 if i == 0 else 0.0)
        assert r["costate_dJ_dz"] == off.grad[i]
        assert abs(r["central_difference_dJ_dz"] - exact) <= 1e-9
    assert out["fixed_mesh_cost"] == off.cost and out["perturbations"] == []
    at_min = q.evaluate(c)
    out = O.optimality_checks(q, at_min, _options(perturbations=4), lambda m: None)
    assert len(out["perturbations"]) == 4 and all(r["success"] for r in out["perturbations"])
    assert out["lowered"] == 0 and out["min_delta_cost"] > 0
    walled = _Quadratic(a, c, wall=c[1] + 0.005, b=b)
    out = O.optimality_checks(walled, walled.evaluate(c), _options(perturbations=4, seed=1), lambda m: None)
    failed = [r for r in out["perturbations"] if not r["success"]]
    assert failed and all("cannot be solved" in r["message"] for r in failed)
    assert all(r["dz"][1] > 0 for r in failed) and out["lowered"] == 0


def test_box_step_solves_the_bounded_model_problem():
    """_box_step against the KKT conditions of min g^T s + 1/2 s^T B s on a box: at the
    solution each component of the model gradient is zero inside the box and points
    outwards at an active bound."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    B = A @ A.T + 0.1 * np.eye(6)
    g = rng.normal(size=6)
    lo, hi = -0.1 * np.ones(6), 0.2 * np.ones(6)
    s = O.box_step(g, B, lo, hi)
    r = g + B @ s
    inside = (s > lo + 1e-9) & (s < hi - 1e-9)
    assert inside.any() and (~inside).any()  # both kinds of components are checked
    assert np.allclose(r[inside], 0.0, atol=1e-8)
    assert np.all(r[np.isclose(s, lo)] >= -1e-8) and np.all(r[np.isclose(s, hi)] <= 1e-8)


def test_break_gradient_reads_the_hamiltonian_on_either_side_of_each_switch():
    """dJ*/db_j = H(b_j+) - H(b_j-) at a switch (its two copies, equal or one ulp apart),
    dJ*/dT = -H(T-) at the end (docs/ocp.md, "Free timing")."""
    from bip_opt.gait.phase import break_gradient, piece_ends

    b = 0.05
    t = np.array([0.0, 0.02, np.nextafter(b, -np.inf), b, 0.1, 0.15])
    H = np.array([7.0, 7.0, 7.0, 3.0, 3.0, 3.5])
    assert piece_ends(t).tolist() == [2, 5]
    assert break_gradient(t, H).tolist() == [3.0 - 7.0, -3.5]
    t_abs = 1.0 + t  # phase files: absolute times, the copies may coincide after the shift
    assert piece_ends(t_abs).tolist() == [2, 5] and break_gradient(t_abs, H).tolist() == [-4.0, -3.5]
    assert break_gradient(np.array([0.0, 0.3, 0.6]), np.array([2.0, 2.0, 2.5])).tolist() == [-2.5]


def test_a_difference_in_a_duration_keeps_the_nlp_intervals_of_its_base_point(bip):
    """With the NLP start a double support's intervals are shared by its pieces' durations
    and rounded: in the free-timing cycle (k = 0.12, eps = 0.07 s) the heel rocker gets 18
    of 20 (17.5), at k = 0.12028 17 (17.46), so a fixed-mesh difference of J* in k would
    compare two meshes.  The points of a difference (``mesh_at`` the base) keep the base's
    18 + 4, in their options and their key; a point whose counts agree, or one with the
    error control, is left as it was.  The solve then has the base's 46 nodes, not 44."""
    import types
    from pathlib import Path

    from bip_opt.gait.optimize.problem import TransitionProblem, solve_options
    from bip_opt.gait.phase import solve_phase
    from bip_opt.gait.report import analyse

    cfg = load_config(Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "free_timing_cycle.toml")
    params = O.free_parameters(cfg, O.CYCLIC_SECTIONS)
    problem = TransitionProblem(bip, cfg, params, cyclic_step_specs)
    base = O.current_values(cfg, params)
    k = [p.name for p in params].index("gait.dsp_fraction")
    moved = base.copy()
    moved[k] += 0.28e-3
    fixed = solve_options(False, True, False, True)
    for values, want in ((moved, (18, 4)), (base, None)):
        _, specs, jobs = problem._jobs(values, fixed, problem._nlp_piece_intervals(base))
        by_name = {spec.name: job for spec, job in zip(specs, jobs)}
        key, (_, _, options) = by_name["cyclic_dsp"]
        assert options.get("nlp_piece_intervals") == want and (want in key) == (want is not None)
        assert "nlp_piece_intervals" not in by_name["cyclic_ssp"][1][2]
    # a solve on the base's mesh keeps no plan (a later solve at these values has its own mesh)
    _, _, jobs = problem._jobs(moved, fixed, problem._nlp_piece_intervals(base))
    for key, _ in jobs:
        problem._keep_plan(key, types.SimpleNamespace(plan="a plan"))
    assert list(problem._plans) == [(moved.tobytes(), "cyclic_ssp")]
    moved_cfg = with_values(cfg, {"gait.dsp_fraction": float(moved[k])})
    spec = cyclic_step_specs(bip, moved_cfg)[0]
    assert O.problem._nlp_intervals(moved_cfg, spec) == (17, 4)
    solve = dict(fixed)
    solve.pop("keep_plan")
    r = analyse(bip, moved_cfg, solve_phase(bip, moved_cfg, spec, nlp_piece_intervals=(18, 4), **solve)).entry
    assert r["converged"] and r["direct_nlp"]["piece_intervals"] == [18, 4] and r["mesh_nodes"] == 46
