"""Configuration: defaults, overrides, and bad input named by key, value and limit."""

import pytest

from bip_opt.errors import ConfigError
from bip_opt.gait.config import default_text, load_config
from bip_opt.gait.transitions import heel_touch_state, toe_off_state


def write(tmp_path, text):
    p = tmp_path / "gait.toml"
    p.write_text(text)
    return p


def test_defaults_load_and_print():
    cfg = load_config()
    assert cfg["gait"]["speed_m_s"] == 0.75 and cfg["gait"]["step_length_m"] == 0.5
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
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[gait\n"))
