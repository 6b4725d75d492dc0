"""The default cyclic step, solved end to end (about 3 minutes on two cores).

Checks the requirements of the phase-solver issue on the shipped configuration:
convergence at the paper's level and at the final level, contacts, friction,
torque bounds, joint ranges, clearance, impactless heel-touch, closure, maximality,
cost below the warm start, continuity between the phases.
"""

import json

import numpy as np
import pytest

from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs, run
from bip_opt.gait.transitions import TransitionState, swap_legs
from bip_opt.io import read_results


@pytest.fixture(scope="module")
def solved(tmp_path_factory, bip):
    out = tmp_path_factory.mktemp("cyclic")
    cfg = load_config()
    summary = run(cyclic_step_specs(bip, cfg), bip, cfg, out)
    return cfg, summary, out


def test_converged_at_paper_and_final_levels(solved):
    cfg, summary, out = solved
    assert summary["success"]
    for ph in summary["phases"]:
        assert ph["converged"] and ph["paper_level_converged"], ph["message"]
        assert all(st["success"] for st in ph["stages"])
        assert ph["stages"][-1]["kappa"] == 0.0  # the true penalized problem, no tracking left
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["sequence"] == ["cyclic_dsp", "cyclic_ssp"]


def test_contacts_friction_bounds(solved):
    cfg, summary, _ = solved
    nmin = cfg["gait"]["min_normal_force_N"]
    f = cfg["gait"]["friction_coefficient"]
    for ph in summary["phases"]:
        for name, v in ph["min_normal_force_N"].items():
            assert v > 0.0 and v >= nmin - 1e-6, (ph["name"], name, v)
        for foot, ratio in ph["max_tangential_ratio"].items():
            assert ratio <= f + 1e-9, (ph["name"], foot, ratio)
        assert ph["max_elastic_slack_N"] < 1e-9
        assert max(ph["max_abs_torque_Nm"]) <= cfg["limits"]["torque_Nm"] + 1e-6
        assert ph["max_joint_limit_violation_rad"] < np.radians(0.5)
        assert ph["max_hamiltonian_kkt_residual"] < 1e-9
        assert ph["cost"] <= ph["warm_start_cost"]


def test_clearance_impact_closure(solved):
    _, summary, _ = solved
    dsp, ssp = summary["phases"]
    assert ssp["max_clearance_violation_m"] < 1e-3
    assert ssp["max_impact_velocity_m_s"] < 1e-9
    assert dsp["max_closure_residual_m"] <= 0.3e-3  # the paper's figure
    closures = [st["max_closure_residual_m"] for st in dsp["stages"] if st["label"] == "closure"]
    assert len(closures) >= 2 and all(b < a for a, b in zip(closures, closures[1:]))


def test_phases_join(solved, bip):
    """End of the DSP = start of the SSP with the legs swapped, to 1e-9."""
    _, summary, out = solved
    dsp, ssp = summary["phases"]
    xi = np.array(ssp["x_start"])
    xf = np.array(dsp["x_end"])
    swapped = swap_legs(bip, TransitionState("i", xi[:7], xi[7:]))
    np.testing.assert_allclose(xf[:7], swapped.theta, atol=1e-9)
    np.testing.assert_allclose(xf[7:], swapped.theta_dot, atol=1e-9)
    _, phases = read_results(out)
    assert phases[0]["t"][-1] == pytest.approx(phases[1]["t"][0], abs=1e-12)
    for ph in phases:
        for key in ("theta", "tau", "contact_rear", "contact_front", "w"):
            assert np.all(np.isfinite(ph[key]))
