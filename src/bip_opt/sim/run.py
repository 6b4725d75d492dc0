"""A planned sequence played in MuJoCo: feedforward torques plus joint-space PD tracking.

The robot starts in the first phase's planned start state (at rest on the ground for a
walk) and plays the phases in order.  At each switch from a double support to a single
support the plan exchanges the legs (eqs 21-22: the front foot, now flat, becomes the
stance foot L1); the simulator does the same with its own state: every link keeps its
position and velocity and takes the role the plan gives it (:func:`swap_roles`).  The
two legs of Table 1 differ in inertia, and the plan's every step uses the rear leg's
values for the stance leg, so the simulated robot does too (docs/simulation.md).

The controller, at every MuJoCo step of ``SimSettings.timestep_s``::

    tau = tau_plan(t) + kp (phi_plan(t) - phi) + kd (phidot_plan(t) - phidot),  clipped to +-torque_Nm

on the six actuated joints, with phi_plan the planned angles and tau_plan the planned
torques, both the collocation scheme's interpolant between the nodes
(:class:`bip_opt.gait.interpolant.PhaseInterpolant`).
``kp = kd = 0`` (``--feedforward-only``) plays the torques open loop; each phase is then
started from its own planned start state, and the time until a joint is 0.05 rad off is
reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from ..errors import BipOptError
from ..gait.interpolant import PhaseInterpolant
from ..gait.transitions import TransitionState, legs_swapped, point_velocity, swap_legs
from ..model import BipModel
from .model import CONTACTS, SimModel

#: a planned contact may carry no force this long (s) before it counts as lost
LOST_AFTER_S = 0.010
#: feedforward only: a phase has "drifted" once a joint is this far from the plan (rad)
DRIFT_RAD = 0.05
#: fell: the hip below this fraction of its standing height, or the trunk this far from upright (rad)
FALL_HIP_FRACTION = 0.5
FALL_TRUNK_RAD = math.radians(45.0)


# ----------------------------------------------------------------------------------------
# the plan as functions of time
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlannedPhase:
    """One phase of a results directory, as the simulator reads it.

    Attributes
    ----------
    name, kind : str
    t0, t1 : float
        s.
    origin_x : float
        World X of the phase's rear-foot tip B1 (m).
    switch_time : float
        DSP: the end of the heel rocker (s); NaN in SSP.
    plan : PhaseInterpolant
        The scheme's interpolant of the phase's arrays.
    """

    name: str
    kind: str
    t0: float
    t1: float
    origin_x: float
    switch_time: float
    plan: PhaseInterpolant

    @classmethod
    def from_arrays(cls, p: dict) -> "PlannedPhase":
        plan = PhaseInterpolant(p)
        return cls(str(p["name"]), str(p["kind"]), plan.t0, plan.t1, float(p.get("origin_x", 0.0)),
                   float(p.get("switch_time", np.nan)), plan)

    @classmethod
    def standing(cls, theta7, tau, reactions, seconds: float, name: str = "standing") -> "PlannedPhase":
        """A posture held at rest on the flat stance foot for ``seconds`` (a constant "plan").

        Parameters
        ----------
        theta7 : ndarray, shape (7,)
            Paper angles (theta_1 of a flat foot).
        tau : ndarray, shape (6,)
            The torques that hold it (:func:`bip_opt.gait.transitions.static_torques`).
        reactions : ndarray, shape (3,)
            (T, N_A1, N_B1) of the stance foot (N).
        """
        t = np.array([0.0, float(seconds)])
        theta = np.tile(np.asarray(theta7, dtype=float), (2, 1))
        zero = np.zeros((2, 7))
        return cls.from_arrays({"name": name, "kind": "ssp", "t": t, "theta": theta, "theta_dot": zero,
                                "tau": np.tile(tau, (2, 1)), "contact_rear": np.tile(reactions, (2, 1)),
                                "contact_front": np.zeros((2, 3))})

    def angles(self, t: float):
        """(theta, theta_dot) of the plan at time t (the scheme's interpolant)."""
        theta, theta_dot, _ = self.plan.angles(t)
        return theta, theta_dot

    def torques(self, t: float) -> np.ndarray:
        return self.plan.torques(t)

    def normal_forces(self, t: float) -> dict:
        """Planned normal force (N) at each sole end; 0 where the plan has no contact."""
        r, f = self.plan.contacts(t)
        return {"A1": r[1], "B1": r[2], "A6": f[1], "B6": f[2]}

    def held(self, t: float) -> tuple:
        """The sole ends the plan holds on the ground at time t."""
        if self.kind == "ssp":
            return ("A1", "B1")
        if t >= self.switch_time:
            return ("B1", "A6", "B6")
        return ("B1", "A6")


# ----------------------------------------------------------------------------------------
# kinematics shared by the plan and the simulation
# ----------------------------------------------------------------------------------------
class Kinematics:
    """World points of the robot from (root (x, z), phi), with Pinocchio (the model rooted at B1)."""

    def __init__(self, bip: BipModel):
        self.bip = bip
        self.model = bip.full
        self.data = self.model.createData()
        self.fid = {n: self.model.getFrameId(n) for n in ("hip", "A1", "B1", "A6", "B6")}

    def points(self, root, phi) -> dict:
        pin.framesForwardKinematics(self.model, self.data, phi)
        return {n: self.data.oMf[i].translation[[0, 2]] + root for n, i in self.fid.items()}


def planned_state(bip: BipModel, ph: PlannedPhase, t: float):
    """(root, phi, root velocity, phidot) of the plan at t: B1 at (origin_x, 0) and still."""
    theta, theta_dot = ph.angles(t)
    return (np.array([ph.origin_x, 0.0]), bip.dsp.phi_from_theta(theta), np.zeros(2),
            bip.dsp.phidot_from_thetadot(theta_dot))


def swap_roles(bip: BipModel, kin: Kinematics, root, phi, root_v, phidot):
    """The state with the legs' roles exchanged (eqs 21-22): the front foot becomes L1,
    rooted at its tip B6; each link keeps its position and velocity."""
    old = TransitionState("sim", bip.dsp.theta_from_phi(phi), bip.dsp.thetadot_from_phidot(phidot))
    new = swap_legs(bip, old)
    new_root = kin.points(root, phi)["B6"]
    new_root_v = root_v + point_velocity(bip, old, "B6")
    return new_root, bip.dsp.phi_from_theta(new.theta), new_root_v, bip.dsp.phidot_from_thetadot(new.theta_dot)


# ----------------------------------------------------------------------------------------
# one phase in MuJoCo
# ----------------------------------------------------------------------------------------
@dataclass
class PhaseTrace:
    """What the simulation recorded in one phase, one row per MuJoCo step (after it)."""

    name: str
    kind: str
    t: np.ndarray
    phi: np.ndarray  # (n, 7)
    phi_plan: np.ndarray
    root: np.ndarray  # (n, 2)
    hip: np.ndarray
    hip_plan: np.ndarray
    theta7: np.ndarray
    theta7_plan: np.ndarray
    tau: np.ndarray  # (n, 6) applied
    tau_plan: np.ndarray
    saturated: np.ndarray  # (n, 6) bool
    normal: dict  # sphere -> (n,) N
    normal_plan: dict
    tangential: dict
    contact_x: dict  # sphere -> (n,) rolling-corrected X of the contact point (m)
    held: dict  # sphere -> (n,) bool: planned on the ground
    height: dict  # sphere -> (n,) height of its lowest point above the ground (m; < 0: penetration)
    fell: bool = False
    fell_reason: str = ""


def _contact_forces(sm: SimModel, data, mujoco) -> tuple[dict, dict]:
    """Normal and tangential (world X) force (N) of the ground on each sphere."""
    normal = {n: 0.0 for n in sm.contact_geoms}
    tang = {n: 0.0 for n in sm.contact_geoms}
    by_geom = {g: n for n, g in sm.contact_geoms.items()}
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        g = c.geom1 if c.geom1 in by_geom else c.geom2 if c.geom2 in by_geom else None
        if g is None:
            continue
        mujoco.mj_contactForce(sm.model, data, i, f6)
        world = c.frame.reshape(3, 3).T @ f6[:3]
        if world[2] < 0:  # the force on the sphere points up
            world = -world
        normal[by_geom[g]] += world[2]
        tang[by_geom[g]] += world[0]
    return normal, tang


def simulate_phase(sm: SimModel, kin: Kinematics, ph: PlannedPhase, state, *, kp: float, kd: float,
                   standing_hip_z: float) -> tuple[PhaseTrace, tuple]:
    """Play one planned phase from ``state`` = (root, phi, root_v, phidot).

    Returns
    -------
    trace : PhaseTrace
    end_state : tuple
        The state at the phase's end (or at the fall).
    """
    import mujoco

    bip, m, s = sm.bip, sm.model, sm.settings
    d = mujoco.MjData(m)
    sm.set_state(d, *state)
    mujoco.mj_forward(m, d)
    dt = m.opt.timestep
    n = max(1, int(round((ph.t1 - ph.t0) / dt)))
    S_inv = bip.dsp.S_inv
    lim = s.torque_Nm
    r = s.sphere_radius_m
    foot_of = {"A1": 0, "B1": 0, "A6": 5, "B6": 5}
    rows = {k: [] for k in ("t", "phi", "phi_plan", "root", "hip", "hip_plan", "theta7", "theta7_plan",
                            "tau", "tau_plan", "sat")}
    normal = {c: [] for c in sm.contact_geoms}
    normal_plan = {c: [] for c in sm.contact_geoms}
    tang = {c: [] for c in sm.contact_geoms}
    cx = {c: [] for c in sm.contact_geoms}
    held = {c: [] for c in sm.contact_geoms}
    height = {c: [] for c in sm.contact_geoms}
    fell, why = False, ""
    upright = math.pi / 2 - sm.bip.slope_rad  # the world's vertical in the ground's frame
    for i in range(n):
        t = ph.t0 + i * dt
        theta_p, theta_dot_p = ph.angles(t)
        phi_p, phidot_p = S_inv @ theta_p, S_inv @ theta_dot_p
        root, phi, _, phidot = sm.get_state(d)
        ff = ph.torques(t)
        tau = ff + kp * (phi_p[1:] - phi[1:]) + kd * (phidot_p[1:] - phidot[1:])
        sat = np.abs(tau) > lim
        tau = np.clip(tau, -lim, lim)
        d.ctrl[:] = tau
        mujoco.mj_step(m, d)
        t1 = t + dt
        root, phi, _, phidot = sm.get_state(d)
        theta_p, _ = ph.angles(min(t1, ph.t1))
        phi_p = S_inv @ theta_p
        theta = bip.dsp.theta_from_phi(phi)
        pts = kin.points(root, phi)
        hip_p = kin.points(np.array([ph.origin_x, 0.0]), phi_p)["hip"]
        nf, tf = _contact_forces(sm, d, mujoco)
        npl = ph.normal_forces(min(t1, ph.t1))
        hold = ph.held(min(t1, ph.t1))
        for c, g in sm.contact_geoms.items():
            normal[c].append(nf[c])
            tang[c].append(tf[c])
            normal_plan[c].append(npl[c])
            cx[c].append(d.geom_xpos[g][0] + r * theta[foot_of[c]])
            held[c].append(c in hold)
            height[c].append(d.geom_xpos[g][2] - r)
        for k, v in (("t", t1), ("phi", phi), ("phi_plan", phi_p), ("root", root), ("hip", pts["hip"]),
                     ("hip_plan", hip_p), ("theta7", theta[6]), ("theta7_plan", theta_p[6]), ("tau", tau),
                     ("tau_plan", ff), ("sat", sat)):
            rows[k].append(v)
        if pts["hip"][1] < FALL_HIP_FRACTION * standing_hip_z:
            fell, why = True, f"the hip fell to {pts['hip'][1]:.3f} m at t = {t1:.3f} s"
        elif abs(theta[6] - upright) > FALL_TRUNK_RAD:
            fell, why = True, f"the trunk leaned {math.degrees(theta[6] - upright):.1f} deg at t = {t1:.3f} s"
        if fell or not np.all(np.isfinite(d.qpos)):
            fell = True
            why = why or f"the simulation diverged at t = {t1:.3f} s"
            break
    arr = {k: np.array(v) for k, v in rows.items()}
    trace = PhaseTrace(ph.name, ph.kind, arr["t"], arr["phi"], arr["phi_plan"], arr["root"], arr["hip"],
                       arr["hip_plan"], arr["theta7"], arr["theta7_plan"], arr["tau"], arr["tau_plan"],
                       arr["sat"], {c: np.array(v) for c, v in normal.items()},
                       {c: np.array(v) for c, v in normal_plan.items()}, {c: np.array(v) for c, v in tang.items()},
                       {c: np.array(v) for c, v in cx.items()}, {c: np.array(v, dtype=bool) for c, v in held.items()},
                       {c: np.array(v) for c, v in height.items()}, fell, why)
    return trace, sm.get_state(d)


# ----------------------------------------------------------------------------------------
# figures of merit
# ----------------------------------------------------------------------------------------
def _longest_run(mask: np.ndarray, dt: float) -> float:
    best = run = 0
    for v in mask:
        run = run + 1 if v else 0
        best = max(best, run)
    return best * dt


def _rel_rms(sim: np.ndarray, plan: np.ndarray) -> float | None:
    ref = float(np.sqrt(np.mean(plan ** 2)))
    if ref <= 0:
        return None
    return float(np.sqrt(np.mean((sim - plan) ** 2)) / ref)


def phase_metrics(trace: PhaseTrace, dt: float, slope: float = 0.0) -> dict:
    """The figures of one simulated phase (units in the keys); the trunk's angles from the
    world's vertical (``slope``: the ground's inclination, rad)."""
    err = np.abs(trace.phi[:, 1:] - trace.phi_plan[:, 1:])
    out = {
        "name": trace.name,
        "kind": trace.kind,
        "simulated_s": float(trace.t[-1] - trace.t[0] + dt) if trace.t.size else 0.0,
        "fell": trace.fell,
        "fell_reason": trace.fell_reason or None,
        "max_joint_error_deg": float(np.degrees(err.max())) if err.size else None,
        "max_hip_path_error_m": float(np.linalg.norm(trace.hip - trace.hip_plan, axis=1).max()),
        "max_trunk_error_deg": float(np.degrees(np.abs(trace.theta7 - trace.theta7_plan).max())),
        "trunk_angle_deg_range": [float(np.degrees(trace.theta7.min() + slope - math.pi / 2)),
                                  float(np.degrees(trace.theta7.max() + slope - math.pi / 2))],
        "max_abs_torque_Nm": float(np.abs(trace.tau).max()),
        "saturated_fraction": float(trace.saturated.any(axis=1).mean()),
        "joint_drift_s": None,
    }
    over = np.flatnonzero(err.max(axis=1) > DRIFT_RAD)
    out["joint_drift_s"] = float(trace.t[over[0]] - trace.t[0] + dt) if over.size else None
    slip, lost, gained, gap = {}, {}, {}, {}
    for c in trace.normal:
        h = trace.held[c]
        if h.any():
            idx = np.flatnonzero(h)
            x = trace.contact_x[c][idx]
            slip[c] = float(np.abs(x - x[0]).max())
            lost[c] = _longest_run(h & (trace.normal[c] <= 0.0), dt)
            gap[c] = float(trace.height[c][idx].max())
        gained[c] = float(np.count_nonzero(~h & (trace.normal[c] > 0.0)) * dt)
    out["max_slip_m"] = slip
    out["max_slip_all_m"] = max(slip.values()) if slip else 0.0
    out["longest_contact_lost_s"] = lost
    out["longest_contact_lost_all_s"] = max(lost.values()) if lost else 0.0
    out["max_gap_held_m"] = gap
    out["unplanned_contact_s"] = gained
    out["max_penetration_m"] = float(max(0.0, -min(trace.height[c].min() for c in trace.height)))
    forces = {}
    feet = {"rear": ("A1", "B1"), "front": ("A6", "B6")}
    for foot, ends in feet.items():
        sim = sum(trace.normal[c] for c in ends)
        plan = sum(trace.normal_plan[c] for c in ends)
        if np.any(plan > 0):
            forces[foot] = _rel_rms(sim, plan)
    out["normal_force_rel_rms"] = forces
    return out


# ----------------------------------------------------------------------------------------
# a whole results directory
# ----------------------------------------------------------------------------------------
#: the pass criteria of a tracked simulation (docs/simulation.md)
CRITERIA = {"max_joint_error_deg": 2.0, "max_slip_all_m": 2e-3, "longest_contact_lost_all_s": LOST_AFTER_S,
            "normal_force_rel_rms": 0.10}


@dataclass
class SimulationResult:
    """A simulated sequence.

    Attributes
    ----------
    success : bool
        Tracked (PD) mode: the robot did not fall and every phase meets :data:`CRITERIA`.
        Feedforward only: the robot did not fall in any phase (drift is reported, not judged).
    message : str
    mode : {"tracking", "feedforward"}
    phases : list of dict
        :func:`phase_metrics` of each phase, with ``failed`` (the criteria it misses).
    traces : list of PhaseTrace
    swaps : list of dict
        Kinetic energy before and after each exchange of the legs' roles (J).
    """

    success: bool
    message: str
    mode: str
    phases: list
    traces: list
    swaps: list


def _kinetic_energy(sm: SimModel, state) -> float:
    import mujoco

    d = mujoco.MjData(sm.model)
    sm.set_state(d, *state)
    mujoco.mj_forward(sm.model, d)
    mujoco.mj_energyPos(sm.model, d)
    mujoco.mj_energyVel(sm.model, d)
    return float(d.energy[1])


def simulate_results(sm: SimModel, phases: list, *, feedforward_only: bool = False) -> SimulationResult:
    """Simulate the planned phases of a results directory in order.

    Parameters
    ----------
    sm : SimModel
    phases : list of dict
        The phase arrays of a results directory (:func:`bip_opt.viz.results.load`), in
        sequence order.
    feedforward_only : bool
        Play the planned torques alone, each phase from its planned start state.
    """
    on_stair = [str(p["name"]) for p in phases if float(p.get("origin_y", 0.0)) != 0.0
                or str(p["name"]).startswith("stair_")]
    if on_stair:  # MuJoCo's scene has one level floor
        raise BipOptError(f"cannot simulate a walk that leaves level ground ({', '.join(on_stair)} stand on a "
                          "stair): the simulation has one level floor (docs/simulation.md)")
    bip = sm.bip
    kin = Kinematics(bip)
    planned = [PlannedPhase.from_arrays(p) for p in phases]
    kp, kd = (0.0, 0.0) if feedforward_only else (sm.settings.kp_Nm_rad, sm.settings.kd_Nms_rad)
    first = planned[0]
    root0, phi0, _, _ = planned_state(bip, first, first.t0)
    standing_hip_z = float(kin.points(root0, phi0)["hip"][1])
    dt = sm.model.opt.timestep
    traces, metrics, swaps = [], [], []
    state = planned_state(bip, first, first.t0)
    for k, ph in enumerate(planned):
        if feedforward_only:
            state = planned_state(bip, ph, ph.t0)
        elif k > 0 and legs_swapped(planned[k - 1].kind, ph.kind):
            before = _kinetic_energy(sm, state)
            state = swap_roles(bip, kin, *state)
            swaps.append({"before": ph.name, "kinetic_energy_J": [before, _kinetic_energy(sm, state)]})
        trace, state = simulate_phase(sm, kin, ph, state, kp=kp, kd=kd, standing_hip_z=standing_hip_z)
        traces.append(trace)
        met = phase_metrics(trace, dt, sm.bip.slope_rad)
        failed = []
        if not feedforward_only:
            for key, limit in CRITERIA.items():
                v = met[key]
                values = v.values() if isinstance(v, dict) else [v]
                if any(x is not None and x > limit for x in values):
                    failed.append(key)
        if trace.fell:
            failed.insert(0, "fell")
        met["failed"] = failed
        metrics.append(met)
        if trace.fell and not feedforward_only:
            break
    bad = [(m["name"], m["failed"]) for m in metrics if m["failed"]]
    if feedforward_only:
        ok = not any(m["fell"] for m in metrics)
        msg = "feedforward only: " + "; ".join(
            f"{m['name']} {'drifts 0.05 rad after %.3f s' % m['joint_drift_s'] if m['joint_drift_s'] else 'within 0.05 rad'}"
            for m in metrics)
    else:
        done = len(metrics) == len(planned) and not metrics[-1]["fell"]
        ok = done and not bad
        if ok:
            msg = "tracked: every phase meets the criteria"
        else:
            msg = "tracked: " + "; ".join(f"{n}: {', '.join(f)}" for n, f in bad)
    return SimulationResult(ok, msg, "feedforward" if feedforward_only else "tracking", metrics, traces, swaps)


__all__ = ["CONTACTS", "PlannedPhase", "SimulationResult", "simulate_results"]
