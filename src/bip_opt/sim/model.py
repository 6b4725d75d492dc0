"""BIP in MuJoCo: an MJCF model generated from the Pinocchio model of the URDF.

The MuJoCo model is the Pinocchio model :attr:`bip_opt.model.BipModel.full` with its
root joint j1 (the rear-foot tip B1 hinged to the ground) replaced by a root free in
the sagittal plane: two slides (world x, z) and the hinge j1, all at B1.  Every other
joint, placement, mass and inertia is copied from Pinocchio, so a MuJoCo configuration
is ``qpos = (x_B1, z_B1, phi_1 .. phi_7)`` with phi Pinocchio's joint angles in URDF chain
order (j1 j2 j3 j7 j4 j5 j6), and ``qvel`` their rates.  The six actuators are motors on
j2 j3 j7 j4 j5 j6 (Pinocchio's sign: the torque of the parent on the child, N m),
bounded by ``limits.torque_Nm``.

Contact: each sole end (heel A, tip B of both feet) carries a sphere of radius
``SimSettings.sphere_radius_m`` whose lowest point is the sole end when the foot is
flat; only these four spheres touch the ground plane, with Coulomb friction
``gait.friction_coefficient``.  The choices of contact softness, time step and solver
are in docs/simulation.md.

The model is generated (:func:`mjcf_xml`), never edited by hand; ``tests/test_sim.py``
checks its masses, inertias, joint placements and axes against Pinocchio's.
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np
import pinocchio as pin

from ..model import BipModel

#: the sole ends: (sphere name, Pinocchio frame of the end, frame of the ankle it faces)
CONTACTS = (("A1", "A1", "O2"), ("B1", "B1", "O2"), ("A6", "A6", "O6"), ("B6", "B6", "O6"))
#: the three root joints that replace j1's anchoring to the ground
ROOT_JOINTS = ("root_x", "root_z")


@dataclass(frozen=True)
class SimSettings:
    """How the robot is simulated (docs/simulation.md gives each default's reason).

    Attributes
    ----------
    timestep_s : float
        MuJoCo's integration step (s).
    contact_timeconst_s, contact_dampratio : float
        MuJoCo's ``solref`` of the foot contacts: the time constant (s) and damping ratio
        of the contact's spring-damper in MuJoCo's soft-constraint model.
    sphere_radius_m : float
        Radius of the contact spheres at the sole ends (m).
    kp_Nm_rad, kd_Nms_rad : float
        Joint-space PD gains of the tracking controller (N m/rad, N m s/rad), the same on
        the six actuated joints.
    friction_coefficient : float
        Coulomb friction of the foot contacts (the gait's ``gait.friction_coefficient``).
    torque_Nm : float
        Actuator bound (the gait's ``limits.torque_Nm``).
    """

    timestep_s: float = 5e-4
    contact_timeconst_s: float = 4e-3
    contact_dampratio: float = 1.0
    sphere_radius_m: float = 2e-3
    kp_Nm_rad: float = 1000.0
    kd_Nms_rad: float = 40.0
    friction_coefficient: float = 0.5
    torque_Nm: float = 250.0

    @classmethod
    def from_config(cls, cfg) -> "SimSettings":
        """From a validated :class:`bip_opt.gait.config.GaitConfig` (its ``[simulation]``
        table, ``gait.friction_coefficient`` and ``limits.torque_Nm``)."""
        sim = cfg.simulation
        return cls(sim.timestep_s, sim.contact_timeconst_s, sim.contact_dampratio, sim.sphere_radius_m,
                   sim.kp_Nm_rad, sim.kd_Nms_rad, cfg.gait.friction_coefficient, cfg.limits.torque_Nm)


def _fmt(v) -> str:
    return " ".join(repr(float(x)) for x in np.atleast_1d(v))


def _quat(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix."""
    c = pin.Quaternion(R).coeffs()  # (x, y, z, w)
    return np.array([c[3], c[0], c[1], c[2]])


def _sphere_centre(bip: BipModel, end: str, ankle: str, radius: float) -> tuple[int, np.ndarray]:
    """(Pinocchio joint, centre in that joint's frame) of the sphere at a sole end: the
    end moved by the radius along the sole's normal towards the ankle."""
    m = bip.full
    d = m.createData()
    pin.framesForwardKinematics(m, d, np.zeros(m.nq))
    f_end = m.frames[m.getFrameId(end)]
    heel, tip = ("A1", "B1") if end.endswith("1") else ("A6", "B6")
    p = {n: d.oMf[m.getFrameId(n)].translation for n in (heel, tip, ankle)}
    along = (p[tip] - p[heel]) / np.linalg.norm(p[tip] - p[heel])
    n = np.cross(along, [0.0, 1.0, 0.0])
    if n @ (p[ankle] - p[heel]) < 0:
        n = -n
    oMj = d.oMi[f_end.parentJoint]
    centre_world = p[end] + radius * n
    return f_end.parentJoint, oMj.actInv(centre_world)


def mjcf_xml(bip: BipModel, settings: SimSettings) -> str:
    """The MJCF text of BIP on flat ground (see the module's docstring).

    Parameters
    ----------
    bip : BipModel
    settings : SimSettings

    Returns
    -------
    str
        An MJCF document; ``mujoco.MjModel.from_xml_string`` compiles it.
    """
    m = bip.full
    s = settings
    mu = s.friction_coefficient
    solref = f"{s.contact_timeconst_s!r} {s.contact_dampratio!r}"
    visuals = {}
    for g in bip.visual_model.geometryObjects:
        visuals.setdefault(g.parentJoint, []).append(g)
    spheres = {}
    for name, end, ankle in CONTACTS:
        j, c = _sphere_centre(bip, end, ankle, s.sphere_radius_m)
        spheres.setdefault(j, []).append((name, c))
    children = {j: [k for k in range(1, m.njoints) if m.parents[k] == j] for j in range(m.njoints)}

    def body(j: int, indent: str) -> list[str]:
        M = m.jointPlacements[j]
        lines = [f'{indent}<body name="{m.frames[m.getFrameId(_link_of(m, j))].name}" '
                 f'pos="{_fmt(M.translation)}" quat="{_fmt(_quat(M.rotation))}">']
        inner = indent + "  "
        if j == 1:
            for rj, axis in zip(ROOT_JOINTS, ("1 0 0", "0 0 1")):
                lines.append(f'{inner}<joint name="{rj}" type="slide" axis="{axis}" limited="false"/>')
        axis = m.joints[j].extract().axis if hasattr(m.joints[j].extract(), "axis") else None
        axis = np.asarray(axis if axis is not None else [0.0, -1.0, 0.0], dtype=float)
        lines.append(f'{inner}<joint name="{m.names[j]}" type="hinge" axis="{_fmt(axis)}" limited="false"/>')
        I = m.inertias[j]
        C = I.inertia
        lines.append(f'{inner}<inertial pos="{_fmt(I.lever)}" mass="{I.mass!r}" '
                     f'fullinertia="{_fmt([C[0, 0], C[1, 1], C[2, 2], C[0, 1], C[0, 2], C[1, 2]])}"/>')
        for g in visuals.get(j, []):
            P = g.placement
            rgba = _fmt(g.meshColor)
            lines.append(f'{inner}<geom name={quoteattr("vis_" + g.name)} type="box" '
                         f'size="{_fmt(g.geometry.halfSide)}" pos="{_fmt(P.translation)}" '
                         f'quat="{_fmt(_quat(P.rotation))}" rgba="{rgba}" contype="0" conaffinity="0" group="1" '
                         f'mass="0"/>')
        for name, c in spheres.get(j, []):
            lines.append(f'{inner}<geom name="{name}" type="sphere" size="{s.sphere_radius_m!r}" pos="{_fmt(c)}" '
                         f'contype="1" conaffinity="0" condim="3" friction="{mu!r} 0.005 0.0001" '
                         f'solref="{solref}" rgba="0.1 0.1 0.1 1" group="2" mass="0"/>')
        for k in children[j]:
            lines.extend(body(k, inner))
        lines.append(f"{indent}</body>")
        return lines

    act = [m.names[j] for j in range(2, m.njoints)]
    gx, gy = (float(v) for v in bip.gravity_vector)  # the ground's frame: on a slope gravity is turned, not the ground
    gravity = f"0 0 {gy!r}" if gx == 0.0 else f"{gx!r} 0 {gy!r}"
    out = [
        "<!-- Generated by bip_opt.sim.model.mjcf_xml from the Pinocchio model of "
        f"{bip.urdf_path.name}; do not edit. -->",
        '<mujoco model="bip_planar">',
        '  <compiler angle="radian" autolimits="true" inertiafromgeom="false" boundmass="0" boundinertia="0"/>',
        f'  <option timestep="{s.timestep_s!r}" gravity="{gravity}" integrator="implicitfast" '
        'cone="elliptic" impratio="10" solver="Newton" iterations="200" tolerance="1e-10"/>',
        '  <visual><global offwidth="1280" offheight="720"/></visual>',
        "  <worldbody>",
        '    <light name="sun" pos="0 -3 4" dir="0 0.6 -0.8" directional="true"/>',
        f'    <geom name="ground" type="plane" size="0 0 0.05" contype="0" conaffinity="1" condim="3" '
        f'friction="{mu!r} 0.005 0.0001" solref="{solref}" rgba="0.75 0.75 0.75 1"/>',
    ]
    out.extend(body(1, "    "))
    out.append("  </worldbody>")
    out.append("  <actuator>")
    for name in act:
        out.append(f'    <motor name="{name}" joint="{name}" gear="1" ctrlrange="{-s.torque_Nm!r} {s.torque_Nm!r}"/>')
    out.append("  </actuator>")
    out.append("</mujoco>")
    return "\n".join(out) + "\n"


def _link_of(m: pin.Model, j: int) -> str:
    """The URDF link whose body frame is joint j's child."""
    for f in m.frames:
        if f.type == pin.FrameType.BODY and f.parentJoint == j:
            return f.name
    raise KeyError(j)


@dataclass(frozen=True)
class SimModel:
    """The compiled MuJoCo model and the indices the simulator uses (built once).

    Attributes
    ----------
    bip : BipModel
    settings : SimSettings
    xml : str
    model : mujoco.MjModel
    hinge_qpos : ndarray of int, shape (7,)
        qpos addresses of j1 j2 j3 j7 j4 j5 j6 (Pinocchio order).
    root_qpos : ndarray of int, shape (2,)
        qpos addresses of the x and z slides.
    contact_geoms : dict
        Sphere name ("A1", "B1", "A6", "B6") -> geom id.
    ground : int
        Ground geom id.
    """

    bip: BipModel
    settings: SimSettings
    xml: str
    model: object
    hinge_qpos: np.ndarray
    root_qpos: np.ndarray
    contact_geoms: dict
    ground: int

    @classmethod
    def build(cls, bip: BipModel, settings: SimSettings) -> "SimModel":
        import mujoco

        xml = mjcf_xml(bip, settings)
        model = mujoco.MjModel.from_xml_string(xml)
        adr = lambda name: int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])  # noqa: E731
        hinges = np.array([adr(bip.full.names[j]) for j in range(1, bip.full.njoints)])
        root = np.array([adr(n) for n in ROOT_JOINTS])
        geoms = {n: int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)) for n, _, _ in CONTACTS}
        ground = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ground"))
        return cls(bip, settings, xml, model, hinges, root, geoms, ground)

    # -- state maps (MuJoCo qpos/qvel share their addresses: every joint is 1-dof) --------
    def set_state(self, data, root_xz, phi, root_v, phidot) -> None:
        """Write (x_B1, z_B1, phi) and their rates into MuJoCo's ``data``."""
        data.qpos[self.root_qpos] = root_xz
        data.qpos[self.hinge_qpos] = phi
        data.qvel[self.root_qpos] = root_v
        data.qvel[self.hinge_qpos] = phidot

    def get_state(self, data):
        """(root (x, z), phi (7,), root velocity (2,), phidot (7,)) of MuJoCo's ``data``."""
        return (data.qpos[self.root_qpos].copy(), data.qpos[self.hinge_qpos].copy(),
                data.qvel[self.root_qpos].copy(), data.qvel[self.hinge_qpos].copy())
