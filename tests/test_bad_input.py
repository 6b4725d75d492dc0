"""Bad input fails early with errors that name what is wrong."""

import re

import numpy as np
import pytest

from bip_opt.errors import DimensionError, FrameNotFound, ModelError
from bip_opt.model import BipModel
from bip_opt.urdf import generate_urdf
from helpers import make_dynamics, write_urdf



def test_missing_frame_is_named_with_the_available_ones(tmp_path):
    text = generate_urdf()
    text = re.sub(r'  <link name="B6"/>\n  <joint name="B6_frame".*?</joint>\n', "", text, flags=re.S)
    with pytest.raises(FrameNotFound) as err:
        BipModel(write_urdf(tmp_path, text))
    assert err.value.name == "B6"
    assert "'B6'" in str(err.value) and "A6" in str(err.value)
    assert "A6" in err.value.available


def test_missing_link_is_named(tmp_path):
    text = generate_urdf().replace('name="L7"', 'name="trunk"').replace('link="L7"', 'link="trunk"')
    with pytest.raises(FrameNotFound) as err:
        BipModel(write_urdf(tmp_path, text))
    assert err.value.name == "L7" and err.value.kind == "link"
    assert "trunk" in str(err.value)


def test_missing_file_and_broken_xml(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        BipModel(tmp_path / "nope.urdf")
    with pytest.raises(ModelError, match="cannot load"):
        BipModel(write_urdf(tmp_path, "<robot name='x'><link"))


@pytest.mark.parametrize("kind", ["ssp", "dsp"])
def test_wrong_sizes_give_expected_and_actual(bip, kind):
    dyn = make_dynamics(bip, kind)
    d = dyn.create_data()
    with pytest.raises(DimensionError) as err:
        dyn.calc(d, np.zeros(dyn.nx + 1), np.zeros(dyn.nu))
    assert err.value.expected == (dyn.nx,) and err.value.actual == (dyn.nx + 1,)
    assert f"({dyn.nx},)" in str(err.value) and f"({dyn.nx + 1},)" in str(err.value)
    with pytest.raises(DimensionError, match=rf"expected shape \({dyn.nu},\), got \(3,\)"):
        dyn.calc(d, np.zeros(dyn.nx), np.zeros(3))
    with pytest.raises(DimensionError):
        bip.phase(kind).phi_from_theta(np.zeros(9))


def test_phase_and_closure_arguments(bip):
    from bip_opt.constraints import Closure
    from bip_opt.dynamics import HamiltonianDynamics

    with pytest.raises(ValueError, match="need a Closure"):
        HamiltonianDynamics(bip, "dsp")
    with pytest.raises(ValueError, match="'ssp' or 'dsp'"):
        bip.phase("flight")
    with pytest.raises(ValueError, match="nh must be 2"):
        Closure(bip, 0.2, 4)
