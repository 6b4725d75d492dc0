"""Configuration: defaults, overrides, and bad input named by key, value and limit."""

import pytest

from bip_opt.errors import ConfigError, ParameterError
from bip_opt.gait.config import default_text, load_config
from bip_opt.gait.transitions import heel_touch_state, toe_off_state


def write(tmp_path, text):
    p = tmp_path / "gait.toml"
    p.write_text(text)
    return p


def test_defaults_load_and_print():
    cfg = load_config()
    assert cfg.gait.speed_m_s == 0.75 and cfg.gait.step_length_m == 0.5
    assert "speed_m_s" in default_text()


@pytest.mark.parametrize(
    "text,key,fragment",
    [
        ("[gait]\nspeeed_m_s = 1.0\n", "gait.speeed_m_s", "unknown key"),
        ("[walk]\nx = 1\n", "walk", "unknown key"),
        ("[gait]\nspeed_m_s = 'fast'\n", "gait.speed_m_s", "must be of type"),
        ("[gait]\ndsp_fraction = 1.0\n", "gait.dsp_fraction", "(0, 1)"),
        ("[gait]\ndsp_fraction = 0.0\n", "gait.dsp_fraction", "(0, 1)"),
        ("[gait]\nspeed_m_s = -0.5\n", "gait.speed_m_s", "> 0"),
        ("[gait]\nfriction_coefficient = 0.0\n", "gait.friction_coefficient", "> 0"),
        ("[gait]\nheel_rocker_s = 0.5\n", "gait.heel_rocker_s", "T_DS"),
        ("[solver]\nclosure_levels = [1.0e4, 1.0e3]\n", "solver.closure_levels", "increasing"),
        ("[solver]\nclosure_levels = [100.0]\n", "solver.closure_levels", "above solver.paper_level"),
        # every number finite (TOML has nan and inf), list entries too, integers stay integers
        ("[clearance]\nheight_m = nan\n", "clearance.height_m", "must be finite"),
        ("[clearance]\nheight_m = inf\n", "clearance.height_m", "must be finite"),
        ("[gait]\nmin_normal_force_N = inf\n", "gait.min_normal_force_N", "must be finite"),
        ("[solver]\nclosure_levels = [nan]\n", "solver.closure_levels", "entry 0 is nan"),
        ("[solver]\nclosure_levels = [1e3, inf]\n", "solver.closure_levels", "entry 1 is inf"),
        ("[solver]\npaper_level = nan\n", "solver.paper_level", "must be finite"),
        ("[solver]\nnodes = 41.5\n", "solver.nodes", "must be of type int"),
        ("[solver]\nmax_nodes = 3000.5\n", "solver.max_nodes", "must be of type int"),
    ],
)
def test_bad_values_are_named(tmp_path, text, key, fragment):
    with pytest.raises(ConfigError) as err:
        load_config(write(tmp_path, text))
    assert err.value.key == key
    assert fragment in str(err.value) and key in str(err.value)


def test_unreachable_posture_names_transition_and_excess(tmp_path, bip):
    cfg = load_config(write(tmp_path, "[heel_touch]\nhip_y_m = 0.95\n"))
    with pytest.raises(ConfigError) as err:
        heel_touch_state(bip, cfg)
    assert err.value.key == "heel_touch.hip_y_m" and err.value.value == 0.95
    assert "unreachable" in str(err.value) and "too far by" in str(err.value)
    toe_off_state(bip, cfg)  # the other transition is fine


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ParameterError, match="file not found"):
        load_config(tmp_path / "none.toml")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_config(write(tmp_path, "[gait\n"))


def test_config_path_errors(tmp_path):
    """A bad configuration path names the library's parameter; the command line names its
    flag instead (cli.error_message)."""
    from bip_opt.cli import error_message

    with pytest.raises(ParameterError, match="is a directory") as err:
        load_config(tmp_path)
    assert err.value.param == "config" and str(err.value).startswith(f"config = {str(tmp_path)!r}: ")
    assert error_message(err.value).startswith(f"--config = {str(tmp_path)!r}: is a directory")
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("[gait]\n# vitesse réglée\n".encode("latin-1"))
    with pytest.raises(ParameterError, match="not UTF-8"):
        load_config(bad)


@pytest.mark.parametrize("length", [2.0, 0.9])
def test_a_step_too_long_is_blamed_on_the_step_length(tmp_path, bip, length):
    """2 m: the ankles are further apart than both legs reach; 0.9 m: the hip of heel-touch,
    which follows the step ("auto"), is out of the stance leg's reach.  Either way
    gait.step_length_m is the key, and the hip key of the posture is named too."""
    cfg = load_config(write(tmp_path, f"[gait]\nstep_length_m = {length}\n"))
    with pytest.raises(ConfigError) as err:
        heel_touch_state(bip, cfg)
    assert err.value.key == "gait.step_length_m" and err.value.value == length
    if length < 1.0:
        assert "heel_touch" in str(err.value) and "hip_x_m" in str(err.value)


@pytest.mark.parametrize("posture", ["toe_off", "heel_touch", "start"])
def test_torque_bound_against_the_static_holding_torques(bip, posture):
    """The bound passes just above the largest holding torque of the posture and fails just
    below it, naming the posture, the joint and the torque."""
    import numpy as np

    from bip_opt.gait.transitions import check_holding_torques, standing_state, static_torques

    build = {"toe_off": lambda c: toe_off_state(bip, c), "heel_touch": lambda c: heel_touch_state(bip, c),
             "start": lambda c: standing_state(bip, c, "start")}[posture]
    cfg = load_config()
    state = build(cfg)
    tau = np.abs(static_torques(bip, state))
    check_holding_torques(bip, state, load_config(overrides={"limits": {"torque_Nm": tau.max() * 1.001}}), posture)
    with pytest.raises(ConfigError) as err:
        build(load_config(overrides={"limits": {"torque_Nm": tau.max() * 0.999}}))
    assert err.value.key == "limits.torque_Nm"
    msg = str(err.value)
    assert f"{posture} posture" in msg and bip.ssp.joint_names[int(tau.argmax())] in msg
    assert f"{tau.max():.1f} N·m" in msg


def test_clearance_height_limit_bounds_every_posture(bip, rng):
    """No posture with the stance foot flat lifts a point of the swing foot above the limit
    (random joint angles), and a curve at the limit is refused by name."""
    import numpy as np

    from bip_opt.gait.transitions import check_clearance_height, clearance_height_limit

    h_max = clearance_height_limit(bip)
    highest = 0.0
    for _ in range(2000):
        theta = np.concatenate([[bip.theta1_flat], rng.uniform(-np.pi, 2 * np.pi, 6)])
        pts = bip.frame_positions(theta, ["A6", "B6"])
        highest = max(highest, pts["A6"][1], pts["B6"][1])
    assert 0.5 * h_max < highest < h_max
    check_clearance_height(bip, load_config(overrides={"clearance": {"height_m": 0.99 * h_max}}))
    with pytest.raises(ConfigError) as err:
        toe_off_state(bip, load_config(overrides={"clearance": {"height_m": h_max}}))
    assert err.value.key == "clearance.height_m" and f"{h_max:.3f} m" in str(err.value)


def test_auto_transitions_follow_the_gait(tmp_path):
    """ "auto" hip positions and speeds: the defaults' numbers at the defaults, and they
    follow V and L; a number overrides; "auto" elsewhere is an error naming the key."""
    cfg = load_config()
    assert cfg.toe_off.hip_x_m == pytest.approx(-0.36, abs=1e-15)
    assert cfg.heel_touch.hip_x_m == pytest.approx(0.015, abs=1e-15)
    assert cfg.toe_off.hip_vx_m_s == cfg.heel_touch.hip_vx_m_s == 0.75
    assert {"toe_off.hip_x_m", "heel_touch.hip_x_m", "toe_off.hip_vx_m_s", "heel_touch.hip_vx_m_s"} <= cfg.auto
    fast = load_config(overrides={"gait": {"speed_m_s": 0.85, "step_length_m": 0.45}})
    assert fast.toe_off.hip_vx_m_s == fast.heel_touch.hip_vx_m_s == 0.85
    half = 0.5 * 0.75 * 0.45  # (1 - k) L / 2
    assert fast.toe_off.hip_x_m == pytest.approx(-0.1725 - half)
    assert fast.heel_touch.hip_x_m == pytest.approx(-0.1725 + half)
    fixed = load_config(overrides={"gait": {"speed_m_s": 0.85}, "toe_off": {"hip_vx_m_s": 0.7}})
    assert fixed.toe_off.hip_vx_m_s == 0.7 and "toe_off.hip_vx_m_s" not in fixed.auto
    with pytest.raises(ConfigError) as err:
        load_config(overrides={"gait": {"speed_m_s": "auto"}})
    assert err.value.key == "gait.speed_m_s"
    # the decelerated toe-off's hip: a number by default, "auto" by choice (docs/gait.md):
    # heel_touch.hip_x_m + (V + V_decel) / 2 * k L / V - L
    dec = load_config(overrides={"decel_toe_off": {"hip_x_m": "auto"}})
    assert load_config().decel_toe_off.hip_x_m == -0.368 and "decel_toe_off.hip_x_m" in dec.auto
    assert dec.decel_toe_off.hip_x_m == pytest.approx(0.015 + 0.5 * (0.75 + 0.65) * 0.125 / 0.75 - 0.5, abs=1e-15)
    with pytest.raises(ConfigError) as err:
        load_config(overrides={"toe_off": {"hip_x_m": "fast"}})
    assert err.value.key == "toe_off.hip_x_m" and "auto" in str(err.value)


def test_config_is_frozen_and_matches_the_toml_schema():
    import dataclasses
    import tomllib

    from bip_opt.gait.config import default_text

    cfg = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gait.speed_m_s = 1.0
    schema = tomllib.loads(default_text())
    assert set(cfg.to_dict()) == set(schema)
    for table, keys in schema.items():
        assert set(cfg.to_dict()[table]) == set(keys), table
