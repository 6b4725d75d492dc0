"""bip_opt's M, C qdot, G against a hand-derived planar Lagrangian (tests/planar_oracle.py).

The oracle is built here from Table 1 (bip_opt.params.TABLE_1) and the foot triangle
(FootGeometry's three raw lengths) only: no Pinocchio, no bip_opt.urdf, no
bip_opt.dynamics.  Tree in the paper's absolute angles (Figure 1):

    O1 = B1 (world origin),  O2 = O1 + r1 x1,  O3 = O2 + r2 x2,
    O4 = O7 = O3 + r3 x3  (hip: L4 and the trunk L7 both hang on L3),
    O5 = O4 + r4 x4,  O6 = O5 + r5 x5,
    O_i G_i = a_i x_i + b_i y_i, except G6 (below), I_G = I_O - m |O_i G_i|^2.

(The URDF chains L3 -> L7 -> L4 with a zero offset; the oracle hangs L4 on L3
directly, which is the paper's statement and a second check of the chain.)

Comparison norm: || a - b ||_inf / || b ||_inf (max-abs entry for matrices), b the
oracle.  Both sides are double-precision evaluations of the same smooth functions of
O(1) angles; their rounding errors are ~ 1e-15 relative, so 1e-10 leaves five orders
of magnitude of headroom and still catches any parameter or sign error (the smallest
Table 1 entries, e.g. b3 = 0.005 m on 10.9 kg, change M by ~ 1e-3 relative).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bip_opt.constraints import Closure
from bip_opt.dynamics import HamiltonianDynamics
from bip_opt.model import BipModel
from bip_opt.params import GRAVITY, TABLE_1, FootGeometry
from planar_oracle import Body, PlanarTree, rot

N_SAMPLES = 25
TOL = 1e-10
PAPER = {lk.name: i for i, lk in enumerate(TABLE_1)}  # "L1" -> 0, ..., "L7" -> 6


def rel_err(a, b) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


# --- the foot, derived from the three raw lengths of FootGeometry ------------------------
def foot_triangle():
    f = FootGeometry()
    h, r_tip, ell = f.ankle_height, f.tip_to_ankle, f.sole_length
    tip_x = math.sqrt(r_tip**2 - h**2)  # horizontal tip -> ankle
    heel_x = ell - tip_x  # horizontal ankle -> heel
    # foot flat, ankle at the origin: heel (-heel_x, -h), tip (tip_x, -h)
    heel, tip = np.array([-heel_x, -h]), np.array([tip_x, -h])
    # angle at the ankle, counter-clockwise from ankle->heel to ankle->tip
    gamma = math.atan2(heel[0] * tip[1] - heel[1] * tip[0], heel @ tip)
    beta = math.asin(h / r_tip)  # at the tip, between sole and tip->ankle
    alpha = math.atan2(h, heel_x)  # at the heel
    return dict(h=h, r_tip=r_tip, ell=ell, heel_to_ankle=math.hypot(heel_x, h),
                gamma=gamma, beta=beta, alpha=alpha)  # fmt: skip


def g6_local(foot) -> np.ndarray:
    """G6 in the L6 frame (origin O6 = ankle, x6 ankle -> heel).

    Table 1's (a6, b6) are read in the frame (e, n) with e along ankle -> tip and
    n = z0 x e.  Ankle -> tip is x6 turned counter-clockwise by the ankle angle gamma.
    """
    lk = TABLE_1[PAPER["L6"]]
    e = rot(foot["gamma"]) @ np.array([1.0, 0.0])
    n = np.array([-e[1], e[0]])
    return lk.a * e + lk.b * n


def build_oracle() -> PlanarTree:
    foot = foot_triangle()
    r = {lk.name: lk.r for lk in TABLE_1}
    tree = {  # child: (parent, offset along the parent's x axis)
        "L1": (None, 0.0),
        "L2": ("L1", r["L1"]),
        "L3": ("L2", r["L2"]),
        "L4": ("L3", r["L3"]),
        "L5": ("L4", r["L4"]),
        "L6": ("L5", r["L5"]),
        "L7": ("L3", r["L3"]),
    }
    bodies = []
    for lk in TABLE_1:
        parent, off = tree[lk.name]
        com = g6_local(foot) if lk.name == "L6" else np.array([lk.a, lk.b])
        bodies.append(
            Body(
                name=lk.name,
                parent=None if parent is None else PAPER[parent],
                offset=(off, 0.0),
                com=tuple(com),
                mass=lk.m,
                inertia_com=lk.I_O - lk.m * float(com @ com),
            )
        )
    return PlanarTree(bodies, GRAVITY)


@pytest.fixture(scope="module")
def bip():
    return BipModel()


@pytest.fixture(scope="module")
def oracle():
    return build_oracle()


def samples(seed, n):
    rng = np.random.default_rng(seed)
    for _ in range(N_SAMPLES):
        yield rng.uniform(-math.pi, math.pi, n), rng.normal(0.0, 2.0, n)


# --- the oracle's own consistency and the shared constants --------------------------
def test_oracle_setup_matches_model_constants(bip, oracle):
    foot = foot_triangle()
    # the rear foot's tip -> ankle length is both r1 and the foot triangle's |BO|
    assert TABLE_1[PAPER["L1"]].r == pytest.approx(foot["r_tip"], abs=1e-15)
    assert foot["gamma"] == pytest.approx(math.pi - foot["alpha"] - foot["beta"], abs=1e-14)
    assert foot["gamma"] == pytest.approx(FootGeometry().gamma, abs=1e-14)
    # BipModel reads beta back from URDF frames: 1e-12 covers the 17-digit repr in the URDF
    assert bip.theta1_flat == pytest.approx(math.pi - foot["beta"], abs=1e-12)
    assert bip.gravity == pytest.approx(GRAVITY, abs=1e-12)
    assert bip.total_mass == pytest.approx(sum(b.mass for b in oracle.bodies), abs=1e-12)
    assert all(b.inertia_com > 0 for b in oracle.bodies)


def test_oracle_mass_matrix_is_the_kinetic_energy(oracle):
    """Second route inside the oracle: T summed from CoM velocities = 1/2 w^T M w."""
    for th, w in samples(1, 7):
        T = oracle.kinetic_energy_direct(th, w)
        assert 0.5 * w @ oracle.mass_matrix(th) @ w == pytest.approx(T, rel=1e-12)


def test_l6_centre_is_the_mirror_of_l1(oracle):
    """Lay the front foot L6 onto the rear foot L1 (ankle on ankle, tip on tip): G6 = G1.

    Rear foot flat: theta1 = pi - beta.  L6 is placed so that its ankle -> tip direction
    (x6 turned by gamma) runs along O2 -> B1 = -x1, i.e. theta6 = theta1 + pi - gamma.
    """
    foot = foot_triangle()
    i1, i6 = PAPER["L1"], PAPER["L6"]
    th = np.zeros(7)
    th[i1] = math.pi - foot["beta"]
    th6 = th[i1] + math.pi - foot["gamma"]
    B1 = oracle.point(th, i1, (0.0, 0.0))
    O2 = oracle.point(th, i1, (TABLE_1[i1].r, 0.0))
    A1 = oracle.point(th, i1, (foot["ell"] * math.cos(foot["beta"]), foot["ell"] * math.sin(foot["beta"])))
    G1 = oracle.com(th, i1)
    R6 = rot(th6)
    O6 = O2  # ankle on ankle
    B6 = O6 + R6 @ (foot["r_tip"] * rot(foot["gamma"]) @ np.array([1.0, 0.0]))
    A6 = O6 + R6 @ np.array([foot["heel_to_ankle"], 0.0])
    G6 = O6 + R6 @ np.asarray(oracle.bodies[i6].com)
    # the two triangles coincide ...
    np.testing.assert_allclose(B6, B1, rtol=0, atol=1e-14)
    np.testing.assert_allclose(A6, A1, rtol=0, atol=1e-14)
    np.testing.assert_allclose(A1[1], B1[1], rtol=0, atol=1e-14)  # the sole is horizontal
    # ... and so do the centres of mass (Table 1: a6 = r1 - a1, b6 = -b1)
    np.testing.assert_allclose(G6, G1, rtol=0, atol=1e-14)
    # the laid foot's angle is the flat front-foot angle alpha - pi (mod 2 pi)
    assert math.remainder(th6 - (foot["alpha"] - math.pi), 2 * math.pi) == pytest.approx(0, abs=1e-14)


# --- double support: q = theta_1..theta_7 --------------------------------------------
@pytest.fixture(scope="module")
def dsp(bip):
    dyn = HamiltonianDynamics(bip, "dsp", closure=Closure(bip, 0.2, 3))
    return dyn, dyn.create_data()


@pytest.fixture(scope="module")
def ssp(bip):
    dyn = HamiltonianDynamics(bip, "ssp")
    return dyn, dyn.create_data()


def test_dsp_against_oracle(dsp, oracle):
    dyn, data = dsp
    worst = np.zeros(3)
    for th, w in samples(2, 7):
        M = dyn.mass_matrix(data, th)
        h = dyn.coriolis_matrix(data, th, w) @ w
        G = dyn.gravity(data, th)
        errs = (
            rel_err(M, oracle.mass_matrix(th)),
            rel_err(h, oracle.coriolis(th, w)),
            rel_err(G, oracle.gravity(th)),
        )
        worst = np.maximum(worst, errs)
    print(f"\nDSP max rel err  M {worst[0]:.2e}  C qdot {worst[1]:.2e}  G {worst[2]:.2e}")
    assert np.all(worst < TOL), worst


def test_ssp_against_oracle(ssp, oracle):
    """SSP: theta_1 = pi - beta fixed; M, h, G are the theta_2..7 parts of the oracle's."""
    dyn, data = ssp
    theta1 = math.pi - foot_triangle()["beta"]
    worst = np.zeros(3)
    for q, w in samples(3, 6):
        th = np.concatenate([[theta1], q])
        wf = np.concatenate([[0.0], w])
        M = dyn.mass_matrix(data, q)
        h = dyn.coriolis_matrix(data, q, w) @ w
        G = dyn.gravity(data, q)
        errs = (
            rel_err(M, oracle.mass_matrix(th)[1:, 1:]),
            rel_err(h, oracle.coriolis(th, wf)[1:]),
            rel_err(G, oracle.gravity(th)[1:]),
        )
        worst = np.maximum(worst, errs)
    print(f"\nSSP max rel err  M {worst[0]:.2e}  C qdot {worst[1]:.2e}  G {worst[2]:.2e}")
    assert np.all(worst < TOL), worst


@pytest.mark.parametrize("phase", ["dsp", "ssp"])
def test_mdot_is_c_plus_ct(phase, request, oracle):
    """bip_opt's C satisfies Mdot = C + C^T.

    Mdot by a central difference of bip_opt's M along qdot, step h (s):
    truncation <= h^2/6 max|d3M/dt3| <= h^2/6 (2 |qdot|_inf)^3 max|M_ij| (each entry is
    A cos(theta_i - theta_j + phase) with d/dt(theta_i - theta_j) <= 2|qdot|_inf), and
    rounding <= ~ 4 eps max|M| / (2h).  The test asserts 10x this bound.  It is also
    compared with the oracle's analytic Mdot to TOL.
    """
    dyn, data = request.getfixturevalue(phase)
    n = dyn.nq
    theta1 = math.pi - foot_triangle()["beta"]
    hstep = 1e-5
    worst_fd, worst_an = 0.0, 0.0
    for q, w in samples(4, n):
        C = dyn.coriolis_matrix(data, q, w)
        M = dyn.mass_matrix(data, q)
        Mdot_fd = (dyn.mass_matrix(data, q + hstep * w) - dyn.mass_matrix(data, q - hstep * w)) / (2 * hstep)
        scale = np.max(np.abs(M))
        bound = scale * (hstep**2 / 6 * (2 * np.max(np.abs(w))) ** 3 + 4 * np.finfo(float).eps / (2 * hstep))
        err = np.max(np.abs(C + C.T - Mdot_fd))
        assert err < 10 * bound, (err, bound)
        worst_fd = max(worst_fd, err / scale)
        if phase == "dsp":
            th, wf, sl = q, w, slice(None)
        else:
            th, wf, sl = np.concatenate([[theta1], q]), np.concatenate([[0.0], w]), slice(1, None)
        worst_an = max(worst_an, rel_err(C + C.T, oracle.mass_matrix_dot(th, wf)[sl, sl]))
    print(f"\n{phase}: |C+C^T - Mdot_fd|/|M| {worst_fd:.2e}, vs analytic Mdot {worst_an:.2e}")
    assert worst_an < TOL
