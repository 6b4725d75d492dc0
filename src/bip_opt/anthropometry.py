"""A human-sized seven-link planar biped from Winter's anthropometric table.

The seven-link sagittal model with feet (two feet, two shanks, two thighs and a
head-arms-trunk segment) is the classic human gait model.  Its segment parameters
are fractions of the body mass and height, tabulated by D. A. Winter,
"Biomechanics and Motor Control of Human Movement", 4th ed., Wiley, 2009,
Table 4.1 (segment masses, centres of mass and radii of gyration, after Dempster)
and Figure 4.1 (segment lengths as fractions of the height H, after Drillis and
Contini).  :func:`winter_params` turns them into the same :class:`BipParams` that
describe BIP, so that :func:`bip_opt.urdf.generate_urdf` writes
``robots/human_planar.urdf`` the way it writes ``robots/bip_planar.urdf``::

    python -m bip_opt.urdf robots/human_planar.urdf

Readings of the table that the model needs and the table does not fix are in
docs/model.md ("A human-sized biped"): where the ankle lies along the sole, the
foot's centre of mass, the trunk's length and the joint torque bound.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import ArgumentError
from .params import GRAVITY, BipParams, FootGeometry, LinkParams

#: The named body of the shipped human model (kg, m): a body mass and height of an
#: adult (the model is scaled from these two numbers alone).
BODY_MASS_KG = 75.0
HEIGHT_M = 1.75


@dataclass(frozen=True)
class Segment:
    """One row of Winter's Table 4.1.

    Attributes
    ----------
    name : str
    mass_fraction : float
        Segment mass / body mass.
    com_proximal : float
        Centre of mass from the proximal end / segment length.
    gyration_com : float
        Radius of gyration about the centre of mass / segment length.
    """

    name: str
    mass_fraction: float
    com_proximal: float
    gyration_com: float


#: Winter (2009), Table 4.1: foot (lateral malleolus / head of metatarsal II), leg
#: (femoral condyles / medial malleolus), thigh (greater trochanter / femoral condyles),
#: HAT, head-arms-trunk (greater trochanter / glenohumeral joint).
WINTER_SEGMENTS = {
    "foot": Segment("foot", 0.0145, 0.50, 0.475),
    "leg": Segment("leg", 0.0465, 0.433, 0.302),
    "thigh": Segment("thigh", 0.100, 0.433, 0.323),
    "hat": Segment("hat", 0.678, 0.626, 0.496),
}

#: Winter (2009), Figure 4.1: heights of the joints above the floor and the foot's
#: length, as fractions of the body height H.
WINTER_HEIGHTS = {
    "shoulder": 0.818,  # glenohumeral joint
    "hip": 0.530,  # greater trochanter
    "knee": 0.285,
    "ankle": 0.039,
    "foot_length": 0.152,
}

#: Where the ankle lies above the sole, from the heel, as a fraction of the foot's
#: length: not in the table (docs/model.md).
ANKLE_FROM_HEEL = 0.25
#: The joint torque bound (N m) of the human model: BIP's, so that the two robots are
#: compared under the same control set (docs/model.md).
HUMAN_EFFORT_N_M = 250.0


def _link(name: str, seg: Segment, length: float, mass: float, from_origin: float) -> LinkParams:
    """A link of the paper's convention: origin O_i, x_i along the segment, its centre of
    mass at ``from_origin`` * length from O_i (on the axis), I about O_i."""
    a = from_origin * length
    I_G = mass * (seg.gyration_com * length) ** 2
    return LinkParams(name, length, mass, a, 0.0, I_G + mass * a * a)


def winter_params(body_mass: float = BODY_MASS_KG, height: float = HEIGHT_M) -> BipParams:
    """The seven links of a human of ``body_mass`` (kg) and ``height`` (m), in the paper's
    convention (Figure 1: L1 rear foot from its tip B1 to the ankle, L2 rear shank from the
    ankle, L3 rear thigh from the knee, L7 trunk from the hip, L4 front thigh from the hip,
    L5 front shank from the knee, L6 front foot at the ankle).

    Returns
    -------
    BipParams
        Its ``name`` is ``"human_planar"``.
    """
    if not 20.0 <= body_mass <= 200.0:
        raise ArgumentError(f"body_mass = {body_mass} kg: expected an adult's, within [20, 200] kg")
    if not 1.0 <= height <= 2.5:
        raise ArgumentError(f"height = {height} m: expected an adult's, within [1.0, 2.5] m")
    H, S = height, WINTER_SEGMENTS
    h = {k: v * H for k, v in WINTER_HEIGHTS.items()}
    sole = h["foot_length"]
    ankle_height = h["ankle"]
    tip_x = (1.0 - ANKLE_FROM_HEEL) * sole
    tip_to_ankle = (tip_x**2 + ankle_height**2) ** 0.5
    foot = FootGeometry(tip_to_ankle=tip_to_ankle, sole_length=sole, ankle_height=ankle_height)
    shank = h["knee"] - h["ankle"]
    thigh = h["hip"] - h["knee"]
    trunk = h["shoulder"] - h["hip"]
    m = {k: s.mass_fraction * body_mass for k, s in S.items()}
    # The foot: Winter's segment runs from the ankle to the head of metatarsal II; the
    # model's foot is a rigid triangle, whose front end is the tip B: the table's distal
    # end is read as B, the centre of mass half-way from the ankle to B (docs/model.md).
    # L1's origin is B1 (x1 towards the ankle). L6 follows Table 1's convention: its centre
    # a6 along ankle -> tip (bip_opt.urdf turns that frame into x6), I about the ankle O6,
    # r6 the sole's length.
    a6 = S["foot"].com_proximal * tip_to_ankle
    I6 = m["foot"] * ((S["foot"].gyration_com * tip_to_ankle) ** 2 + a6 * a6)
    links = (
        _link("L1", S["foot"], tip_to_ankle, m["foot"], 1.0 - S["foot"].com_proximal),
        _link("L2", S["leg"], shank, m["leg"], 1.0 - S["leg"].com_proximal),  # from the ankle (distal)
        _link("L3", S["thigh"], thigh, m["thigh"], 1.0 - S["thigh"].com_proximal),  # from the knee
        _link("L4", S["thigh"], thigh, m["thigh"], S["thigh"].com_proximal),  # from the hip
        _link("L5", S["leg"], shank, m["leg"], S["leg"].com_proximal),  # from the knee
        LinkParams("L6", sole, m["foot"], a6, 0.0, I6),
        _link("L7", S["hat"], trunk, m["hat"], S["hat"].com_proximal),  # from the hip
    )
    return BipParams(
        links=links, foot=foot, gravity=GRAVITY, effort=HUMAN_EFFORT_N_M, name="human_planar",
        trunk_visual_length=trunk, source="src/bip_opt/anthropometry.py", generator_flags=" robots/human_planar.urdf",
        description=(
            f"Planar seven-link human model of {body_mass:g} kg and {height:g} m, from D. A. Winter, Biomechanics",
            "and Motor Control of Human Movement, 4th ed., Wiley, 2009, Table 4.1 and Figure 4.1.",
        ),
    )
