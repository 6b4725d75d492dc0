"""A solved phase between its nodes: the collocation scheme's own interpolant.

Hermite–Simpson (the default scheme) represents the state on each interval by the cubic
Hermite polynomial through the nodes' values and derivatives, and the control by the
quadratic through (u_j, u_mid, u_j+1), u_mid the pointwise QP's control at the scheme's
midpoint state (:func:`bip_opt.gait.report.midpoint_outputs`).  The trapezoid's control
is linear between the nodes; so is the control of a phase file without midpoint arrays.

The angles theta(t) are the cubic Hermite interpolant of (theta_j, theta_dot_j): the
configuration part of the scheme's state polynomial, since theta_dot = dH/dp at the
nodes.  Their second derivative is the interpolant's (piecewise linear).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from ..bvp import HermiteSimpson, interval_index


class PhaseInterpolant:
    """The interpolant of one phase file's arrays (:mod:`bip_opt.io`).

    Parameters
    ----------
    arrays : dict
        ``t``, ``theta``, ``theta_dot``, ``tau``, ``contact_rear``, ``contact_front`` and,
        if present, ``tau_mid``, ``contact_rear_mid``, ``contact_front_mid``.

    Notes
    -----
    A switch node appears twice in ``t`` (the end of one piece, the start of the next);
    a time equal to it takes the later piece's values, or, with ``side="left"``, the
    earlier piece's.
    """

    def __init__(self, arrays: dict):
        t = np.asarray(arrays["t"], dtype=float)
        self.t = t
        keep = np.concatenate([[True], np.diff(t) > 0])
        self._spline = CubicHermiteSpline(t[keep], np.asarray(arrays["theta"])[keep],
                                          np.asarray(arrays["theta_dot"])[keep])
        self._u = {k: np.asarray(arrays[k], dtype=float) for k in ("tau", "contact_rear", "contact_front")}
        self._mid = {k: np.asarray(arrays[f"{k}_mid"], dtype=float) if f"{k}_mid" in arrays else None
                     for k in self._u}
        self.quadratic = all(v is not None for v in self._mid.values())

    @property
    def t0(self) -> float:
        return float(self.t[0])

    @property
    def t1(self) -> float:
        return float(self.t[-1])

    def angles(self, t):
        """(theta, theta_dot, theta_ddot) at times ``t`` (rad, rad/s, rad/s^2), shape (..., 7)."""
        return self._spline(t), self._spline(t, 1), self._spline(t, 2)

    def jumps(self) -> np.ndarray:
        """Times inside the phase where the controls may jump (the switch nodes), s."""
        t = self.t
        return np.unique(t[1:][np.diff(t) == 0])

    def _control(self, key: str, t, side: str = "right"):
        t = np.asarray(t, dtype=float)
        tk, u, um = self.t, self._u[key], self._mid[key]
        k = interval_index(tk, t, side)
        h = tk[k + 1] - tk[k]
        s = np.where(h > 0, (t - tk[k]) / np.where(h > 0, h, 1.0), 0.0)[..., None]
        lin = (1 - s) * u[k] + s * u[k + 1]
        if um is None:
            return lin
        mid = um[k]
        return np.where(np.isfinite(mid), HermiteSimpson.control(s, u[k], mid, u[k + 1]), lin)

    def torques(self, t, side: str = "right"):
        """URDF joint torques (N m), shape (..., 6), chain order j2 j3 j7 j4 j5 j6.

        ``side="left"``: at a switch node, the value of the piece that ends there."""
        return self._control("tau", t, side)

    def contacts(self, t, side: str = "right"):
        """(contact_rear, contact_front) (N), each shape (..., 3), laid out as in the phase file."""
        return self._control("contact_rear", t, side), self._control("contact_front", t, side)
