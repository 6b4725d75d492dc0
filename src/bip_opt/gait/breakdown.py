"""Where a phase's energy goes and what binds it: the energy by joint and by time, the
work's sign, and the time each torque bound and contact margin is held (issue 32's
"starting step explained"; docs/results.md).

A pure function of a phase's arrays (:func:`bip_opt.gait.report.analyse`, or a phase file
read back by :func:`bip_opt.io.read_phase`) and the configuration's limits."""

from __future__ import annotations

import numpy as np

#: relative margin within which a bound counts as held (of the torque bound; of the
#: normal-force margin plus this fraction of the robot's weight; of the friction ratio)
HELD_TOL = 1e-3


def _time_where(t, mask) -> float:
    """The time (s) over which ``mask`` holds at the nodes: the intervals both of whose
    ends hold count whole, those with one end count half."""
    m = mask.astype(float)
    return float(np.sum(np.diff(t) * 0.5 * (m[:-1] + m[1:])))


def phase_breakdown(arrays: dict, joint_names, torque_limit: float, min_normal_force: float,
                    friction: float, weight: float, slices: int = 4) -> dict:
    """The energy of one phase taken apart.

    Parameters
    ----------
    arrays : dict
        ``t`` (K,), ``tau`` (K, 6) N m, ``joint_rates`` (K, 6) rad/s, ``contact_rear`` and
        ``contact_front`` (K, 3): (T, N_A, N_B) in N.
    joint_names : sequence of 6 str
        The actuated joints, in the order of ``tau``.
    torque_limit, min_normal_force, friction, weight : float
        N m, N, the friction coefficient, N (m g).
    slices : int
        Equal slices of the phase's time for the energy by time.

    Returns
    -------
    dict
        ``energy_J`` (the criterion's energy, sum of |tau_j phidot_j| over time);
        ``by_joint``: per joint its energy, positive and negative work (J), peak |tau|
        (N m) and the time its torque is held at the bound (s); ``by_time``: the energy of
        each slice; ``contacts``: per sole end that carries load, the time its normal
        force is held at the margin, and the time the friction cone is held (s).
    """
    t = np.asarray(arrays["t"], dtype=float)
    tau = np.asarray(arrays["tau"], dtype=float)
    power = np.asarray(arrays["joint_rates"], dtype=float) * tau
    by_joint = {}
    for j, name in enumerate(joint_names):
        p = power[:, j]
        by_joint[name] = {
            "energy_J": float(np.trapezoid(np.abs(p), t)),
            "positive_work_J": float(np.trapezoid(np.maximum(p, 0.0), t)),
            "negative_work_J": float(np.trapezoid(np.minimum(p, 0.0), t)),
            "peak_torque_Nm": float(np.abs(tau[:, j]).max()),
            "time_at_torque_bound_s": _time_where(t, np.abs(tau[:, j]) >= torque_limit * (1 - HELD_TOL)),
        }
    total = np.abs(power).sum(axis=1)
    cum = np.concatenate([[0.0], np.cumsum(np.diff(t) * 0.5 * (total[:-1] + total[1:]))])
    edges = np.linspace(t[0], t[-1], slices + 1)
    at = np.interp(edges, t, cum)
    by_time = [{"t0": float(a), "t1": float(b), "energy_J": float(eb - ea)}
               for a, b, ea, eb in zip(edges[:-1], edges[1:], at[:-1], at[1:])]
    contacts = {}
    margin = min_normal_force + HELD_TOL * weight
    for foot in ("rear", "front"):
        f = np.asarray(arrays[f"contact_{foot}"], dtype=float)
        loaded = np.abs(f).max(axis=1) > 0.0
        for k, end in ((1, "heel"), (2, "tip")):
            carries = loaded & (np.abs(f[:, k]) > 0.0)
            if carries.any():
                contacts[f"{foot}_{end}_at_normal_force_margin_s"] = _time_where(t, carries & (f[:, k] <= margin))
        n = f[:, 1] + f[:, 2]
        if loaded.any():
            ratio = np.where(n > 0, np.abs(f[:, 0]) / np.maximum(n, 1e-300), 0.0)
            contacts[f"{foot}_friction_cone_s"] = _time_where(t, loaded & (ratio >= friction * (1 - HELD_TOL)))
    return {"energy_J": float(np.trapezoid(total, t)), "duration_s": float(t[-1] - t[0]), "by_joint": by_joint,
            "by_time": by_time, "contacts": contacts}
