"""Mechanical parameters of the biped BIP: Table 1 of Bessonnet et al. (2004) and
the foot geometry the paper leaves open.

This module is the source of truth of ``robots/bip_planar.urdf`` (see
:mod:`bip_opt.urdf`).  Every choice not printed in the paper is explained in
``docs/model.md``.

Notation (paper, Figure 1): link L_i has origin O_i and axis x_i = O_i O_{i+1} / r_i;
y_i = z0 x x_i; its centre of mass is O_i G_i = a_i x_i + b_i y_i; I_i is the moment
of inertia about O_i (about the axis z0 normal to the sagittal plane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from .errors import ArgumentError

GRAVITY = 9.81  # m/s^2, standard value; the paper does not print its own


@dataclass(frozen=True)
class LinkParams:
    """One column of Table 1.

    Attributes
    ----------
    name : str
        Paper label, ``"L1"`` .. ``"L7"``.
    r : float
        Length r_i (m).
    m : float
        Mass m_i (kg).
    a, b : float
        Centre of mass along x_i and y_i (m).
    I_O : float
        Moment of inertia about O_i, axis z0 (kg m^2).
    """

    name: str
    r: float
    m: float
    a: float
    b: float
    I_O: float

    @property
    def I_G(self) -> float:
        """Moment of inertia about the centre of mass (kg m^2), I_O - m (a^2 + b^2)."""
        return self.I_O - self.m * (self.a**2 + self.b**2)


TABLE_1 = (
    LinkParams("L1", 0.188, 2.340, 0.143, 0.042, 0.100),
    LinkParams("L2", 0.410, 6.110, 0.258, 0.028, 0.690),
    LinkParams("L3", 0.410, 10.900, 0.250, 0.005, 1.310),
    LinkParams("L4", 0.410, 10.900, 0.160, -0.005, 1.020),
    LinkParams("L5", 0.410, 6.110, 0.152, -0.028, 0.720),
    LinkParams("L6", 0.290, 2.340, 0.045, -0.042, 0.070),
    LinkParams("L7", 0.146, 66.110, 0.391, 0.029, 18.990),
)


@dataclass(frozen=True)
class FootGeometry:
    """The foot triangle A (heel), B (tip), O (ankle) of Figure 2.

    Attributes
    ----------
    tip_to_ankle : float
        |B O| (m).  Read as Table 1's r1 = 0.188 m.
    sole_length : float
        l = |A B| (m).  Read as Table 1's r6 = 0.290 m.
    ankle_height : float
        Height of the ankle O above the sole (m).  Not in the paper.
    """

    tip_to_ankle: float = 0.188
    sole_length: float = 0.290
    ankle_height: float = 0.080

    def __post_init__(self):
        if not 0.0 < self.ankle_height < self.tip_to_ankle:
            raise ArgumentError(
                f"ankle_height = {self.ankle_height} m must lie in (0, tip_to_ankle = {self.tip_to_ankle} m)"
            )
        if self.sole_length <= self.tip_x:
            raise ArgumentError(
                f"sole_length = {self.sole_length} m must exceed the tip-to-ankle horizontal "
                f"distance {self.tip_x:.4f} m (the heel must lie behind the ankle)"
            )

    @property
    def tip_x(self) -> float:
        """Horizontal distance from the tip B to the ankle O (m)."""
        return math.sqrt(self.tip_to_ankle**2 - self.ankle_height**2)

    @property
    def heel_x(self) -> float:
        """Horizontal distance from the ankle O back to the heel A (m)."""
        return self.sole_length - self.tip_x

    @property
    def heel_to_ankle(self) -> float:
        """|A O| (m)."""
        return math.hypot(self.heel_x, self.ankle_height)

    @property
    def beta(self) -> float:
        """Angle of the foot triangle at the tip B (rad)."""
        return math.atan2(self.ankle_height, self.tip_x)

    @property
    def alpha(self) -> float:
        """Angle of the foot triangle at the heel A (rad)."""
        return math.atan2(self.ankle_height, self.heel_x)

    @property
    def gamma(self) -> float:
        """Angle of the foot triangle at the ankle O (rad), pi - alpha - beta."""
        return math.pi - self.alpha - self.beta


@dataclass(frozen=True)
class BipParams:
    """All mechanical data of the planar BIP model."""

    links: tuple = TABLE_1
    foot: FootGeometry = field(default_factory=FootGeometry)
    gravity: float = GRAVITY
    #: Torque bound |tau_i| <= effort (N m) for the six actuated joints, written as the
    #: URDF effort limit.  The paper does not print its bounds (eq. 28).
    effort: float = 250.0
    #: The robot's name in its URDF (``<robot name=...>``, the file ``robots/<name>.urdf``).
    name: str = "bip_planar"
    #: Drawn length of the trunk from the hip (m): drawing only, the dynamics use the links.
    trunk_visual_length: float = 0.75
    #: The URDF header's lines that say what the robot is and where its numbers come from.
    #: The module whose numbers the URDF is generated from, and the generator's arguments
    #: (no "--": the URDF's header is an XML comment).
    source: str = "src/bip_opt/params.py"
    generator_flags: str = ""
    description: tuple = (
        "Planar seven-link biped BIP, Bessonnet, Chesse and Sardain, IJRR 23(10-11), 2004, Table 1.",
    )

    def link(self, name: str) -> LinkParams:
        for lk in self.links:
            if lk.name == name:
                return lk
        raise KeyError(name)

    @property
    def total_mass(self) -> float:
        return sum(lk.m for lk in self.links)
