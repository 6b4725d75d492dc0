"""Bring your own biped: the human-sized model from Winter's table, robots named by the
configuration or --urdf, and URDFs that are not a seven-link biped refused with the reason."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from bip_opt.errors import ArgumentError, ConfigError, FrameNotFound, ModelError
from bip_opt.gait.config import load_config
from bip_opt.model import BipModel
from bip_opt.planar import PlanarChain
from bip_opt.urdf import generate_urdf, shipped_params, shipped_urdf_path
from helpers import write_urdf

ROOT = Path(__file__).resolve().parents[1]
HUMAN = ROOT / "robots" / "human_planar.urdf"

# D. A. Winter, Biomechanics and Motor Control of Human Movement, 4th ed. (2009), typed here
# from the book, not from the package: Table 4.1 (mass fraction, centre of mass from the
# proximal end, radius of gyration about the centre, per segment length) and Figure 4.1
# (joint heights above the floor per body height)
TABLE = {"foot": (0.0145, 0.50, 0.475), "leg": (0.0465, 0.433, 0.302), "thigh": (0.100, 0.433, 0.323),
         "hat": (0.678, 0.626, 0.496)}
HEIGHTS = {"shoulder": 0.818, "hip": 0.530, "knee": 0.285, "ankle": 0.039, "foot_length": 0.152}
BODY_MASS, HEIGHT = 75.0, 1.75


def test_the_committed_human_urdf_is_the_generated_one():
    assert HUMAN.read_text() == generate_urdf(shipped_params("human_planar")), \
        "run: python -m bip_opt.urdf robots/human_planar.urdf"
    assert shipped_urdf_path("human_planar").read_text() == HUMAN.read_text()


def test_human_segments_against_winters_table():
    """Masses, lengths, centres of mass and radii of gyration read back from the URDF through
    Pinocchio, each against the table's fraction."""
    model, _, _ = pin.buildModelsFromUrdf(str(HUMAN))
    jid = {model.names[j]: j for j in range(1, model.njoints)}
    length = {j: float(np.linalg.norm(model.jointPlacements[jid[j]].translation))
              for j in ("j3_knee_rear", "j7_hip_rear", "j5_knee_front", "j6_ankle_front")}
    shank, thigh = length["j3_knee_rear"], length["j7_hip_rear"]  # ankle -> knee, knee -> hip
    assert shank == pytest.approx((HEIGHTS["knee"] - HEIGHTS["ankle"]) * HEIGHT, abs=1e-12)
    assert thigh == pytest.approx((HEIGHTS["hip"] - HEIGHTS["knee"]) * HEIGHT, abs=1e-12)
    assert length["j5_knee_front"] == pytest.approx(thigh, abs=1e-12)
    assert length["j6_ankle_front"] == pytest.approx(shank, abs=1e-12)
    assert sum(model.inertias[j].mass for j in range(1, model.njoints)) == pytest.approx(BODY_MASS, abs=1e-12)

    def check(joint, segment, seg_length, com_from_origin):
        mass, com, gyration = TABLE[segment]
        inertia = model.inertias[jid[joint]]
        assert inertia.mass == pytest.approx(mass * BODY_MASS, rel=1e-12)
        assert float(np.linalg.norm(inertia.lever)) == pytest.approx(com_from_origin(com) * seg_length, rel=1e-12)
        I_G = inertia.inertia[1, 1]  # about the joint axis (the URDF's y)
        assert np.sqrt(I_G / inertia.mass) == pytest.approx(gyration * seg_length, rel=1e-12)

    # the rear leg's links start at the distal end (ankle, knee), the front leg's at the proximal
    check("j2_ankle_rear", "leg", shank, lambda c: 1.0 - c)
    check("j3_knee_rear", "thigh", thigh, lambda c: 1.0 - c)
    check("j4_hip_front", "thigh", thigh, lambda c: c)
    check("j5_knee_front", "leg", shank, lambda c: c)
    check("j7_hip_rear", "hat", (HEIGHTS["shoulder"] - HEIGHTS["hip"]) * HEIGHT, lambda c: c)
    bip = BipModel(HUMAN)
    tip_to_ankle = bip.foot.tip_to_ankle  # the foot's segment: from the ankle to the tip B (docs/model.md)
    check("j1_toe_rear", "foot", tip_to_ankle, lambda c: c)
    check("j6_ankle_front", "foot", tip_to_ankle, lambda c: c)
    assert bip.foot.sole_length == pytest.approx(HEIGHTS["foot_length"] * HEIGHT, abs=1e-12)
    assert bip.foot.ankle_height == pytest.approx(HEIGHTS["ankle"] * HEIGHT, abs=1e-12)


def test_human_planar_kernels_agree_with_pinocchio():
    """The closed forms are built from the human's URDF and checked against Pinocchio's CRBA,
    gravity and frames at random configurations (what every model gets at build)."""
    bip = BipModel(HUMAN)
    chain = PlanarChain(bip)
    assert chain.mass == pytest.approx(BODY_MASS, abs=1e-12)
    chain.check_against(bip, n_samples=8)
    assert bip.trunk_length == pytest.approx((HEIGHTS["shoulder"] - HEIGHTS["hip"]) * HEIGHT, abs=1e-12)
    assert BipModel().trunk_length == pytest.approx(0.75, abs=1e-12)  # BIP's drawn trunk, as before


def test_a_urdf_lacking_a_foot_frame_is_refused_with_its_frames(tmp_path):
    text = generate_urdf(shipped_params("human_planar"))
    text = re.sub(r'  <link name="A6"/>\n  <joint name="A6_frame".*?</joint>\n', "", text, flags=re.S)
    with pytest.raises(FrameNotFound) as err:
        BipModel(write_urdf(tmp_path, text))
    assert err.value.name == "A6" and "B6" in err.value.available
    assert "the feet need A1, B1, A6, B6" in str(err.value)


def test_other_chains_are_refused_with_a_message(tmp_path):
    text = generate_urdf()
    neck = ('  <link name="L8"><inertial><origin xyz="0 0 0"/><mass value="1"/><inertia ixx="0.01" ixy="0" '
            'ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>\n'
            '  <joint name="j8_neck" type="revolute"><parent link="L7"/><child link="L8"/><origin xyz="0.5 0 0"/>'
            '<axis xyz="0 -1 0"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint>\n')
    with pytest.raises(ModelError, match=r"its 8 moving joints .* are not the chain .*seven-link planar biped"):
        BipModel(write_urdf(tmp_path, text.replace("</robot>", neck + "</robot>"), "eight.urdf"))
    # six links: the front foot and its frames gone, the front ankle a fixed end
    six = re.sub(r'  <link name="L6">.*?</link>\n', "", text, flags=re.S)
    six = re.sub(r'  <joint name="j6_ankle_front".*?</joint>\n', "", six, flags=re.S)
    for frame in ("O6", "G6", "A6", "B6", "M6"):
        six = re.sub(rf'  <link name="{frame}"/>\n  <joint name="{frame}_frame".*?</joint>\n', "", six, flags=re.S)
    with pytest.raises(FrameNotFound, match=r"link 'L6' not found.*seven-link planar biped") as err:
        BipModel(write_urdf(tmp_path, six, "six.urdf"))
    assert "L5" in err.value.available


def test_the_configuration_names_its_robot(tmp_path):
    assert load_config().robot.urdf == "bip_planar"
    human = load_config(overrides={"robot": {"urdf": "human_planar"}})
    assert human.robot.urdf_path == shipped_urdf_path("human_planar")
    # a path in a file is relative to the file
    (tmp_path / "robots").mkdir()
    (tmp_path / "robots" / "mine.urdf").write_text(HUMAN.read_text())
    (tmp_path / "gait.toml").write_text('[robot]\nurdf = "robots/mine.urdf"\n')
    cfg = load_config(tmp_path / "gait.toml")
    assert cfg.robot.urdf_path == (tmp_path / "robots" / "mine.urdf").absolute()
    with pytest.raises(ConfigError, match=r"robot\.urdf.*nope\.urdf does not exist"):
        load_config(overrides={"robot": {"urdf": str(tmp_path / "nope.urdf")}})
    # a model of another robot than the configuration's is refused before any solve
    from bip_opt.gait.sequence import cyclic_step_specs

    with pytest.raises(ArgumentError, match="robot.urdf = 'human_planar'"):
        cyclic_step_specs(BipModel(), human)
    dsp, ssp = cyclic_step_specs(BipModel.for_config(human), human)  # the human stands in BIP's postures
    assert (dsp.kind, ssp.kind) == ("dsp", "ssp") and ssp.duration > 0


def test_urdf_flag(tmp_path):
    def bip_opt(*args):
        return subprocess.run([sys.executable, "-m", "bip_opt.cli", *args], capture_output=True, text=True)

    r = bip_opt("walk", "--urdf", str(tmp_path / "nope.urdf"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and "--urdf" in r.stderr and "no such file" in r.stderr
    assert not (tmp_path / "out").exists()
    r = bip_opt("step", "--urdf", "human_planar", "--print-config")
    assert r.returncode == 0 and '[robot]\nurdf = "human_planar"' in r.stdout
    r = bip_opt("model", "--urdf", "human_planar", "--json")
    assert r.returncode == 0 and '"total_mass_kg": 75.0' in r.stdout


def test_the_human_feet_are_one_part():
    """The front foot laid onto the rear one (tip on tip, ankle on ankle) puts heel on heel and
    centre of mass on centre of mass, with the same mass and inertia about the ankle: the URDF
    generator's L6 convention (its centre given along ankle -> tip) holds for the human's numbers."""
    model, _, _ = pin.buildModelsFromUrdf(str(HUMAN))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.zeros(model.nq))

    def xz(name):
        t = data.oMf[model.getFrameId(name)].translation
        return np.array([t[0], t[2]])

    def local(points, tip, ankle):  # coordinates along tip -> ankle and its normal
        e = (xz(ankle) - xz(tip)) / np.linalg.norm(xz(ankle) - xz(tip))
        n = np.array([-e[1], e[0]])
        return np.array([[(xz(p) - xz(tip)) @ e, (xz(p) - xz(tip)) @ n] for p in points])

    rear = local(("A1", "G1", "O2"), "B1", "O2")
    front = local(("A6", "G6", "O6"), "B6", "O6")
    np.testing.assert_allclose(front, rear, rtol=0, atol=1e-12)
    jid = {model.names[j]: j for j in range(1, model.njoints)}
    I_rear, I_front = model.inertias[jid["j1_toe_rear"]], model.inertias[jid["j6_ankle_front"]]
    assert I_front.mass == I_rear.mass
    ankle_rear = np.linalg.norm(xz("O2") - xz("G1"))
    ankle_front = np.linalg.norm(xz("O6") - xz("G6"))
    assert I_front.inertia[1, 1] + I_front.mass * ankle_front**2 == \
        pytest.approx(I_rear.inertia[1, 1] + I_rear.mass * ankle_rear**2, rel=1e-12)


def test_a_configured_robot_round_trips_and_a_relative_path_is_named_as_written(tmp_path, monkeypatch):
    from bip_opt.gait.config import to_toml

    mine = tmp_path / "mine.urdf"
    mine.write_text(HUMAN.read_text())
    monkeypatch.chdir(tmp_path)
    cfg = load_config(overrides={"robot": {"urdf": "mine.urdf"}})  # an override: relative to the working directory
    assert cfg.robot.urdf_path == mine.absolute()
    (tmp_path / "back.toml").write_text(to_toml(cfg))  # as optimized_gait.toml is written
    assert load_config(tmp_path / "back.toml") == cfg
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "gait.toml").write_text('[robot]\nurdf = "mine.urdf"\n')  # a file's: relative to it
    with pytest.raises(ConfigError, match=r"'robot.urdf' = 'mine.urdf'.*does not exist \(relative to .*sub\)"):
        load_config(tmp_path / "sub" / "gait.toml")


def test_results_and_sweep_workers_build_the_recorded_robot():
    from bip_opt.gait.sweep.worker import worker_model
    from bip_opt.viz.results import Results

    cfg = load_config(overrides={"robot": {"urdf": "human_planar"}})
    res = Results(Path("."), {"config": cfg.to_dict()}, [])
    assert res.model().total_mass == pytest.approx(BODY_MASS, abs=1e-12)
    assert Results(Path("."), {"config": {"gait": {}}}, []).model().total_mass == pytest.approx(104.81)  # before
    bip, chain = worker_model(0.0, "human_planar")
    assert bip.total_mass == pytest.approx(BODY_MASS, abs=1e-12) and chain.mass == pytest.approx(BODY_MASS)
    assert worker_model(0.0)[0].total_mass == pytest.approx(104.81)


def test_a_joint_out_of_the_plane_is_refused_by_bip_opt_model(tmp_path):
    """A BIP URDF with the front knee's axis reversed loads in Pinocchio, but its chain is not
    the planar one of absolute angles: ``bip-opt model --urdf`` refuses it (exit 2, one line)."""
    text = generate_urdf()
    i = text.index('<joint name="j5_knee_front"')
    j = text.index("</joint>", i)
    path = write_urdf(tmp_path, text[:i] + text[i:j].replace('<axis xyz="0 -1 0"/>', '<axis xyz="0 1 0"/>') + text[j:],
                  "flipped.urdf")
    r = subprocess.run([sys.executable, "-m", "bip_opt.cli", "model", "--urdf", str(path)], capture_output=True,
                       text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "closed-form planar model differs from Pinocchio's" in r.stderr


def test_a_sweep_of_a_users_urdf_is_its_contents(tmp_path):
    """A shipped robot's file given as a path is that robot's name; a sweep of a user's URDF is
    identified by its contents too, so one edited in place is another sweep."""
    from bip_opt.gait.sweep.grid import sweep_identity

    shipped = shipped_urdf_path("human_planar")  # the installed package's copy (robots/ in a checkout)
    assert load_config(overrides={"robot": {"urdf": str(shipped)}}).robot.urdf == "human_planar"
    assert "sha256" not in sweep_identity(load_config())["robot"]  # as directories made before the table
    mine = tmp_path / "mine.urdf"
    mine.write_text(HUMAN.read_text())
    cfg = load_config(overrides={"robot": {"urdf": str(mine)}})
    before = sweep_identity(cfg)
    mine.write_text(HUMAN.read_text().replace('<mass value="7.5"', '<mass value="7.6"'))
    assert sweep_identity(cfg)["robot"]["sha256"] != before["robot"]["sha256"]


def test_the_export_header_names_the_robot():
    from bip_opt.gait.export import header

    assert f"robot: {HUMAN}" in header(["cyclic_ssp"], 100.0, "d", 0.0, HUMAN).splitlines()
