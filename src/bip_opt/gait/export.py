"""``bip-opt export DIR``: the whole planned sequence as one uniformly sampled time series.

One row per sample at ``rate`` Hz from the first phase's start to the last phase's end,
in one world frame (X forward from the first phase's rear-foot tip, Z up), and two rows
at each time where the controls jump (the phase boundaries, the heel-rocker switch): the
values just before and just after, so that linear interpolation keeps the jumps.  A
uniform sample on a phase boundary is the later phase's.  Between the nodes every value is the
collocation scheme's own interpolant (:class:`bip_opt.gait.interpolant.PhaseInterpolant`:
cubic Hermite angles, Hermite–Simpson's quadratic controls through the midpoints).

The ``q_*`` joint columns are the URDF's (chain j1 j2 j3 j7 j4 j5 j6 of
``robots/bip_planar.urdf``, rooted at the rear-foot tip B1), in the plan's roles: at
each leg swap (the start of each single support after a double support) the plan, like
the paper, gives the rear role (j1..j3, j7) to the leg that was in front; ``stance_leg``
says which physical leg has it (0: the leg that is the rear leg in the first phase, 1:
the other one).  The ``A_*`` and ``B_*`` columns are the physical robot's six joints
for a controller: leg A (the first phase's rear leg) in the conventions of j2 j3 j7,
leg B in those of j4 j5 j6, whichever role each leg plays; they are continuous across
the swaps (eqs 21-22: a role's angle is the other convention's negated, plus 0, pi or
the foot's gamma; its rate and torque are negated).
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from ..errors import ParameterError
from ..io import atomic_write, check_file_target
from ..model import BipModel
from ..urdf import CHAIN
from .interpolant import PhaseInterpolant
from .transitions import legs_swapped

FORMATS = ("csv", "npz")
MAX_RATE_HZ = 100_000.0


def columns() -> list[tuple[str, str, str]]:
    """(name, unit, meaning) of every exported column, in order."""
    joints = [j for j, *_ in CHAIN]
    actuated = joints[1:]
    cols = [
        ("t", "s", "time from the start of the sequence"),
        ("phase", "1", "index of the phase in the sequence (the header lists their names)"),
        ("stance_leg", "1", "physical leg in the rear (stance) role: 0 the first phase's rear leg, 1 the other"),
        ("root_x", "m", "world X of the rear-foot tip B1 (the URDF's root, joint j1)"),
        ("root_z", "m", "world Z of B1 (0: on the ground)"),
    ]
    cols += [(f"q_{j}", "rad", f"angle of URDF joint {j}" + (" (rear foot against the world X axis)"
                                                               if j == joints[0] else "")) for j in joints]
    cols += [(f"dq_{j}", "rad/s", f"rate of {j}") for j in joints]
    cols += [(f"ddq_{j}", "rad/s^2", f"acceleration of {j}") for j in joints]
    cols += [(f"tau_{j}", "N m", f"feedforward torque of {j} (Pinocchio's sign: parent link on child link)")
             for j in actuated]
    physical = (("A_ankle", "j2"), ("A_knee", "j3"), ("A_hip", "j7"), ("B_hip", "j4"), ("B_knee", "j5"),
                ("B_ankle", "j6"))
    for prefix, unit, what in (("", "rad", "angle"), ("d", "rad/s", "rate"), ("dd", "rad/s^2", "acceleration"),
                               ("tau_", "N m", "torque")):
        cols += [(f"{prefix}{name}", unit, f"physical joint {name.replace('_', ' ')}: {what} in the convention "
                  f"of URDF joint {j} (leg {name[0]}, whichever role it plays)") for name, j in physical]
    cols += [
        ("rear_T", "N", "ground on the rear/stance foot, tangential (world X)"),
        ("rear_N_A", "N", "ground on the rear/stance foot, normal at its heel A (0 in double support)"),
        ("rear_N_B", "N", "ground on the rear/stance foot, normal at its tip B"),
        ("front_T", "N", "ground on the front foot, tangential (0 in single support)"),
        ("front_N_A", "N", "ground on the front foot, normal at its heel A"),
        ("front_N_B", "N", "ground on the front foot, normal at its tip B"),
    ]
    return cols


def check_rate(rate) -> float:
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise ParameterError("rate", rate, f"the sampling rate must be a number in (0, {MAX_RATE_HZ:g}] Hz")
    return float(rate)


def reference(bip: BipModel, phases: list, rate: float) -> tuple[np.ndarray, list[str]]:
    """The sampled sequence, shape (n, len(columns())), and the phase names.

    The rows are the uniform times ``t0 + k / rate`` and, where the controls jump (a
    phase boundary, the heel-rocker switch inside a double support), two rows at that
    very time: the value just before and the value just after.  Interpolating the rows
    linearly (``numpy.interp``) then keeps each jump where it is.

    Parameters
    ----------
    bip : BipModel
    phases : list of dict
        Phase arrays in sequence order (:func:`bip_opt.viz.results.load`).
    rate : float
        Hz.
    """
    rate = check_rate(rate)
    plans = [PhaseInterpolant(p) for p in phases]
    t_start, t_end = plans[0].t0, plans[-1].t1
    n = int(math.floor((t_end - t_start) * rate + 1e-9)) + 1
    uniform = t_start + np.arange(n) / rate
    S_inv = bip.dsp.S_inv
    blocks = []
    leg = 0
    for k, (p, pl) in enumerate(zip(phases, plans)):
        if k > 0 and legs_swapped(str(phases[k - 1]["kind"]), str(p["kind"])):
            leg = 1 - leg
        last = k + 1 == len(plans)
        inside = uniform[(uniform >= pl.t0) & ((uniform < pl.t1) | last)]
        jumps = pl.jumps()
        times, sides = [pl.t0], ["right"]  # the right value at the phase's start
        for s in np.unique(np.concatenate([inside, jumps])):
            if s == pl.t0:
                continue
            if s in jumps:
                times += [s, s]
                sides += ["left", "right"]
            else:
                times.append(s)
                sides.append("right")
        if not last or times[-1] < pl.t1:
            times.append(pl.t1)  # the left value at the phase's end
            sides.append("left")
        tt = np.array(times)
        left = np.array([sd == "left" for sd in sides])
        theta, theta_dot, theta_ddot = pl.angles(tt)
        # one-sided accelerations and controls where they jump
        theta_ddot[left] = pl.angles(np.nextafter(tt[left], -np.inf))[2]
        tau = pl.torques(tt)
        tau[left] = pl.torques(tt[left], side="left")
        rear, front = pl.contacts(tt)
        rear_l, front_l = pl.contacts(tt[left], side="left")
        rear[left], front[left] = rear_l, front_l
        q, dq, ddq = theta @ S_inv.T, theta_dot @ S_inv.T, theta_ddot @ S_inv.T
        gamma = bip.foot.gamma
        blocks.append(np.column_stack([
            tt, np.full(tt.size, k), np.full(tt.size, leg), np.full(tt.size, float(p.get("origin_x", 0.0))),
            np.zeros(tt.size), q, dq, ddq, tau,
            physical_joints(q[:, 1:], leg, gamma), physical_joints(dq[:, 1:], leg, 0.0, rates=True),
            physical_joints(ddq[:, 1:], leg, 0.0, rates=True), physical_joints(tau, leg, 0.0, rates=True),
            rear, front,
        ]))
    return np.vstack(blocks), [str(p["name"]) for p in phases]


def physical_joints(role, leg: int, gamma: float, rates: bool = False) -> np.ndarray:
    """The physical joints (A ankle, knee, hip, B hip, knee, ankle) from the six actuated
    joints in the plan's roles (chain order j2 j3 j7 j4 j5 j6), shape (..., 6).

    ``leg = 0``: leg A has the rear role, the columns are the roles'.  ``leg = 1``: leg A
    plays the front role and B the rear one; an angle across a joint in one convention is
    minus the other's plus a constant (eqs 21-22: gamma at the ankles, pi at the hips, 0
    at the knees); rates, accelerations and torques (``rates=True``) are only negated.
    """
    role = np.asarray(role, dtype=float)
    if leg == 0:
        return role.copy()
    c = np.zeros(6) if rates else np.array([gamma, 0.0, np.pi, np.pi, 0.0, gamma])
    # A ankle <- j6, A knee <- j5, A hip <- j4, B hip <- j7, B knee <- j3, B ankle <- j2
    return -role[..., [5, 4, 3, 2, 1, 0]] - c


def header(names: list[str], rate: float, directory, slope_rad: float = 0.0, robot=None) -> str:
    lines = [f"bip-opt export of {directory}: the planned sequence at {rate:g} Hz",
             *([f"robot: {robot}"] if robot is not None else []),
             *([f"on a slope of {np.degrees(slope_rad):g} deg: positions and angles in the ground's frame "
                "(X along it, Y along its normal; docs/gait.md, \"Slopes\")"] if slope_rad else []),
             "phases: " + ", ".join(f"{k} = {n}" for k, n in enumerate(names)),
             "between the nodes: the collocation scheme's interpolant (cubic Hermite angles, "
             "Hermite-Simpson's quadratic controls through the midpoints; docs/simulation.md)",
             "columns (name [unit]: meaning):"]
    lines += [f"  {name} [{unit}]: {what}" for name, unit, what in columns()]
    return "\n".join(lines)


def export_directory(directory, out, rate: float = 1000.0, fmt: str = "csv") -> Path:
    """Write the reference time series of a converged results directory.

    Raises
    ------
    BipOptError
        A directory without a converged run, a rate <= 0, an unknown format, an output
        path that cannot be written: before any work.
    """
    from ..viz.results import check_playable, load

    rate = check_rate(rate)
    if fmt not in FORMATS:
        raise ParameterError("fmt", fmt, f"choose {' or '.join(FORMATS)}")
    res = load(directory)
    check_playable(res)
    out = Path(out)
    check_file_target(out, "the reference file")
    data, names = reference(res.model(), res.phases, rate)
    head = header(names, rate, directory, res.slope_rad, res.robot_urdf)
    cols = [c for c, _, _ in columns()]
    if fmt == "csv":
        def write(fh):
            buf = io.StringIO()
            np.savetxt(buf, data, delimiter=",", fmt="%.17g", header=head + "\n" + ",".join(cols), comments="# ")
            fh.write(buf.getvalue().encode())
    else:
        def write(fh):
            np.savez_compressed(fh, data=data, columns=np.array(cols), units=np.array([u for _, u, _ in columns()]),
                                phases=np.array(names), header=np.array(head))
    atomic_write(out, write)
    return out
