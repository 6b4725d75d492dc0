"""The MuJoCo simulation (bip_opt.sim): the model against Pinocchio's, the leg swap, the
figures of merit on a made-up trace, a standing robot, the default walk end to end and
bad input."""

import json
import math
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

mujoco = pytest.importorskip("mujoco")

from bip_opt.gait.config import load_config  # noqa: E402
from bip_opt.gait.transitions import TransitionState, point_velocity, standing_state, static_reactions  # noqa: E402
from bip_opt.gait.transitions import static_torques  # noqa: E402
from bip_opt.sim.model import SimModel, SimSettings  # noqa: E402
from bip_opt.sim.run import (  # noqa: E402
    Kinematics, PhaseTrace, PlannedPhase, phase_metrics, planned_state, simulate_phase, swap_roles,
)
from fake_results import make_fake_results  # noqa: E402


@pytest.fixture(scope="module")
def sm(bip):
    return SimModel.build(bip, SimSettings.from_config(load_config()))


def _body(m, name):
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)


def test_model_masses_inertias_and_joints_are_pinocchio_s(bip, sm):
    m, pm = sm.model, bip.full
    assert m.nq == m.nv == 9 and m.nu == 6
    assert abs(m.body_mass.sum() - bip.total_mass) < 1e-12
    for j in range(1, pm.njoints):
        link = pm.frames[[f.parentJoint == j and f.type == pin.FrameType.BODY for f in pm.frames].index(True)].name
        b = _body(m, link)
        I = pm.inertias[j]
        assert abs(m.body_mass[b] - I.mass) < 1e-12, link
        np.testing.assert_allclose(m.body_ipos[b], I.lever, atol=1e-12, err_msg=link)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.body_iquat[b])
        R = R.reshape(3, 3)
        np.testing.assert_allclose(R @ np.diag(m.body_inertia[b]) @ R.T, I.inertia, atol=1e-12, err_msg=link)
        M = pm.jointPlacements[j]
        np.testing.assert_allclose(m.body_pos[b], M.translation, atol=1e-12, err_msg=link)
        Rb = np.zeros(9)
        mujoco.mju_quat2Mat(Rb, m.body_quat[b])
        np.testing.assert_allclose(Rb.reshape(3, 3), M.rotation, atol=1e-12, err_msg=link)
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, pm.names[j])
        np.testing.assert_allclose(m.jnt_axis[jid], pm.joints[j].extract().axis, atol=1e-12)
        assert m.jnt_bodyid[jid] == b
    # actuators: the six torques in URDF chain order, bounded by limits.torque_Nm
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    assert names == [pm.names[j] for j in range(2, pm.njoints)]
    np.testing.assert_array_equal(m.actuator_ctrlrange, np.tile([-250.0, 250.0], (6, 1)))


def test_forward_kinematics_agree_with_pinocchio(bip, sm, rng):
    m = sm.model
    d = mujoco.MjData(m)
    kin = Kinematics(bip)
    for _ in range(5):
        phi = rng.uniform(-2, 2, 7)
        root = rng.uniform(-1, 1, 2)
        sm.set_state(d, root, phi, np.zeros(2), np.zeros(7))
        mujoco.mj_kinematics(m, d)
        pd = bip.full.createData()
        pin.forwardKinematics(bip.full, pd, phi)
        for j in range(1, bip.full.njoints):
            link = bip.full.frames[[f.parentJoint == j and f.type == pin.FrameType.BODY
                                    for f in bip.full.frames].index(True)].name
            b = _body(m, link)
            np.testing.assert_allclose(d.xpos[b], pd.oMi[j].translation + [root[0], 0, root[1]], atol=1e-12)
            np.testing.assert_allclose(d.xmat[b].reshape(3, 3), pd.oMi[j].rotation, atol=1e-12)
        # the contact spheres sit one radius inside the sole ends
        pts = kin.points(root, phi)
        r = sm.settings.sphere_radius_m
        for c, g in sm.contact_geoms.items():
            centre = d.geom_xpos[g][[0, 2]]
            assert abs(np.linalg.norm(centre - pts[c]) - r) < 1e-12


def test_swap_roles_keeps_every_point_and_its_velocity(bip, rng):
    kin = Kinematics(bip)
    theta = np.array([2.70, 1.03, 1.64, -1.03, -1.34, -2.47, 1.57]) + rng.normal(0, 0.05, 7)
    theta_dot = rng.normal(0, 1.0, 7)
    root, root_v = np.array([0.3, 0.01]), np.array([0.2, -0.1])
    phi, phidot = bip.dsp.phi_from_theta(theta), bip.dsp.phidot_from_thetadot(theta_dot)
    new = swap_roles(bip, kin, root, phi, root_v, phidot)
    before, after = kin.points(root, phi), kin.points(new[0], new[1])
    for old, now in (("A6", "A1"), ("B6", "B1"), ("A1", "A6"), ("B1", "B6"), ("hip", "hip")):
        np.testing.assert_allclose(after[now], before[old], atol=1e-12, err_msg=f"{old} -> {now}")

    def velocity(r_v, ph, phd, name):
        th, thd = bip.dsp.theta_from_phi(ph), bip.dsp.thetadot_from_phidot(phd)
        return r_v + point_velocity(bip, TransitionState("x", th, thd), name)

    for old, now in (("A6", "A1"), ("A1", "A6"), ("B1", "B6"), ("hip", "hip")):
        np.testing.assert_allclose(velocity(new[2], new[1], new[3], now), velocity(root_v, phi, phidot, old),
                                   atol=1e-12, err_msg=f"{old} -> {now}")


def _trace(n=100, dt=1e-3):
    t = dt * np.arange(1, n + 1)
    zeros = np.zeros((n, 7))
    contacts = ("A1", "B1", "A6", "B6")
    normal = {c: np.full(n, 100.0) for c in contacts}
    normal["B1"][20:45] = 0.0  # a held contact without force for 25 ms
    normal["A6"][:] = 0.0
    normal["A6"][60:63] = 50.0  # an unplanned touch of 3 ms
    x = {c: np.zeros(n) for c in contacts}
    x["A1"] = np.linspace(0, 3e-3, n)  # slides 3 mm
    held = {c: np.array([c in ("A1", "B1")] * n) for c in contacts}
    phi = zeros.copy()
    phi[:, 3] = np.linspace(0, 0.1, n)  # one joint drifts to 0.1 rad
    return PhaseTrace("p", "ssp", t, phi, zeros, np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2)),
                      np.full(n, math.pi / 2), np.full(n, math.pi / 2), np.zeros((n, 6)), np.zeros((n, 6)),
                      np.zeros((n, 6), bool), normal, {c: np.full(n, 100.0) * held[c][0] for c in contacts},
                      {c: np.zeros(n) for c in contacts}, x, held, {c: np.zeros(n) for c in contacts})


def test_phase_metrics_on_a_made_up_trace():
    dt = 1e-3
    m = phase_metrics(_trace(dt=dt), dt)
    assert m["max_slip_m"]["A1"] == pytest.approx(3e-3)
    assert m["max_slip_m"]["B1"] == 0.0
    assert m["longest_contact_lost_s"]["B1"] == pytest.approx(0.025)
    assert m["longest_contact_lost_s"]["A1"] == 0.0
    assert m["unplanned_contact_s"]["A6"] == pytest.approx(0.003)
    assert m["max_joint_error_deg"] == pytest.approx(math.degrees(0.1))
    # the first sample beyond 0.05 rad: phi = 0.1 k / 99 > 0.05 from k = 50, t = 0.051 s
    assert m["joint_drift_s"] == pytest.approx(0.051)
    assert m["normal_force_rel_rms"]["rear"] == pytest.approx(np.sqrt(25 * 100.0 ** 2 / 100) / 200.0)


def test_a_standing_robot_stays_put(bip, sm):
    """The start posture held 1 s with its static torques and the PD: the stance foot
    does not slide (< 0.1 mm) and carries the weight."""
    cfg = load_config()
    st = standing_state(bip, cfg, "start")
    ph = PlannedPhase.standing(st.theta, static_torques(bip, st), static_reactions(bip, st), 1.0)
    kin = Kinematics(bip)
    trace, _ = simulate_phase(sm, kin, ph, planned_state(bip, ph, 0.0), kp=sm.settings.kp_Nm_rad,
                              kd=sm.settings.kd_Nms_rad, standing_hip_z=1.0)
    m = phase_metrics(trace, sm.model.opt.timestep)
    assert not m["fell"]
    assert m["max_slip_m"]["A1"] < 1e-4 and m["max_slip_m"]["B1"] < 1e-4
    assert np.linalg.norm(trace.hip[-1] - trace.hip[0]) < 1e-4
    total = sum(trace.normal[c][-200:].mean() for c in trace.normal)
    assert total == pytest.approx(bip.total_mass * bip.gravity, rel=1e-3)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "bip_opt.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def test_the_default_walk_in_mujoco(walk, tmp_path):
    """The whole default walk played in MuJoCo with PD tracking, through the CLI: every
    phase simulated, no fall, the exit code and simulation.json agree on success."""
    _, summary, out = walk
    assert summary["success"]
    sim = tmp_path / "sim"
    r = _cli("simulate", out, "--out", sim)
    assert r.returncode in (0, 1), r.stderr
    rep = json.loads((sim / "simulation.json").read_text())
    assert (r.returncode == 0) == rep["success"]
    assert [p["name"] for p in rep["phases"]] == summary["sequence"]
    for p in rep["phases"]:
        assert not p["fell"], p["fell_reason"]
        assert (p["failed"] == []) == all(
            (max(v.values()) if isinstance(v, dict) and v else v or 0.0) <= lim
            for k, lim in rep["criteria"].items() for v in [p[k]])
    cyclic = {p["name"]: p for p in rep["phases"]}
    # the tracked cyclic step: joints within the criterion, no slip beyond it
    for name in ("cyclic_dsp", "cyclic_ssp"):
        assert cyclic[name]["max_joint_error_deg"] <= 2.0
        assert cyclic[name]["max_slip_all_m"] <= 2e-3
    for f in ("tracking.png", "contacts.png", "torques.png", "simulation.npz", "simulation.html"):
        assert (sim / f).stat().st_size > 0
    if "video skipped" not in r.stderr:
        assert (sim / "simulation.mp4").stat().st_size > 0 and (sim / "simulation.gif").stat().st_size > 0


def test_bad_input_exits_2_naming_it(tmp_path):
    fake = make_fake_results(tmp_path / "fake", not_converged=("cyclic_dsp",))
    r = _cli("simulate", fake, "--out", tmp_path / "s")
    assert r.returncode == 2 and "cyclic_dsp" in r.stderr and "did not converge" in r.stderr, r.stderr
    assert not (tmp_path / "s").exists()
    r = _cli("simulate", tmp_path / "nowhere")
    assert r.returncode == 2 and "nowhere" in r.stderr
    taken = tmp_path / "a_file"
    taken.write_text("mine")
    r = _cli("simulate", make_fake_results(tmp_path / "fake3"), "--out", taken)
    assert r.returncode == 2 and "it exists and is a regular file, not a directory" in r.stderr, r.stderr
    assert taken.read_text() == "mine"
    bad = tmp_path / "bad.toml"
    bad.write_text("[simulation]\ntimestep_s = -1.0\n")
    fake = make_fake_results(tmp_path / "fake2")
    r = _cli("simulate", fake, "--config", bad, "--out", tmp_path / "s2")
    assert r.returncode == 2 and "simulation.timestep_s" in r.stderr and "-1" in r.stderr, r.stderr
    assert not (tmp_path / "s2").exists()


def test_export_columns_units_and_replay(walk, tmp_path, bip):
    """bip-opt export at 1 kHz: every column named with its unit in the header, the plan's
    angles at the nodes, the controls' jumps kept, and the cyclic step replayed from the
    exported torques (linear between the rows) within 1e-3 rad."""
    from bip_opt.gait.export import columns
    from bip_opt.gait.replay import replay_samples
    from bip_opt.viz.results import load

    _, _, out = walk
    csv = tmp_path / "ref.csv"
    r = _cli("export", out, "--rate", 1000, "--out", csv)
    assert r.returncode == 0, r.stderr
    head = [line[2:] for line in csv.read_text().splitlines() if line.startswith("# ")]
    names = [c for c, _, _ in columns()]
    for name, unit, _ in columns():
        assert any(line.startswith(f"  {name} [{unit}]:") for line in head), name
    assert head[-1] == ",".join(names)
    data = np.loadtxt(csv, delimiter=",")
    assert data.shape[1] == len(names)
    npz = tmp_path / "ref.npz"
    assert _cli("export", out, "--format", "npz", "--out", npz).returncode == 0
    with np.load(npz) as z:
        np.testing.assert_array_equal(z["data"], data)  # the CSV keeps 17 digits: exact
        assert list(z["columns"]) == names
    col = {c: i for i, c in enumerate(names)}
    res = load(out)
    t = data[:, col["t"]]
    assert np.all(np.diff(t) >= 0) and np.diff(t).max() <= 1e-3 + 1e-12
    for k, p in enumerate(res.phases):
        rows = data[data[:, col["phase"]] == k]
        assert rows[0, 0] == p["t"][0] and rows[-1, 0] == pytest.approx(p["t"][-1], abs=1e-12)
        # at the nodes the export is the plan
        q = rows[:, col["q_j1_toe_rear"]:col["q_j1_toe_rear"] + 7]
        on = np.isin(rows[:, 0], p["t"])
        for i in np.flatnonzero(on)[:5]:
            j = np.flatnonzero(p["t"] == rows[i, 0])[0]
            np.testing.assert_allclose(q[i], bip.dsp.phi_from_theta(p["theta"][j]), atol=1e-8)
        if p["kind"] == "dsp":  # the heel-rocker switch: two rows, the torques' jump between them
            s = float(p["switch_time"])
            at = np.flatnonzero(rows[:, 0] == s)
            assert at.size == 2
            tau = rows[:, col["tau_j2_ankle_rear"]:col["tau_j2_ankle_rear"] + 6]
            assert np.abs(tau[at[1]] - tau[at[0]]).max() > 1.0
        if k > 0:  # the physical joints are continuous across every phase boundary, the swaps included
            prev = data[data[:, col["phase"]] == k - 1][-1]
            assert prev[0] == rows[0, 0]
            for pre in ("", "d"):
                cols = [col[pre + c] for c in ("A_ankle", "A_knee", "A_hip", "B_hip", "B_knee", "B_ankle")]
                assert np.abs(rows[0, cols] - prev[cols]).max() < 1e-6, (p["name"], pre)
            if prev[col["stance_leg"]] != rows[0, col["stance_leg"]]:  # while the roles' columns jump
                roles = [col[c] for c in names if c.startswith("q_j")][1:]
                assert np.abs(rows[0, roles] - prev[roles]).max() > 0.1
        if p["name"].startswith("cyclic"):
            taus = rows[:, col["tau_j2_ankle_rear"]:col["tau_j2_ankle_rear"] + 6]
            front = rows[:, [col["front_T"], col["front_N_A"], col["front_N_B"]]]
            dev = replay_samples(bip, p, rows[:, 0], taus, front)["max_angle_deviation_rad"]
            assert dev <= 1e-3, (p["name"], dev)


def test_export_bad_input_exits_2(tmp_path, walk):
    _, _, out = walk
    for rate in (0, -5):
        r = _cli("export", out, "--rate", rate, "--out", tmp_path / "x.csv")
        assert r.returncode == 2 and "--rate" in r.stderr and str(rate) in r.stderr, r.stderr
        assert not (tmp_path / "x.csv").exists()
    fake = make_fake_results(tmp_path / "fake", not_converged=("cyclic_ssp",))
    r = _cli("export", fake, "--out", tmp_path / "y.csv")
    assert r.returncode == 2 and "cyclic_ssp" in r.stderr
    assert not (tmp_path / "y.csv").exists()


def test_the_simulated_robot_in_meshcat_is_placed_as_the_plan(walk, bip):
    """A "simulated" motion that is the plan itself is drawn exactly where the plan's
    robot is drawn, frame by frame (frame times between and on its samples)."""
    from bip_opt.viz.results import load
    from bip_opt.viz.meshcat_view import _simulated_poses, _visual_objects

    _, _, out = walk
    p = load(out).phases[1]  # cyclic_dsp
    objects = _visual_objects(bip)
    keep = np.concatenate([[True], np.diff(p["t"]) > 0])
    t = p["t"][keep]
    phi = np.array([bip.dsp.phi_from_theta(th) for th in p["theta"][keep]])
    root = np.tile([float(p["origin_x"]), 0.0], (t.size, 1))
    frames = np.concatenate([t[::7], t[:-1:7] + 0.5 * np.diff(t)[::7]])  # on samples, and between them
    poses = _simulated_poses(bip, objects, (t, root, phi), frames)
    model, data = bip.full, bip.full.createData()
    for ft, pose in zip(frames, poses):
        i = np.flatnonzero(t <= ft + 1e-12)[-1]  # the sample at or before the frame time
        pin.forwardKinematics(model, data, phi[i])
        shift = np.eye(4)
        shift[0, 3] = root[i, 0]
        for (_, j, M, _, _), T in zip(objects, pose):
            np.testing.assert_allclose(T, shift @ data.oMi[j].homogeneous @ M, atol=1e-12)


def test_without_offscreen_opengl_the_video_is_skipped_with_a_message(walk, tmp_path):
    import os

    _, _, out = walk
    env = dict(os.environ, MUJOCO_GL="osmesa")  # no OSMesa here: rendering cannot start
    r = subprocess.run([sys.executable, "-m", "bip_opt.cli", "simulate", str(out), "--out", str(tmp_path / "s"),
                        "--no-html"], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode in (0, 1), r.stderr
    assert "Traceback" not in r.stderr
    if "video skipped" in r.stderr:
        assert not (tmp_path / "s" / "simulation.mp4").exists()
    else:  # a machine with OSMesa renders
        assert (tmp_path / "s" / "simulation.mp4").exists()
    assert (tmp_path / "s" / "simulation.json").exists()


def test_the_simulation_table_is_not_part_of_a_sweeps_identity():
    """A sweep directory made before the [simulation] table existed, or with other simulation
    settings, holds the same solutions: resuming it is not refused for that."""
    from bip_opt.gait.sweep import sweep_identity

    a, b = load_config(), load_config(overrides={"simulation": {"kp_Nm_rad": 10.0}})
    assert a != b
    assert sweep_identity(a) == sweep_identity(b) and "simulation" not in sweep_identity(a)
