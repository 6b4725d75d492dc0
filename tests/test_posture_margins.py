"""The posture conditions as margins (transitions.posture_margins), which the outer search
of the optimized transitions linearizes (docs/ocp.md, "Posture conditions in the
steps"): each margin against the geometry or statics computed by hand, its sign
against the check that raises, and the search's derivatives of the margins against
the analytic ones."""

import numpy as np
import pytest

from bip_opt.errors import ConfigError
from bip_opt.gait import optimize as O
from bip_opt.gait.config import load_config
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.gait.transitions import (
    REACH_RESERVE_M,
    _section_state,
    bip_len,
    check_static_balance,
    posture_margins,
    standing_state,
    static_reactions,
    static_torques,
    toe_off_state,
)


def _stance(bip):
    ankle = bip.foot.tip_to_ankle * np.array([np.cos(bip.theta1_flat), np.sin(bip.theta1_flat)])
    return ankle, bip_len(bip, "j3_knee_rear") + bip_len(bip, "j7_hip_rear")


def test_reach_margin_is_the_hip_to_ankle_distance_and_fails_where_the_leg_does_not_reach(bip):
    """The stance leg's margin at toe-off is (reach - reserve - |hip - ankle|) / reach; a
    hip 0.1 mm beyond the reach raises the unreachable-posture error, and there the margins
    hold the reach alone (no posture, so no torques)."""
    ankle, reach = _stance(bip)
    cfg = load_config()
    hip = np.array([cfg.toe_off.hip_x_m, cfg.toe_off.hip_y_m])
    m = posture_margins(bip, cfg, "toe_off")
    assert m["toe_off.stance_leg_reach"] == pytest.approx(
        (reach - REACH_RESERVE_M - np.linalg.norm(hip - ankle)) / reach, abs=1e-12)
    assert any(k.startswith("toe_off.holding_torque.") for k in m)
    y_far = ankle[1] + np.sqrt((reach + 1e-4) ** 2 - (hip[0] - ankle[0]) ** 2)
    far = load_config(overrides={"toe_off": {"hip_y_m": float(y_far)}})
    with pytest.raises(ConfigError, match="unreachable posture"):
        toe_off_state(bip, far)
    m = posture_margins(bip, far, "toe_off")
    assert set(m) == {"toe_off.stance_leg_reach", "toe_off.swing_leg_reach"}
    assert m["toe_off.stance_leg_reach"] == pytest.approx(-(REACH_RESERVE_M + 1e-4) / reach, abs=1e-12)


def test_torque_and_balance_margins_are_the_statics_and_change_sign_with_the_checks(bip):
    """Holding-torque margins (limit - |tau|) / limit of the static torques: the smallest
    is zero at the bound the check raises at; the standing posture's force margins are
    (N - margin) / (m g) of its static reactions, negative where the balance check fails
    (the hip moved ahead of the sole's tip)."""
    cfg = load_config()
    state = standing_state(bip, cfg, "start")
    tau = np.abs(static_torques(bip, state))
    m = posture_margins(bip, cfg, "start")
    limit = cfg.limits.torque_Nm
    got = np.array([m[f"start.holding_torque.{j}"] for j in bip.ssp.joint_names])
    np.testing.assert_allclose(got, (limit - tau) / limit, atol=1e-12)
    at_bound = load_config(overrides={"limits": {"torque_Nm": float(tau.max())}})
    assert min(v for k, v in posture_margins(bip, at_bound, "start").items() if "torque" in k) == \
        pytest.approx(0.0, abs=1e-12)
    r = static_reactions(bip, state)
    weight = bip.total_mass * bip.gravity
    nmin = cfg.gait.min_normal_force_N
    assert m["start.heel_force"] == pytest.approx((r[1] - nmin) / weight, abs=1e-12)
    assert m["start.tip_force"] == pytest.approx((r[2] - nmin) / weight, abs=1e-12)
    ahead = load_config(overrides={"start": {"hip_x_m": 0.06}})
    with pytest.raises(ConfigError, match="statically unbalanced"):
        check_static_balance(bip, _section_state(bip, ahead, "start"), ahead, "start")
    assert posture_margins(bip, ahead, "start")["start.heel_force"] < 0.0


def test_the_searchs_margin_derivatives_match_the_analytic_ones(bip):
    """TransitionProblem.margin_jacobian and margin_hessians (central differences in the
    scaled values z) against the hand derivatives of the stance leg's reach at toe-off in
    the hip position: dc/dhip = -u / reach with u the unit vector from the ankle, and
    d2c/dhip2 = -(I - u u^T) / (D reach), times the ranges."""
    cfg = load_config()
    params = O.free_parameters(cfg, O.CYCLIC_SECTIONS)
    prob = O.TransitionProblem(bip, cfg, params, cyclic_step_specs)
    values = O.current_values(cfg, params)
    names, c, C = prob.margin_jacobian(values)
    row = names.index("toe_off.stance_leg_reach")
    ix, iy = (next(i for i, p in enumerate(params) if p.name == f"toe_off.{k}") for k in ("hip_x_m", "hip_y_m"))
    ankle, reach = _stance(bip)
    d = np.array([values[ix], values[iy]]) - ankle
    D = np.linalg.norm(d)
    u = d / D
    span = np.array([params[ix].span, params[iy].span])
    np.testing.assert_allclose(C[row, [ix, iy]], -u / reach * span, rtol=1e-6)
    others = [i for i in range(len(params)) if params[i].section == "heel_touch"]
    assert np.all(C[row, others] == 0.0)  # another posture's values do not move it
    H, = prob.margin_hessians(values, ["toe_off.stance_leg_reach"])
    exact = -(np.eye(2) - np.outer(u, u)) / (D * reach) * np.outer(span, span)
    np.testing.assert_allclose(H[np.ix_([ix, iy], [ix, iy])], exact, rtol=1e-3)  # nested differences: 1e-7 absolute


def test_the_lift_angle_is_checked_before_the_clearance_height(bip):
    """The order of the toe-off's checks: an angle out of [0, 90) is reported on its own
    key even where the clearance curve is also too high."""
    bad = load_config(overrides={"toe_off": {"rear_heel_lift_deg": 95.0}, "clearance": {"height_m": 5.0}})
    with pytest.raises(ConfigError) as err:
        toe_off_state(bip, bad)
    assert err.value.key == "toe_off.rear_heel_lift_deg"
