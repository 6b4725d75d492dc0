"""The planar-tree oracle (tests/planar_oracle.py) against Pinocchio on a URDF written
elsewhere: example-robot-data's double pendulum.

This validates the oracle itself (and the relative -> absolute angle map) on a model
whose parameters nobody here chose.  The oracle's parameters are read from the URDF
with xml.etree; Pinocchio reads the same file.

Planar reduction.  Both joints turn about the local x axis and every joint / inertial
frame has rpy = 0 (asserted), so all rotation axes are parallel to world x and the
motion lives in the world y-z plane.  Planar coordinates (X, Y) := (y, z): a positive
rotation about +x takes y to z, i.e. it is counter-clockwise in (X, Y), and gravity is
-g z = -g Y.  Offsets along x (joint origins, CoMs) do not matter: the x coordinate of
every material point is constant in time (rotations about x leave it unchanged), so it
adds nothing to the velocity and, gravity being along z, nothing to the potential.  The
angular velocity of each body is omega e_x, so its rotational energy is
1/2 omega^2 e_x^T I_G e_x = 1/2 I_xx omega^2: only ixx of the inertia tensor (about the
CoM, in the inertial frame, here parallel to the link frame) enters; ixy, ixz, ... act
only on reaction moments.

Angles.  Pinocchio's q are relative joint angles phi; the oracle's absolute angle of
body k is theta_k = theta_parent + sigma_k phi_k (sigma_k = +1 for axis +x, -1 for -x),
theta = S phi, S constant; M_theta = S^-T M_phi S^-1, h_theta = S^-T h_phi,
G_theta = S^-T G_phi.

Tolerance 1e-10 relative (|| . ||_inf / || oracle ||_inf): both sides are double
precision evaluations of the same smooth functions (rounding ~ 1e-15); the smallest
physical contributions (e.g. the 0.005 m CoM offset of link2 across its axis) are
~ 1e-2 relative.
"""

from __future__ import annotations

import glob
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from planar_oracle import Body, PlanarTree

pin = pytest.importorskip("pinocchio")

TOL = 1e-10
N_SAMPLES = 25
REL = "robots/double_pendulum_description/urdf/double_pendulum.urdf"


def find_urdf() -> Path | None:
    cands = []
    try:  # cmeel wheels (example-robot-data's) install their data under site-packages/cmeel.prefix
        import cmeel  # type: ignore

        cands.append(Path(cmeel.__file__).resolve().parent.parent / "cmeel.prefix" / "share" / "example-robot-data" / REL)
    except ImportError:
        pass
    v = f"python{sys.version_info.major}.{sys.version_info.minor}"
    for prefix in {sys.prefix, sys.base_prefix}:
        cands.append(Path(prefix) / "lib" / v / "site-packages" / "cmeel.prefix" / "share" / "example-robot-data" / REL)
        cands.append(Path(prefix) / "share" / "example-robot-data" / REL)
    for c in cands:
        if c.is_file():
            return c
    for prefix in {sys.prefix, sys.base_prefix}:
        hits = sorted(glob.glob(f"{prefix}/**/double_pendulum_description/urdf/double_pendulum.urdf", recursive=True))
        if hits:
            return Path(hits[0])
    return None


URDF = find_urdf()
pytestmark = pytest.mark.skipif(URDF is None, reason="example-robot-data's double_pendulum.urdf not installed")


def _vec(el, attr, default="0 0 0"):
    return np.array([float(x) for x in (el.get(attr, default) if el is not None else default).split()])


def oracle_from_urdf(path: Path):
    """PlanarTree + sign vector sigma + joint names (chain order) from the URDF."""
    root = ET.parse(path).getroot()
    links = {lk.get("name"): lk for lk in root.findall("link")}
    joints = [j for j in root.findall("joint") if j.get("type") in ("revolute", "continuous")]
    assert not [j for j in root.findall("joint") if j.get("type") not in ("revolute", "continuous")]
    child_of = {j.find("child").get("link"): j for j in joints}
    # order the bodies parent-first (each body's parent body is earlier)
    order, names = [], set()
    while len(order) < len(joints):
        for j in joints:
            c, p = j.find("child").get("link"), j.find("parent").get("link")
            if c not in names and (p not in child_of or p in names):
                order.append(j)
                names.add(c)
    index = {j.find("child").get("link"): k for k, j in enumerate(order)}
    bodies, sigma = [], []
    for j in order:
        axis = _vec(j.find("axis"), "xyz", "1 0 0")
        axis = axis / np.linalg.norm(axis)
        assert abs(abs(axis[0]) - 1) < 1e-12, "planar about x only"
        sigma.append(float(np.sign(axis[0])))
        org = j.find("origin")
        assert np.all(_vec(org, "rpy") == 0), "joint frames parallel to the parent's"
        xyz = _vec(org, "xyz")
        link = links[j.find("child").get("link")]
        inert = link.find("inertial")
        io = inert.find("origin")
        assert np.all(_vec(io, "rpy") == 0), "inertia expressed in the link frame"
        com = _vec(io, "xyz")
        parent = j.find("parent").get("link")
        bodies.append(
            Body(
                name=link.get("name"),
                parent=index.get(parent),  # None: the fixed base_link
                offset=(xyz[1], xyz[2]),  # planar (X, Y) = (y, z); x along the axis drops out
                com=(com[1], com[2]),
                mass=float(inert.find("mass").get("value")),
                inertia_com=float(inert.find("inertia").get("ixx")),
            )
        )
    return bodies, np.array(sigma), [j.get("name") for j in order]


@pytest.fixture(scope="module")
def setup():
    bodies, sigma, jnames = oracle_from_urdf(URDF)
    model = pin.buildModelFromUrdf(str(URDF))
    g = -model.gravity.linear[2]
    assert np.allclose(model.gravity.linear[:2], 0.0) and g > 0
    oracle = PlanarTree(bodies, g)
    assert [model.names[i] for i in range(1, model.njoints)] == jnames
    assert model.nq == model.nv == len(bodies) == 2
    # theta = S phi: theta_k = theta_parent(k) + sigma_k phi_k
    n = len(bodies)
    S = np.zeros((n, n))
    for k, b in enumerate(bodies):
        if b.parent is not None:
            S[k] = S[b.parent]
        S[k, k] = sigma[k]
    return model, model.createData(), oracle, S


def rel_err(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


def test_parsed_parameters(setup):
    model, _, oracle, S = setup
    np.testing.assert_array_equal(S, [[1.0, 0.0], [1.0, 1.0]])
    for k, b in enumerate(oracle.bodies):
        inert = model.inertias[k + 1]
        assert inert.mass == pytest.approx(b.mass, rel=1e-15)
        np.testing.assert_allclose(inert.lever[1:], b.com, rtol=0, atol=1e-15)


def test_double_pendulum_against_pinocchio(setup):
    model, data, oracle, S = setup
    Si = np.linalg.inv(S)
    rng = np.random.default_rng(7)
    worst = np.zeros(3)
    for _ in range(N_SAMPLES):
        phi = rng.uniform(-math.pi, math.pi, model.nq)
        phid = rng.normal(0.0, 3.0, model.nv)
        M_phi = pin.crba(model, data, phi)
        M_phi = np.triu(M_phi) + np.triu(M_phi, 1).T
        h_phi = pin.computeCoriolisMatrix(model, data, phi, phid) @ phid
        G_phi = pin.computeGeneralizedGravity(model, data, phi)
        th, thd = S @ phi, S @ phid
        errs = (
            rel_err(Si.T @ M_phi @ Si, oracle.mass_matrix(th)),
            rel_err(Si.T @ h_phi, oracle.coriolis(th, thd)),
            rel_err(Si.T @ G_phi, oracle.gravity(th)),
        )
        worst = np.maximum(worst, errs)
    print(f"\ndouble pendulum max rel err  M {worst[0]:.2e}  C qdot {worst[1]:.2e}  G {worst[2]:.2e}")
    assert np.all(worst < TOL), worst


def test_double_pendulum_rnea_cross_check(setup):
    """Same comparison through the full inverse dynamics: rnea = M qdd + h + G."""
    model, data, oracle, S = setup
    Si = np.linalg.inv(S)
    rng = np.random.default_rng(8)
    for _ in range(N_SAMPLES):
        phi = rng.uniform(-math.pi, math.pi, 2)
        phid, phidd = rng.normal(0.0, 3.0, 2), rng.normal(0.0, 10.0, 2)
        tau_phi = pin.rnea(model, data, phi, phid, phidd)
        th, thd, thdd = S @ phi, S @ phid, S @ phidd
        Q = oracle.mass_matrix(th) @ thdd + oracle.coriolis(th, thd) + oracle.gravity(th)
        assert rel_err(Si.T @ tau_phi, Q) < TOL
