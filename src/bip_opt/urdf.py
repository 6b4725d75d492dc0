"""Generate ``robots/bip_planar.urdf`` from :mod:`bip_opt.params`.

The committed URDF is the file every tool reads; this module is how it is made,
and a test regenerates it and compares.  Regenerate with::

    python -m bip_opt.urdf robots/bip_planar.urdf

Conventions
-----------
The paper's sagittal plane (X0 forward, Y0 up, z0 = X0 x Y0 out of the page) is
the URDF's x-z plane: paper (X, Y) is world (x, z).  Every revolute axis is
``0 -1 0`` so that a positive joint angle is counter-clockwise in the paper's
figures.  A link frame has its origin at O_i and its x axis along the paper's x_i;
a paper vector (u, w) in link coordinates (along x_i, y_i) is the URDF local
vector (u, 0, w).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from .params import BipParams

#: Kinematic chain in the paper's order (Figure 1; velocity sum of Section 7.1):
#: (joint name, parent link, child link, offset along parent x (m) as a key of r).
CHAIN = (
    ("j1_toe_rear", "ground", "L1", None),
    ("j2_ankle_rear", "L1", "L2", "L1"),
    ("j3_knee_rear", "L2", "L3", "L2"),
    ("j7_hip_rear", "L3", "L7", "L3"),
    ("j4_hip_front", "L7", "L4", None),
    ("j5_knee_front", "L4", "L5", "L4"),
    ("j6_ankle_front", "L5", "L6", "L5"),
)

ACTUATED_JOINTS = tuple(j for j, *_ in CHAIN[1:])

COLORS = {
    "L1": (0.20, 0.40, 0.80, 1.0),
    "L2": (0.20, 0.40, 0.80, 1.0),
    "L3": (0.20, 0.40, 0.80, 1.0),
    "L4": (0.90, 0.50, 0.10, 1.0),
    "L5": (0.90, 0.50, 0.10, 1.0),
    "L6": (0.90, 0.50, 0.10, 1.0),
    "L7": (0.55, 0.55, 0.60, 1.0),
}

LIMB_WIDTH = 0.05  # m, drawing only
SOLE_WIDTH = 0.10  # m, drawing only
SOLE_THICKNESS = 0.01  # m, drawing only


def _f(x: float) -> str:
    return repr(float(x))


def _xyz(u: float, w: float) -> str:
    return f"{_f(u)} 0 {_f(w)}"


def _rpy(psi: float) -> str:
    # rotation by psi about the local -y axis
    return f"0 {_f(-psi)} 0"


def point_frames(params: BipParams) -> dict:
    """Named points of the paper, as (link, u, w) in link coordinates (m).

    Returns
    -------
    dict
        name -> (link name, u along x_i, w along y_i).
    """
    foot = params.foot
    beta, gamma = foot.beta, foot.gamma
    ell = foot.sole_length
    pts = {}
    for lk in params.links:
        pts["O" + lk.name[1:]] = (lk.name, 0.0, 0.0)
    # Centres of mass.  L6 mirrors L1 (a6 = r1 - a1, b6 = -b1): Table 1 gives its
    # centre in a frame along ankle -> tip, while the angle q6 of eqs (21), (24)
    # follows ankle -> heel.  G6 is placed at the mirrored point; docs/model.md.
    for lk in params.links:
        if lk.name == "L6":
            e = (math.cos(gamma), math.sin(gamma))
            n = (-math.sin(gamma), math.cos(gamma))
            pts["G6"] = ("L6", lk.a * e[0] + lk.b * n[0], lk.a * e[1] + lk.b * n[1])
        else:
            pts["G" + lk.name[1:]] = (lk.name, lk.a, lk.b)
    # Rear (central) foot L1: origin at the tip B1, x1 towards the ankle O2.
    pts["B1"] = ("L1", 0.0, 0.0)
    pts["A1"] = ("L1", ell * math.cos(beta), ell * math.sin(beta))
    pts["M1"] = ("L1", 0.5 * ell * math.cos(beta), 0.5 * ell * math.sin(beta))
    # Front (swing) foot L6: origin at the ankle O6, x6 towards the heel A6.
    hA = foot.heel_to_ankle
    pts["A6"] = ("L6", hA, 0.0)
    r_tip = foot.tip_to_ankle
    pts["B6"] = ("L6", r_tip * math.cos(gamma), r_tip * math.sin(gamma))
    pts["M6"] = ("L6", 0.5 * (hA + r_tip * math.cos(gamma)), 0.5 * r_tip * math.sin(gamma))
    pts["hip"] = ("L7", 0.0, 0.0)
    return pts


def _box_visual(name, center, psi, size, color) -> str:
    return (
        f'    <visual name="{name}">\n'
        f'      <origin xyz="{_xyz(*center)}" rpy="{_rpy(psi)}"/>\n'
        f'      <geometry><box size="{_f(size[0])} {_f(size[1])} {_f(size[2])}"/></geometry>\n'
        f'      <material name="{name}_mat"><color rgba="{" ".join(_f(c) for c in color)}"/></material>\n'
        f"    </visual>\n"
    )


def _segment_visual(name, p0, p1, width, thick, color) -> str:
    du, dw = p1[0] - p0[0], p1[1] - p0[1]
    length = math.hypot(du, dw)
    psi = math.atan2(dw, du)
    center = (0.5 * (p0[0] + p1[0]), 0.5 * (p0[1] + p1[1]))
    return _box_visual(name, center, psi, (length, width, thick), color)


def _link_visuals(params: BipParams, name: str, pts: dict) -> str:
    color = COLORS[name]
    lk = params.link(name)
    if name == "L1":
        _, ua, wa = pts["A1"]
        return (
            _segment_visual("L1_sole", (0.0, 0.0), (ua, wa), SOLE_WIDTH, SOLE_THICKNESS, color)
            + _segment_visual("L1_toe_ankle", (0.0, 0.0), (lk.r, 0.0), 0.03, 0.03, color)
            + _segment_visual("L1_heel_ankle", (ua, wa), (lk.r, 0.0), 0.03, 0.03, color)
        )
    if name == "L6":
        a6, b6 = pts["A6"][1:], pts["B6"][1:]
        return (
            _segment_visual("L6_sole", a6, b6, SOLE_WIDTH, SOLE_THICKNESS, color)
            + _segment_visual("L6_heel_ankle", (0.0, 0.0), a6, 0.03, 0.03, color)
            + _segment_visual("L6_toe_ankle", (0.0, 0.0), b6, 0.03, 0.03, color)
        )
    if name == "L7":
        return _segment_visual(
            "L7_trunk", (0.0, 0.0), (params.trunk_visual_length, 0.0), 0.25, 0.15, color
        )
    return _segment_visual(f"{name}_limb", (0.0, 0.0), (lk.r, 0.0), LIMB_WIDTH, LIMB_WIDTH, color)


def generate_urdf(params: BipParams | None = None) -> str:
    """The URDF text of the planar BIP.

    Parameters
    ----------
    params : BipParams, optional
        Mechanical data; the paper's by default.

    Returns
    -------
    str
        A complete URDF document.
    """
    params = params or BipParams()
    pts = point_frames(params)
    out = [
        '<?xml version="1.0"?>\n',
        f"<!-- Generated by `python -m bip_opt.urdf{params.generator_flags}` from {params.source}; do not edit by hand.\n",
        *(f"     {line}\n" for line in params.description),
        "     Sagittal plane = URDF x-z plane; joint axes 0 -1 0 (counter-clockwise in the paper's figures).\n",
        "     See docs/model.md for the readings of the foot geometry. -->\n",
        f'<robot name="{params.name}">\n',
        '  <link name="ground"/>\n',
    ]
    for lk in params.links:
        ig = lk.I_G
        out.append(f'  <link name="{lk.name}">\n')
        gu, gw = pts["G" + lk.name[1:]][1:]
        out.append(
            "    <inertial>\n"
            f'      <origin xyz="{_xyz(gu, gw)}" rpy="0 0 0"/>\n'
            f'      <mass value="{_f(lk.m)}"/>\n'
            # Only iyy (about the joint axis) acts in the planar motion; ixx = izz = iyy
            # keep the tensor physical (triangle inequalities hold).
            f'      <inertia ixx="{_f(ig)}" ixy="0" ixz="0" iyy="{_f(ig)}" iyz="0" izz="{_f(ig)}"/>\n'
            "    </inertial>\n"
        )
        out.append(_link_visuals(params, lk.name, pts))
        out.append("  </link>\n")
    for jname, parent, child, offset_key in CHAIN:
        u = params.link(offset_key).r if offset_key else 0.0
        actuated = jname != "j1_toe_rear"
        effort = params.effort if actuated else 0.0
        out.append(
            f'  <joint name="{jname}" type="revolute">\n'
            f'    <parent link="{parent}"/>\n'
            f'    <child link="{child}"/>\n'
            f'    <origin xyz="{_xyz(u, 0.0)}" rpy="0 0 0"/>\n'
            '    <axis xyz="0 -1 0"/>\n'
            f'    <limit lower="{_f(-2 * math.pi)}" upper="{_f(2 * math.pi)}" effort="{_f(effort)}" velocity="20"/>\n'
            "  </joint>\n"
        )
    for name, (link, u, w) in pts.items():
        out.append(
            f'  <link name="{name}"/>\n'
            f'  <joint name="{name}_frame" type="fixed">\n'
            f'    <parent link="{link}"/>\n'
            f'    <child link="{name}"/>\n'
            f'    <origin xyz="{_xyz(u, w)}" rpy="0 0 0"/>\n'
            "  </joint>\n"
        )
    out.append("</robot>\n")
    return "".join(out)


#: The shipped robots, by name: ``robots/<name>.urdf``, generated from these parameters.
SHIPPED_ROBOTS = ("bip_planar", "human_planar")


def shipped_params(name: str) -> BipParams:
    """The parameters a shipped robot's URDF is generated from."""
    if name == "bip_planar":
        return BipParams()
    if name == "human_planar":
        from .anthropometry import winter_params

        return winter_params()
    raise ValueError(f"unknown robot {name!r}; the shipped robots are {', '.join(SHIPPED_ROBOTS)}")


def shipped_urdf_path(name: str = "bip_planar") -> Path:
    """Path of a shipped URDF (``robots/<name>.urdf``)."""
    if name not in SHIPPED_ROBOTS:
        raise ValueError(f"unknown robot {name!r}; the shipped robots are {', '.join(SHIPPED_ROBOTS)}")
    # src/bip_opt/robots links to the repository's robots/ and is packaged as data
    return Path(__file__).resolve().parent / "robots" / f"{name}.urdf"


def robot_urdf_path(urdf) -> Path:
    """The file of ``urdf``: a shipped robot's name, or a path."""
    return shipped_urdf_path(urdf) if urdf in SHIPPED_ROBOTS else Path(urdf)


def default_urdf_path() -> Path:
    """Path of the shipped URDF of BIP (``robots/bip_planar.urdf``)."""
    return shipped_urdf_path("bip_planar")


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m bip_opt.urdf", description="write a shipped robot's URDF")
    p.add_argument("path", nargs="?", default=None,
                   help="output file (default: robots/bip_planar.urdf); a file named after a shipped robot "
                   f"({', '.join(SHIPPED_ROBOTS)}) gets that robot, any other name BIP unless --robot says")
    p.add_argument("--robot", default=None, choices=SHIPPED_ROBOTS)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    path = Path(args.path) if args.path else default_urdf_path()
    robot = args.robot or (path.stem if path.stem in SHIPPED_ROBOTS else "bip_planar")
    text = generate_urdf(shipped_params(robot))
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
