"""The robot model: URDF loaded into Pinocchio, the paper's coordinates, the phases.

Model/data split in the manner of Pinocchio: :class:`BipModel` and its
:class:`PhaseModel` objects are built once and never mutated; scratch buffers live in
data objects created by the kernels (:mod:`bip_opt.dynamics`).

Coordinates
-----------
* Paper (absolute) angles theta_1..theta_7 (eq. 1): theta_i is the angle from X0 to
  x_i, counter-clockwise.  They are the configuration q of every kernel.
* Pinocchio's joint angles phi (relative, in URDF chain order
  j1, j2, j3, j7, j4, j5, j6).  The chain is serial, so the absolute angle of a body is
  the cumulative sum of phi along it; theta = S phi + offset with S constant.
* Momenta and generalized forces transform covariantly: p_theta = S^-T p_phi,
  Q_theta = S^-T tau_phi, M_theta = S^-T M_phi S^-1.

Phases
------
* ``ssp``: single support, stance foot L1 flat (theta_1 = pi - beta, eq. 2), six
  degrees of freedom theta_2..theta_7, all actuated.
* ``dsp``: double support, L1 rotating about its tip B1 (tau_1 = 0), seven degrees of
  freedom theta_1..theta_7; the front foot's closure (eqs 3-5) is imposed by the
  constraint kernels, its reactions lambda being extra controls.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from .errors import ArgumentError, BipOptError, FrameNotFound, ModelError, check_shape
from .urdf import ACTUATED_JOINTS, CHAIN, default_urdf_path

#: Paper index (0-based: theta_1 -> 0) of each URDF joint's child link.
JOINT_TO_PAPER = {
    "j1_toe_rear": 0,
    "j2_ankle_rear": 1,
    "j3_knee_rear": 2,
    "j7_hip_rear": 6,
    "j4_hip_front": 3,
    "j5_knee_front": 4,
    "j6_ankle_front": 5,
}

#: Names of the six actuated joints' torques in the paper (Figure 7) and the sign that
#: turns Pinocchio's torque (parent on child) into the paper's T_ij (link L_i on L_j,
#: trunk side on foot side).
PAPER_TORQUE_NAMES = ("T21", "T32", "T73", "T74", "T45", "T56")
PAPER_TORQUE_SIGNS = np.array([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])

REQUIRED_LINKS = ("ground", "L1", "L2", "L3", "L4", "L5", "L6", "L7")
#: what a robot must be (the messages of a URDF that is not)
CHAIN_HINT = ("a seven-link planar biped with feet: links L1 (rear foot) .. L7 (trunk) in the paper's order, "
              "seven revolute joints from the rear foot's tip, named as in docs/model.md")
REQUIRED_FRAMES = (
    "O1", "O2", "O3", "O4", "O5", "O6", "O7",
    "G1", "G2", "G3", "G4", "G5", "G6", "G7",
    "A1", "B1", "A6", "B6", "M1", "M6", "hip",
)  # fmt: skip


def _planar(model: pin.Model, data: pin.Data, fid: int) -> np.ndarray:
    t = data.oMf[fid].translation
    return np.array([t[0], t[2]])


@dataclass(frozen=True, eq=False)
class FootTriangle:
    """Foot geometry read back from the URDF frames (m, rad)."""

    sole_length: float  # l = |A B|
    tip_to_ankle: float  # |B O|
    heel_to_ankle: float  # |A O|
    ankle_height: float
    alpha: float  # angle at the heel A
    beta: float  # angle at the tip B
    gamma: float  # angle at the ankle O


class PhaseModel:
    """Pinocchio model of one contact phase in the paper's coordinates.

    Attributes
    ----------
    kind : {"ssp", "dsp"}
    nq : int
        Degrees of freedom (6 in SSP, 7 in DSP).
    paper_index : ndarray of int, shape (nq,)
        Which theta_i (0-based) the configuration holds.
    S : ndarray, shape (nq, nq)
        theta = S @ phi + offset.
    S_inv : ndarray, shape (nq, nq)
    offset : ndarray, shape (nq,)
        rad.
    B : ndarray, shape (nq, 6)
        Actuation matrix in paper coordinates: Q = B @ tau, tau the six URDF joint
        torques (N m, Pinocchio sign: parent on child).
    model, model0 : pinocchio.Model
        The phase's model, and a gravity-free copy for M^-1 p and its derivatives.
    """

    def __init__(self, kind: str, model: pin.Model, paper_index, theta_fixed=None):
        self.kind = kind
        self.model = model
        self.model0 = pin.Model(model)
        self.model0.gravity.linear[:] = 0.0
        self.nq = model.nq
        self.paper_index = np.asarray(paper_index, dtype=int)
        n = self.nq
        lower = np.tril(np.ones((n, n)))
        # joint k's child body sits at paper index JOINT_TO_PAPER[name]; in chain order
        # its absolute angle is the cumulative sum of phi up to k.
        names = [model.names[j] for j in range(1, model.njoints)]
        perm = np.zeros((n, n))
        for k, name in enumerate(names):
            row = int(np.where(self.paper_index == JOINT_TO_PAPER[name])[0][0])
            perm[row, k] = 1.0
        self.S = perm @ lower
        self.S_inv = np.linalg.inv(self.S)
        self.offset = np.zeros(n) if theta_fixed is None else np.full(n, float(theta_fixed))
        act = [k for k, name in enumerate(names) if name in ACTUATED_JOINTS]
        if len(act) != 6:
            raise ModelError(f"expected 6 actuated joints, found {len(act)} in {names}")
        B_phi = np.zeros((n, 6))
        for col, k in enumerate(act):
            B_phi[k, col] = 1.0
        self.B_phi = B_phi
        self.B = self.S_inv.T @ B_phi
        self.joint_names = tuple(names)
        self.frame_ids = {
            f.name: i for i, f in enumerate(model.frames) if f.name in REQUIRED_FRAMES
        }
        for arr in (self.S, self.S_inv, self.offset, self.B, self.B_phi, self.paper_index):
            arr.setflags(write=False)

    # --- coordinate maps -------------------------------------------------------------
    def phi_from_theta(self, theta: np.ndarray) -> np.ndarray:
        """Pinocchio joint angles (rad) from paper angles theta (rad), shape (nq,)."""
        check_shape(f"{self.kind} configuration theta", theta, (self.nq,))
        return self.S_inv @ (theta - self.offset)

    def theta_from_phi(self, phi: np.ndarray) -> np.ndarray:
        """Paper angles theta (rad) from Pinocchio joint angles phi (rad), shape (nq,)."""
        check_shape(f"{self.kind} joint angles phi", phi, (self.nq,))
        return self.S @ phi + self.offset

    def phidot_from_thetadot(self, thetadot):
        check_shape(f"{self.kind} velocity", thetadot, (self.nq,))
        return self.S_inv @ thetadot

    def thetadot_from_phidot(self, phidot):
        check_shape(f"{self.kind} joint velocity", phidot, (self.nq,))
        return self.S @ phidot

    def p_phi_from_p_theta(self, p):
        """Momentum conjugate to phi from the one conjugate to theta (N m s)."""
        check_shape(f"{self.kind} momentum", p, (self.nq,))
        return self.S.T @ p

    def p_theta_from_p_phi(self, p_phi):
        check_shape(f"{self.kind} joint momentum", p_phi, (self.nq,))
        return self.S_inv.T @ p_phi

    def Q_theta_from_tau_phi(self, tau_phi):
        """Generalized force conjugate to theta from joint torques (N m)."""
        check_shape(f"{self.kind} joint torque", tau_phi, (self.nq,))
        return self.S_inv.T @ tau_phi

    def tau_phi_from_Q_theta(self, Q):
        check_shape(f"{self.kind} generalized force", Q, (self.nq,))
        return self.S.T @ Q

    def frame_id(self, name: str) -> int:
        try:
            return self.frame_ids[name]
        except KeyError:
            raise FrameNotFound(name, self.frame_ids) from None


def _load_urdf(path: Path):
    """(model, visual model) of a URDF file, every failure a :class:`ModelError` naming it.

    The file is checked first (a regular file of at most 4 MiB, well-formed XML whose
    root element is ``<robot>``), so that urdfdom's C++ parser never sees an empty or
    foreign file: it prints its own error lines on the process's stderr before failing.
    What it prints while loading is captured and, if it fails, put in the message.
    """
    import tempfile
    import xml.etree.ElementTree as ET

    from .io import read_input_file

    if not path.exists():
        raise ModelError(f"URDF file not found: {path}")
    try:
        data = read_input_file(path, "urdf")
    except BipOptError as exc:
        raise ModelError(f"cannot load URDF {path}: {exc.limit}") from None
    if not data.strip():
        raise ModelError(f"cannot load URDF {path}: the file is empty")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise ModelError(f"cannot load URDF {path}: not well-formed XML ({exc})") from None
    if root.tag != "robot":
        raise ModelError(f"cannot load URDF {path}: its root element is <{root.tag}>, a URDF's is <robot>")
    with tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(captured.fileno(), 2)
        try:
            model, _, visual = pin.buildModelsFromUrdf(str(path))
            error = None
        except Exception as exc:  # pinocchio raises ValueError/RuntimeError
            error = exc
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        said = captured.read().decode("utf-8", "replace").strip()
    if error is not None:
        detail = " ".join(line.strip() for line in said.splitlines()[:2])
        raise ModelError(f"cannot load URDF {path}: {error}" + (f" ({detail})" if detail else "")) from None
    if said:  # warnings of a model that loads: shown, as the parser would have
        print(said, file=sys.stderr)
    return model, visual


class BipModel:
    """The planar BIP, built once from its URDF.

    Parameters
    ----------
    urdf_path : path-like, optional
        Defaults to the shipped ``robots/bip_planar.urdf``.

    Attributes
    ----------
    full : pinocchio.Model
        Seven-joint open chain rooted at the rear-foot tip B1.
    visual_model : pinocchio.GeometryModel
    foot : FootTriangle
        Read from the URDF frames.
    ssp, dsp : PhaseModel
    total_mass : float
        kg.
    gravity : float
        m/s^2, its magnitude.
    slope_rad : float
        The ground's inclination (rad, positive: the ground rises forward).  Every kernel
        works in the ground's frame (X along the ground, Y along its normal), where a
        slope turns gravity by ``slope_rad`` (docs/gait.md, "Slopes").
    gravity_vector : ndarray, shape (2,)
        (g_X, g_Y) = g (-sin(slope), -cos(slope)) in that frame (m/s^2).
    """

    def __init__(self, urdf_path=None, slope_rad: float = 0.0):
        path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
        model, visual = _load_urdf(path)
        self.slope_rad = float(slope_rad)
        if self.slope_rad != 0.0:
            g = float(np.linalg.norm(model.gravity.linear))
            model.gravity.linear[:] = [-g * math.sin(self.slope_rad), 0.0, -g * math.cos(self.slope_rad)]
        self.urdf_path = path
        frames = [f.name for f in model.frames]
        for link in REQUIRED_LINKS:
            if link not in frames:
                raise FrameNotFound(link, [f.name for f in model.frames if f.type == pin.BODY], "link",
                                    f"{path.name}: {CHAIN_HINT}")
        for name in REQUIRED_FRAMES:
            if name not in frames:
                raise FrameNotFound(name, frames, "frame", f"{path.name}: the feet need A1, B1, A6, B6, M1, M6 "
                                    "(heel, tip and sole middle), the chain O1..O7, G1..G7 and hip; docs/model.md")
        joints = [model.names[j] for j in range(1, model.njoints)]
        expected = [j for j, *_ in CHAIN]
        if joints != expected:
            raise ModelError(f"{path.name}: its {len(joints)} moving joints {joints} are not the chain {expected} "
                             f"({CHAIN_HINT})")
        self.full = model
        self.visual_model = visual
        self.total_mass = float(sum(model.inertias[j].mass for j in range(1, model.njoints)))
        self.gravity = float(np.linalg.norm(model.gravity.linear))
        self.gravity_vector = np.array([model.gravity.linear[0], model.gravity.linear[2]])
        self.gravity_vector.setflags(write=False)
        self.foot = self._read_foot()
        self.dsp = PhaseModel("dsp", model, np.arange(7))
        q_lock = np.zeros(model.nq)
        q_lock[0] = self.theta1_flat
        reduced = pin.buildReducedModel(model, [1], q_lock)
        self.ssp = PhaseModel("ssp", reduced, np.arange(1, 7), theta_fixed=self.theta1_flat)

    def _read_foot(self) -> FootTriangle:
        m = self.full
        d = m.createData()
        pin.framesForwardKinematics(m, d, np.zeros(m.nq))
        fid = {n: m.getFrameId(n) for n in ("A6", "B6", "O6", "A1", "B1", "O2")}
        A, B, O = (_planar(m, d, fid[n]) for n in ("A6", "B6", "O6"))
        ell = float(np.linalg.norm(B - A))
        bo = float(np.linalg.norm(O - B))
        ao = float(np.linalg.norm(O - A))

        def angle(p, q, r):  # angle at p between p->q and p->r
            u, v = q - p, r - p
            return math.acos(float(u @ v) / (np.linalg.norm(u) * np.linalg.norm(v)))

        alpha, beta, gamma = angle(A, B, O), angle(B, A, O), angle(O, A, B)
        # the rear foot must be the same triangle
        A1, B1, O2 = (_planar(m, d, fid[n]) for n in ("A1", "B1", "O2"))
        if abs(np.linalg.norm(A1 - B1) - ell) > 1e-9 or abs(np.linalg.norm(O2 - B1) - bo) > 1e-9:
            raise ModelError("the rear foot (A1, B1, O2) and the front foot (A6, B6, O6) differ")
        return FootTriangle(ell, bo, ao, bo * math.sin(beta), alpha, beta, gamma)

    @classmethod
    def for_config(cls, cfg) -> "BipModel":
        """The model a gait configuration names: its robot (``robot.urdf``) on its ground
        (``gait.slope_deg``)."""
        return cls(cfg.robot.urdf_path, slope_rad=cfg.gait.slope_rad)

    def matches(self, cfg) -> str | None:
        """Why this model is not the one ``cfg`` names (its robot's URDF, its slope), or None."""
        if Path(os.path.realpath(self.urdf_path)) != Path(os.path.realpath(cfg.robot.urdf_path)):
            return (f"the model is {self.urdf_path}, the configuration's robot.urdf = {cfg.robot.urdf!r} "
                    "(build it as BipModel.for_config(cfg))")
        if self.slope_rad != cfg.gait.slope_rad:
            return (f"the model's slope ({math.degrees(self.slope_rad):g} deg) is not the configuration's "
                    f"gait.slope_deg = {cfg.gait.slope_deg:g} (build it as BipModel.for_config(cfg))")
        return None

    @cached_property
    def trunk_length(self) -> float:
        """Drawn length of the trunk from the hip (m, drawing only): how far along x_7 its URDF
        box visuals reach, else twice the distance of its centre of mass."""
        jid = self.full.getJointId("j7_hip_rear")
        reach = [float(g.placement.translation[0] + g.geometry.halfSide[0])
                 for g in self.visual_model.geometryObjects
                 if g.parentJoint == jid and hasattr(g.geometry, "halfSide")]
        if reach:
            return max(reach)
        return 2.0 * float(np.linalg.norm(self.full.inertias[jid].lever))

    @property
    def theta1_flat(self) -> float:
        """theta_1 of a flat rear foot, pi - beta (eq. 2), rad."""
        return math.pi - self.foot.beta

    @property
    def theta6_flat(self) -> float:
        """theta_6 of a flat front foot, alpha - pi (eqs 21, 24), rad."""
        return self.foot.alpha - math.pi

    def phase(self, kind: str) -> PhaseModel:
        if kind == "ssp":
            return self.ssp
        if kind == "dsp":
            return self.dsp
        raise ArgumentError(f"phase kind must be 'ssp' or 'dsp', got {kind!r}")

    # --- whole-configuration helpers (paper theta_1..theta_7) --------------------------
    def frame_positions(self, theta7: np.ndarray, names=REQUIRED_FRAMES) -> dict:
        """Sagittal positions (X, Y) in m of named frames for paper angles theta_1..7."""
        check_shape("theta (7 paper angles)", theta7, (7,))
        m = self.full
        d = m.createData()
        pin.framesForwardKinematics(m, d, self.dsp.phi_from_theta(theta7))
        out = {}
        for n in names:
            if not m.existFrame(n):
                raise FrameNotFound(n, [f.name for f in m.frames])
            out[n] = _planar(m, d, m.getFrameId(n))
        return out

    def relative_angles(self, theta7: np.ndarray) -> np.ndarray:
        """Relative angles across the six actuated joints (rad), URDF order.

        Ankle, knee, hip of the rear leg, then hip, knee, ankle of the front leg.
        The paper's phi_3, phi_5, phi_6 (Section 4.2) are entries 1, 4, 5.
        """
        check_shape("theta (7 paper angles)", theta7, (7,))
        return self.dsp.phi_from_theta(theta7)[1:]

    def theta7(self, kind: str, q: np.ndarray) -> np.ndarray:
        """All seven paper angles from a phase configuration."""
        ph = self.phase(kind)
        check_shape(f"{kind} configuration", q, (ph.nq,))
        if kind == "dsp":
            return np.array(q, dtype=float)
        return np.concatenate([[self.theta1_flat], q])

    @staticmethod
    def paper_torques(tau: np.ndarray) -> np.ndarray:
        """The paper's T21, T32, T73, T74, T45, T56 (N m) from URDF joint torques."""
        tau = np.asarray(tau)
        if tau.shape[-1] != 6:
            raise ArgumentError(f"joint torques: expected last dimension 6, got shape {tau.shape}")
        return tau * PAPER_TORQUE_SIGNS
