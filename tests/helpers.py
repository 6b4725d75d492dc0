"""Shared helpers of the tests."""

import numpy as np

from bip_opt.constraints import Closure
from bip_opt.dynamics import HamiltonianDynamics


def make_dynamics(bip, kind, nh=3, heel_x=0.21):
    closure = Closure(bip, heel_x, nh) if kind == "dsp" else None
    return HamiltonianDynamics(bip, kind, closure)


def standing_theta(bip):
    """Feet together and flat, legs straight, trunk upright (paper angles, rad)."""
    half_pi = np.pi / 2
    return np.array(
        [bip.theta1_flat, half_pi, half_pi, -half_pi, -half_pi, bip.theta6_flat, half_pi]
    )
