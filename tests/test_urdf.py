"""The shipped URDF: generated from params.py, readable by Pinocchio, yourdfpy and
urdfdom's check_urdf, carrying Table 1."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yourdfpy

from bip_opt.params import TABLE_1, BipParams
from bip_opt.urdf import default_urdf_path, generate_urdf

URDF = Path(__file__).resolve().parents[1] / "robots" / "bip_planar.urdf"


def test_committed_urdf_is_the_generated_one():
    assert URDF.read_text() == generate_urdf(), "run: python -m bip_opt.urdf robots/bip_planar.urdf"
    # the packaged copy (through src/bip_opt/robots) is the same file
    assert default_urdf_path().read_text() == URDF.read_text()


def test_pinocchio_and_yourdfpy_agree():
    model, _, visual = pin.buildModelsFromUrdf(str(URDF))
    robot = yourdfpy.URDF.load(str(URDF), load_meshes=False)
    pin_masses = {model.names[j]: model.inertias[j].mass for j in range(1, model.njoints)}
    yd_masses = {
        name: link.inertial.mass for name, link in robot.link_map.items() if link.inertial is not None
    }
    assert sum(yd_masses.values()) == pytest.approx(sum(pin_masses.values()), abs=1e-12)
    assert sum(pin_masses.values()) == pytest.approx(104.81, abs=1e-9)
    for lk in TABLE_1:
        assert yd_masses[lk.name] == pytest.approx(lk.m, abs=1e-15)
    revolute = [j for j in robot.joint_map.values() if j.type == "revolute"]
    assert len(revolute) == model.njoints - 1 == 7
    assert visual.ngeoms >= 7


def test_inertia_about_origin_matches_table_1():
    """I_i of Table 1 is about O_i: the URDF's centroidal inertia plus m d^2."""
    model = pin.buildModelFromUrdf(str(URDF))
    for j in range(1, model.njoints):
        child = model.frames[model.getFrameId(model.names[j])]
        inertia = model.inertias[j]
        # the joint frame is at O_i of the child link; the axis is -y
        name = [f.name for f in model.frames if f.parentJoint == j and f.type == pin.BODY][0]
        lk = BipParams().link(name)
        c = inertia.lever
        I_O = inertia.inertia[1, 1] + inertia.mass * (c[0] ** 2 + c[2] ** 2)
        assert I_O == pytest.approx(lk.I_O, abs=1e-12), name
        assert np.hypot(c[0], c[2]) == pytest.approx(np.hypot(lk.a, lk.b), abs=1e-12)
        del child


def _check_urdf_binary():
    cand = Path(sys.executable).parent / "check_urdf"
    return str(cand) if cand.exists() else shutil.which("check_urdf")


def test_check_urdf_passes():
    exe = _check_urdf_binary()
    assert exe is not None, "check_urdf ships in the pin wheel and must be found"
    out = subprocess.run([exe, str(URDF)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "Successfully Parsed XML" in out.stdout
