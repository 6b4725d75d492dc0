"""The whole walking sequence from the shipped configuration, solved once for the session (the ``walk`` fixture of conftest.py).

Checks of the sequence issue: every phase converges (at the paper's level and the
final level), continuity of q and qdot between phases to 1e-9, the contact checks of
every phase, static balance at both ends, and the energy report.  The same run
carries the cyclic step's checks (its two phases are those of `bip-opt step cyclic`,
with the same configuration).  Same tolerances as the default run; the phases are
solved in two processes (`run(..., workers=2)`), about 30 s on two cores.
"""

import numpy as np
import pytest

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, run
from bip_opt.gait.transitions import TransitionState, static_reactions, swap_legs
from bip_opt.io import read_results
from bip_opt.model import PAPER_TORQUE_NAMES
from bip_opt.gait.replay import checked_drift
from bip_opt.gait.phase.warmstart import DIRECT_MAX_NFEV

NAMES = ["start_ssp", "cyclic_dsp", "cyclic_ssp", "decel_dsp", "stop_ssp"]


def test_sequence_converges(walk):
    cfg, summary, out = walk
    assert summary["sequence"] == NAMES
    assert summary["success"], [p["message"] for p in summary["phases"] if not p["converged"]]
    for ph in summary["phases"]:
        assert ph["converged"] and ph["paper_level_converged"]
        assert ph["stages"][-1]["kappa"] == 0.0
        # the direct stage either met its own test or stopped at its cap, and says which
        assert isinstance(ph["warm_start_converged"], bool)
        assert 0 < ph["warm_start_evaluations"] <= DIRECT_MAX_NFEV
        assert ph["warm_start_converged"] or ph["warm_start_evaluations"] == DIRECT_MAX_NFEV
    E = sum(p["energy_J"] for p in summary["phases"])
    assert summary["total_energy_J"] == pytest.approx(E, rel=1e-12)
    cyc = [p for p in summary["phases"] if p["name"].startswith("cyclic")]
    T = sum(p["t1"] - p["t0"] for p in cyc)
    assert summary["steady_power_W"] == pytest.approx(sum(p["energy_J"] for p in cyc) / T, rel=1e-12)


def test_continuity_between_phases(walk, bip):
    """End state of each phase = start state of the next: same posture where the
    stance foot is kept (SSP -> DSP), legs swapped where it changes (DSP -> SSP).

    With the exact closure a double support's end state is imposed along the closure
    manifold only; across it (C, dC/dt) are what the discretized motion gives, so at
    toe-off the rates agree to the closure's rate residual (measured 2e-8 m/s at the
    nodes, 1.1e-7 rad/s in the rates), the angles to 1e-9."""
    _, summary, _ = walk
    phases = summary["phases"]
    for a, b in zip(phases, phases[1:]):
        xa, xb = np.array(a["x_end"]), np.array(b["x_start"])
        if a["kind"] == "SSP":  # heel-touch: same frame, same seven angles and rates
            np.testing.assert_allclose(xa, xb, atol=1e-9)
        else:  # toe-off: the next frame's legs are this one's swapped
            sw = swap_legs(bip, TransitionState("b", xb[:7], xb[7:]))
            np.testing.assert_allclose(xa[:7], sw.theta, atol=1e-9)
            assert a["max_closure_rate_m_s"] <= 1e-6
            np.testing.assert_allclose(xa[7:], sw.theta_dot, atol=1e-6)
        assert a["t1"] == pytest.approx(b["t0"], abs=1e-12)


def test_contact_checks_every_phase(walk):
    cfg, summary, _ = walk
    nmin = cfg.gait.min_normal_force_N
    f = cfg.gait.friction_coefficient
    for ph in summary["phases"]:
        for v in ph["min_normal_force_N"].values():
            assert v >= nmin - 1e-6
        for r in ph["max_tangential_ratio"].values():
            assert r <= f + 1e-9
        assert ph["max_elastic_slack_N"] < 1e-9
        assert max(ph["max_abs_torque_Nm"]) <= cfg.limits.torque_Nm + 1e-6
        assert ph["max_joint_limit_violation_rad"] < np.radians(0.5)
        assert ph["max_hamiltonian_kkt_residual"] < 1e-9
        # the closed-form reactions the solver used agree with Pinocchio's
        assert ph["max_reaction_crosscheck_N"] < 1e-7
        if ph["kind"] == "SSP":
            assert ph["max_clearance_violation_m"] < 1e-3
            assert ph["max_impact_velocity_m_s"] < 1e-9
        else:
            assert ph["max_closure_residual_m"] <= 1e-5


def test_qp_multipliers_name_the_sides_that_bind(walk):
    """summary.json's qp_multipliers against the phase files: a torque bound with a multiplier
    holds its torque at the bound where the multiplier is largest; a contact margin with one
    holds its normal force at the margin there; every integral within its largest value times
    the piece's duration; some torque bound binds in the walk (the stance knee's 250 N m at
    the start, docs/results.md)."""
    cfg, summary, out = walk
    _, phases = read_results(out)
    torque_held = False
    for ph, arrays in zip(summary["phases"], phases):
        t = arrays["t"]
        assert len(ph["qp_multipliers"]) == (1 if ph["kind"] == "SSP" else 2)
        for sides in ph["qp_multipliers"]:
            for name, m in sides.items():
                assert m["max_abs"] > 0 and 0 <= m["integral"] <= m["max_abs"] * (t[-1] - t[0]) + 1e-12
                j = int(np.argmin(np.abs(t - m["t_max_s"])))
                if name.endswith("<= torque_Nm"):
                    k = PAPER_TORQUE_NAMES.index(name[1:4])  # "|T21| <= torque_Nm": the box of u[:, k]
                    assert abs(abs(arrays["tau"][j, k]) - cfg.limits.torque_Nm) < 1e-6, (ph["name"], name)
                    torque_held = True
                if name.startswith("N_A1 >= N_min (stance heel)"):
                    assert abs(arrays["contact_rear"][j, 1] - cfg.gait.min_normal_force_N) < 1e-6, ph["name"]
    assert torque_held


def test_error_control_every_phase(walk):
    """"Converged" is about the continuous problem: the defect of the collocation
    polynomial (states and costates) is within the solver's tolerance on every
    interval, and the controls replayed open loop through Pinocchio's dynamics stay
    within the drift tolerance of the solution."""
    cfg, summary, _ = walk
    for ph in summary["phases"]:
        assert ph["scheme"] == cfg.solver.scheme
        assert ph["defect_tol"] <= cfg.solver.tol
        assert ph["max_defect_states"] <= ph["defect_tol"]
        assert ph["max_defect_costates"] <= ph["defect_tol"]
        assert sum(ph["mesh_nodes_per_piece"]) == ph["mesh_nodes"] <= cfg.solver.max_nodes
        drift = ph["forward_sim_drift"]
        assert "failed" not in drift, drift
        assert drift["check"] == "open loop"  # the default walk's phases meet the open-loop check
        assert checked_drift(drift) <= cfg.solver.drift_tol_rad
        assert max(drift["per_piece"]) == drift["max_angle_deviation_rad"]


def test_torques_are_smooth(walk):
    """No node-to-node chatter: a torque history that alternates in sign of its second
    difference over many consecutive nodes is an active-set oscillation, not a gait."""
    _, _, out = walk
    _, phases = read_results(out)
    for ph in phases:
        t, tau = np.asarray(ph["t"]), np.asarray(ph["tau"])
        keep = np.concatenate([[True], np.diff(t) > 0])  # junction copies out
        t, tau = t[keep], tau[keep]
        span = np.ptp(tau, axis=0) + 1e-9
        d2 = np.diff(tau, 2, axis=0) / span
        big = np.abs(d2) > 0.05
        flips = (np.sign(d2[1:]) != np.sign(d2[:-1])) & big[1:] & big[:-1]
        run = 0
        for row in flips:
            run = run + 1 if row.any() else 0
            assert run < 6, (ph["name"], "torques chatter")


def test_standing_ends_are_balanced(walk, bip):
    _, summary, out = walk
    for key in ("x_start", "x_end"):
        ph = summary["phases"][0 if key == "x_start" else -1]
        x = np.array(ph[key])
        np.testing.assert_allclose(x[7:], 0.0, atol=1e-9)  # at rest
        r = static_reactions(bip, TransitionState("s", x[:7], x[7:]))
        assert min(r[1], r[2]) > 0.0
    _, files = read_results(out)
    assert [f["name"] for f in files] == NAMES


def test_exact_closure_holds_along_the_double_supports(walk):
    """The default closure is exact: C = 0 to 0.01 mm at the nodes and between them."""
    cfg, summary, _ = walk
    assert cfg.solver.closure == "exact"
    for ph in summary["phases"]:
        if ph["kind"] == "DSP":
            assert ph["max_closure_residual_m"] <= 1e-5
            assert ph["max_closure_between_nodes_m"] <= 1e-5
            assert ph["max_closure_rate_m_s"] <= 1e-6
            assert not any(st["label"] == "closure" for st in ph["stages"])


def test_paper_penalty_closure_stays_selectable(tmp_path, bip):
    """closure = "penalty": the paper's psi_h, r_h raised alone beyond the paper's level;
    the closure residual falls at each level and ends within 0.3 mm (measured 0.204 mm)."""
    cfg = load_config(overrides={"solver": {"closure": "penalty"}})
    spec = cyclic_step_specs(bip, cfg)[:1]
    summary = run(spec, bip, cfg, tmp_path / "out")
    (ph,) = summary["phases"]
    assert ph["converged"], ph["message"]
    closures = [st["max_closure_residual_m"] for st in ph["stages"] if st["label"] == "closure"]
    assert [st["r_h"] for st in ph["stages"] if st["label"] == "closure"] == list(cfg.solver.closure_levels)
    assert all(b < a for a, b in zip(closures, closures[1:]))
    assert ph["max_closure_residual_m"] <= 0.3e-3
    assert ph["max_defect_states"] <= cfg.solver.tol and ph["max_defect_costates"] <= cfg.solver.tol


def test_cyclic_phases_join_and_files_are_finite(walk, bip):
    _, summary, out = walk
    by = {p["name"]: p for p in summary["phases"]}
    xi = np.array(by["cyclic_ssp"]["x_start"])
    xf = np.array(by["cyclic_dsp"]["x_end"])
    sw = swap_legs(bip, TransitionState("i", xi[:7], xi[7:]))
    np.testing.assert_allclose(xf[:7], sw.theta, atol=1e-9)
    _, phases = read_results(out)
    for ph in phases:
        for key in ("theta", "tau", "contact_rear", "contact_front", "w", "lam"):
            assert np.all(np.isfinite(ph[key]))
