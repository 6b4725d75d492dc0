"""Transition states of a step from gait parameters: eqs (15)-(24).

Positions are in the frame of the step: origin at the tip B1 of the stance (later
rear) foot.  A transition state holds all seven paper angles and their rates; the
phase states x = (q, p) follow with the phase's mass matrix.

* toe-off x^i (start of SSP): stance foot flat, rear-foot tip B6 at (-L, 0) at rest
  (15), hip position and velocity, trunk angle and rate (23), rear-foot angle and rate
  (24).
* heel-touch x^t (end of SSP, start of DSP): front heel A6 at (L - l, 0) at rest (16),
  the front foot at rest as a whole (impactless), its inclination phi_6^t (24).
* end of DSP x^f: for a cyclic step, x^i with the legs swapped (21)-(22); the front
  foot then lies flat with its tip at L (20 holds by construction; tested).

Each posture is solved by Newton's method on Pinocchio frame positions (hip, foot
points) from a two-link inverse-kinematics guess that fixes the knee branch of (25).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from ..errors import ArgumentError, BipOptError, ConfigError
from ..model import BipModel
from .config import blame

if TYPE_CHECKING:  # annotations only: no import at run time
    from .config import GaitConfig


@dataclass(frozen=True)
class TransitionState:
    """A posture and its rates, all seven paper angles.

    Attributes
    ----------
    name : str
    theta : ndarray, shape (7,)
        rad.
    theta_dot : ndarray, shape (7,)
        rad/s.
    """

    name: str
    theta: np.ndarray
    theta_dot: np.ndarray

    def phase_q(self, kind: str) -> np.ndarray:
        return self.theta.copy() if kind == "dsp" else self.theta[1:].copy()

    def phase_qdot(self, kind: str) -> np.ndarray:
        if kind == "ssp" and abs(self.theta_dot[0]) > 1e-12:
            raise BipOptError(f"{self.name}: the stance foot moves (theta_1 rate {self.theta_dot[0]}), not a single-support state")
        return self.theta_dot.copy() if kind == "dsp" else self.theta_dot[1:].copy()

    def phase_x(self, dyn) -> np.ndarray:
        """x = (q, p) of the phase of ``dyn`` (HamiltonianDynamics)."""
        q, qdot = self.phase_q(dyn.kind), self.phase_qdot(dyn.kind)
        d = dyn.create_data()
        return np.concatenate([q, dyn.momentum(d, q, qdot)])


def _e(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _two_link(base, target, l1, l2, sign, where: str, key: str, value=None, hint: str = ""):
    d = np.asarray(target) - np.asarray(base)
    D = float(np.linalg.norm(d))
    if D > l1 + l2 - 1e-9:
        why = (f"too far by {D - (l1 + l2):.2e} m" if D > l1 + l2
               else "the knee would be straight, a singular posture")
        raise ConfigError(
            key, value,
            f"{where}: unreachable posture, the hip is {D:.4f} m from the ankle but the leg "
            f"reaches {l1 + l2:.3f} m ({why}){hint}",
        )
    if D < abs(l1 - l2) + 1e-9:
        raise ConfigError(key, value, f"{where}: the hip is only {D:.4f} m from the ankle")
    psi = math.atan2(d[1], d[0])
    a = math.acos((l1 * l1 + D * D - l2 * l2) / (2 * l1 * D))
    a1 = psi + sign * a
    knee = np.asarray(base) + l1 * _e(a1)
    dd = np.asarray(target) - knee
    return a1, math.atan2(dd[1], dd[0])


class _Posture:
    """Newton solve of hip, trunk, foot-angle and foot-point equations."""

    def __init__(self, bip: BipModel):
        self.bip = bip
        self.m = bip.full
        self.d = self.m.createData()
        self.fid = {n: self.m.getFrameId(n) for n in ("hip", "A6", "B6")}

    def points(self, theta, names):
        ph = self.bip.dsp
        phi = ph.phi_from_theta(theta)
        pin.computeJointJacobians(self.m, self.d, phi)
        pin.updateFramePlacements(self.m, self.d)
        out = []
        for n in names:
            fid = self.fid[n]
            t = self.d.oMf[fid].translation
            J = pin.getFrameJacobian(self.m, self.d, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            out.append((np.array([t[0], t[2]]), J[[0, 2]] @ ph.S_inv))
        return out

    def solve(self, theta0, hip, trunk, theta6, foot_name, foot_pos, where):
        theta = np.array(theta0, dtype=float)
        for _ in range(30):
            (ph, Jh), (pf, Jf) = self.points(theta, ["hip", foot_name])
            r = np.concatenate([ph - hip, [theta[6] - trunk, theta[5] - theta6], pf - foot_pos])
            if np.abs(r).max() < 1e-13:
                return theta
            J = np.vstack([Jh, np.eye(7)[[6, 5]], Jf])[:, 1:]
            theta[1:] -= np.linalg.solve(J, r)
        raise BipOptError(f"{where}: posture equations did not converge (residual {np.abs(r).max():.2e})")

    def rates(self, theta, hip_v, trunk_rate, foot_rate, foot_name, where):
        (_, Jh), (_, Jf) = self.points(theta, ["hip", foot_name])
        J = np.vstack([Jh, np.eye(7)[[6, 5]], Jf])[:, 1:]
        rhs = np.concatenate([hip_v, [trunk_rate, foot_rate], [0.0, 0.0]])
        if np.linalg.cond(J) > 1e10:
            raise ConfigError(where, None, "singular posture (a leg is stretched): the rates are not determined")
        return np.concatenate([[0.0], np.linalg.solve(J, rhs)])


def _stance_leg_guess(bip, hip, where, key, value=None):
    r2, r3 = (bip_len(bip, j) for j in STANCE_LEG)
    # knee ahead of the ankle-hip line: phi_3 = theta_3 - theta_2 >= 0 (eq. 25)
    return _two_link(stance_ankle(bip), hip, r2, r3, -1.0, where, key, float(hip[1]) if value is None else value)


#: the joints whose distances to their parents are each leg's two link lengths: the stance
#: leg's shank and thigh (knee, hip), the swing leg's thigh and shank (knee, ankle)
STANCE_LEG = ("j3_knee_rear", "j7_hip_rear")
SWING_LEG = ("j5_knee_front", "j6_ankle_front")


def leg_reach(bip: BipModel, joints) -> float:
    """The reach (m) of the links ending at ``joints`` (:data:`STANCE_LEG`, :data:`SWING_LEG`)."""
    return sum(bip_len(bip, j) for j in joints)


def stance_ankle(bip: BipModel) -> np.ndarray:
    """Position (m) of the stance ankle, the stance foot flat with its tip at the origin."""
    return bip.foot.tip_to_ankle * _e(bip.theta1_flat)


def bip_len(bip: BipModel, joint: str) -> float:
    """Distance from a joint to its parent joint (m), read from the URDF placements."""
    m = bip.full
    return float(np.linalg.norm(m.jointPlacements[m.getJointId(joint)].translation))


def _single_support_state(bip: BipModel, cfg: GaitConfig, section: str, c: dict, theta6: float, foot: str,
                          foot_pos: np.ndarray, ankle: np.ndarray, foot_rate: float,
                          check_torques: bool = True) -> TransitionState:
    """Stance foot flat; hip, trunk, swing-foot angle and one swing-foot point given (eqs 23-24).

    Checked here, before any solving: both legs reach (:func:`_swing_leg_guess`), and
    (``check_torques``) the torques that hold the posture against gravity are within
    ``limits.torque_Nm`` (:func:`check_holding_torques`).
    """
    mismatch = bip.matches(cfg)
    if mismatch:
        raise ArgumentError(mismatch)
    hip = np.array([c["hip_x_m"], c["hip_y_m"]])
    _check_feet_apart(bip, cfg, section, ankle)
    # a hip out of the stance leg's reach: too high (hip_y_m), else too far ahead or behind
    # (hip_x_m, or the step length when hip_x_m = "auto" follows it)
    too_high = hip[1] - stance_ankle(bip)[1] >= leg_reach(bip, STANCE_LEG)
    key, value, note = blame(cfg, (f"{section}.hip_y_m",) if too_high else (f"{section}.hip_x_m", f"{section}.hip_y_m"))
    where = f"{section} (stance leg{'; ' + note if note else ''})"
    a2, a3 = _stance_leg_guess(bip, hip, where, key, value)
    a4, a5 = _swing_leg_guess(bip, cfg, section, hip, ankle)
    # trunk_angle_deg is from the world's horizontal (docs/gait.md, "Slopes"); - 0.0 on level ground
    trunk = math.radians(c["trunk_angle_deg"]) - cfg.gait.slope_rad
    theta0 = np.array([bip.theta1_flat, a2, a3, a4, a5, theta6, trunk])
    ps = _Posture(bip)
    theta = ps.solve(theta0, hip, trunk, theta6, foot, foot_pos, section)
    rates = ps.rates(theta, np.array([c["hip_vx_m_s"], c["hip_vy_m_s"]]), c["trunk_rate_rad_s"],
                     foot_rate, foot, section)
    state = TransitionState(section, theta, rates)
    if check_torques:
        check_holding_torques(bip, state, cfg, section)
    return state


#: the kind of posture of each transition table: a toe-off, a heel-touch, or standing still
SECTION_KINDS = {"toe_off": "toe_off", "decel_toe_off": "toe_off", "heel_touch": "heel_touch",
                 "start": "standing", "stop": "standing"}


def _section_geometry(bip: BipModel, cfg, section: str, rise: float = 0.0, hip_dy: float = 0.0):
    """The given quantities of the posture of table ``section`` (:data:`SECTION_KINDS`):
    (values, swing-foot angle theta_6, swing-foot point's frame, its position, the swing
    ankle's position, the swing foot's rate), eqs (15)-(16), (23)-(24).

    ``rise`` (m): the height of the swing foot's ground above the stance foot's (a
    stair's single supports: the rear foot below at a toe-off after a step up, the front
    foot above at a heel-touch onto it); ``hip_dy`` (m): the hip's height above the
    table's ``hip_y_m`` (docs/gait.md, "Stairs")."""
    f = bip.foot
    kind = SECTION_KINDS[section]
    if kind == "standing":  # feet together and flat, the swing foot on the stance foot's sole
        c = dict(asdict(cfg.table(section)), hip_vx_m_s=0.0, hip_vy_m_s=0.0, trunk_rate_rad_s=0.0)
        tip = np.zeros(2)
        return c, bip.theta6_flat, "B6", tip, tip + f.tip_to_ankle * _e(bip.theta1_flat), 0.0
    c = asdict(cfg.table(section))
    c["hip_y_m"] += hip_dy
    if kind == "toe_off":
        lift = _angle_param(c, section, "rear_heel_lift_deg")
        delta6 = bip.theta1_flat - lift  # tip -> ankle direction of the rear foot (eq. 24)
        tip = np.array([-cfg.gait.step_length_m, rise])
        return c, delta6 - f.gamma - math.pi, "B6", tip, tip + f.tip_to_ankle * _e(delta6), c["rear_foot_rate_rad_s"]
    theta6 = bip.theta6_flat + _angle_param(c, section, "front_toe_up_deg")
    heel = np.array([cfg.gait.step_length_m - f.sole_length, rise])
    return c, theta6, "A6", heel, heel - f.heel_to_ankle * _e(theta6), c["front_foot_rate_rad_s"]


def _section_state(bip: BipModel, cfg, section: str) -> TransitionState:
    """The posture of table ``section`` (:func:`_section_geometry`), balance not checked."""
    return _single_support_state(bip, cfg, section, *_section_geometry(bip, cfg, section))


#: reach (m) that the optimizer's linearized posture constraints keep in reserve
#: (:func:`posture_margins`): a knee bent by about 3 degrees; at a straight knee the
#: posture is singular and the rates at toe-off are not determined (docs/ocp.md)
REACH_RESERVE_M = 1e-3


def posture_margins(bip: BipModel, cfg, section: str) -> dict:
    """Scaled margins of the posture conditions of table ``section``, >= 0 where met.

    * ``<section>.stance_leg_reach``, ``<section>.swing_leg_reach``: (reach -
      REACH_RESERVE_M - hip-to-ankle distance) / reach, the legs' reach of
      :func:`_two_link` (a margin below -REACH_RESERVE_M / reach: no posture);
    * ``<section>.holding_torque.<joint>``: (limit - |tau_j|) / limit with tau the
      torques that hold the posture at rest (:func:`check_holding_torques`);
    * standing postures, ``<section>.heel_force``, ``<section>.tip_force``:
      (N - gait.min_normal_force_N) / (m g) of the sole's ends at rest
      (:func:`check_static_balance`).

    The torques and forces are left out where a leg does not reach (no posture).
    These are what :mod:`bip_opt.gait.optimize` linearizes in its steps; every one
    of them is a continuous function of the table's values.
    """
    c, theta6, foot, foot_pos, ankle, foot_rate = _section_geometry(bip, cfg, section)
    hip = np.array([c["hip_x_m"], c["hip_y_m"]])
    out = {}
    reached = True
    for leg, a, joints in (("stance", stance_ankle(bip), STANCE_LEG), ("swing", ankle, SWING_LEG)):
        reach = leg_reach(bip, joints)
        dist = float(np.linalg.norm(hip - a))
        out[f"{section}.{leg}_leg_reach"] = (reach - REACH_RESERVE_M - dist) / reach
        reached = reached and dist < reach - 1e-9
    if not reached:
        return out
    state = _single_support_state(bip, cfg, section, c, theta6, foot, foot_pos, ankle, foot_rate,
                                  check_torques=False)
    limit = cfg.limits.torque_Nm
    for name, t in zip(bip.ssp.joint_names, static_torques(bip, state)):
        out[f"{section}.holding_torque.{name}"] = (limit - abs(float(t))) / limit
    if SECTION_KINDS[section] == "standing":
        r = static_reactions(bip, state)
        weight = -bip.total_mass * bip.gravity_vector[1]  # the normal load, m g on level ground
        nmin = cfg.gait.min_normal_force_N
        out[f"{section}.heel_force"] = (float(r[1]) - nmin) / weight
        out[f"{section}.tip_force"] = (float(r[2]) - nmin) / weight
    return out


def _swing_leg_guess(bip: BipModel, cfg: GaitConfig, section: str, hip: np.ndarray, ankle: np.ndarray):
    """Swing-leg angles reaching ``ankle`` from ``hip``, knee ahead of the hip-ankle line
    (phi_5 = theta_5 - theta_4 <= 0, eq. 25).

    The swing ankle is where the step length puts it, the hip where the section puts
    it (and the stance leg reaches it): an ankle out of reach is reported against
    ``gait.step_length_m``, with the hip's keys named in the message.
    """
    r4, r5 = (bip_len(bip, j) for j in SWING_LEG)
    key, value, note = blame(cfg, ("gait.step_length_m", f"{section}.hip_x_m", f"{section}.hip_y_m"))
    hint = (f"; {note + '; ' if note else ''}shorten the step or move the hip ({section}.hip_x_m, {section}.hip_y_m) = "
            f"({hip[0]:.3f}, {hip[1]:.3f}) m")
    return _two_link(hip, ankle, r4, r5, +1.0, f"{section} (swing leg)", key, value, hint)


def _check_feet_apart(bip: BipModel, cfg, section: str, ankle: np.ndarray) -> None:
    """Both ankles within the two legs' reach of one hip, else ConfigError on the step length."""
    apart = float(np.linalg.norm(ankle - stance_ankle(bip)))
    reach = leg_reach(bip, STANCE_LEG + SWING_LEG)
    if apart > reach - 1e-9:
        angle = {"toe_off": "rear_heel_lift_deg", "heel_touch": "front_toe_up_deg"}.get(SECTION_KINDS[section])
        key, value, note = blame(cfg, ("gait.step_length_m",) + ((f"{section}.{angle}",) if angle else ()))
        raise ConfigError(
            key, value,
            f"{section}: {note + ': ' if note else ''}the ankles are {apart:.4f} m apart but the legs reach "
            f"{reach:.3f} m together: no hip position can stand on both feet (shorten the step)",
        )


def _angle_param(c: dict, section: str, key: str) -> float:
    v = math.radians(c[key])
    if not 0.0 <= v < math.pi / 2:
        raise ConfigError(f"{section}.{key}", c[key], "must lie in [0, 90)")
    return v


def toe_off_state(bip: BipModel, cfg: GaitConfig, section: str = "toe_off", rise: float = 0.0,
                  hip_dy: float = 0.0, name: str | None = None) -> TransitionState:
    """x^i of the cyclic step (start of the single support); ``section`` names the table
    of the configuration ("decel_toe_off" for the end of the decelerating DSP); ``rise``
    and ``hip_dy`` (m): the rear foot's ground above the stance foot's and the hip's
    shift (:func:`_section_geometry`; a stair's toe-off), ``name`` the state's
    (``section``'s by default)."""
    geometry = _section_geometry(bip, cfg, section, rise, hip_dy)  # the lift angle checked first
    check_clearance_height(bip, cfg)  # the swing that starts here must clear the curve (27)
    state = _single_support_state(bip, cfg, section, *geometry)
    return state if name is None else TransitionState(name, state.theta, state.theta_dot)


def standing_state(bip: BipModel, cfg: GaitConfig, section: str) -> TransitionState:
    """Standing still, feet together and flat (the swing foot on the stance foot's sole),
    checked for static balance (``section``: "start" or "stop")."""
    state = _section_state(bip, cfg, section)
    check_static_balance(bip, state, cfg, section)
    return state


def static_torques(bip: BipModel, state: TransitionState) -> np.ndarray:
    """URDF joint torques (N m, chain order j2 j3 j7 j4 j5 j6) that hold a posture at rest,
    gravity only: the stance foot flat on the ground, the other foot off it (single support)."""
    from ..dynamics import HamiltonianDynamics

    dyn = HamiltonianDynamics(bip, "ssp")
    return np.linalg.solve(bip.ssp.B, dyn.gravity(dyn.create_data(), state.phase_q("ssp")))


def static_reactions(bip: BipModel, state: TransitionState) -> np.ndarray:
    """(T_AB1, N_A1, N_B1) in N of a posture held at rest on the flat stance foot."""
    from ..dynamics import HamiltonianDynamics
    from ..constraints import ReactionMap

    dyn = HamiltonianDynamics(bip, "ssp")
    d = dyn.create_data()
    q = state.phase_q("ssp")
    rm = ReactionMap(dyn)
    r0, R = rm.calc(rm.create_data(), d, np.concatenate([q, np.zeros(6)]))
    return r0 + R @ static_torques(bip, state)


def check_holding_torques(bip: BipModel, state: TransitionState, cfg: GaitConfig, section: str) -> None:
    """The torques that hold the posture against gravity within ``limits.torque_Nm``, else ConfigError.

    For a standing posture this is exact: standing still takes these torques.  At
    toe-off and heel-touch the robot moves and its torques differ from these by the
    inertial terms; a bound below the static torque means the joint cannot carry its
    share of the weight in that posture, which the settings are taken to require
    (docs/runs.md).
    """
    from ..model import PAPER_TORQUE_NAMES

    limit = cfg.limits.torque_Nm
    tau = static_torques(bip, state)
    j = int(np.argmax(np.abs(tau)))
    if abs(tau[j]) > limit:
        joint = bip.ssp.joint_names[j]
        raise ConfigError(
            "limits.torque_Nm", limit,
            f"the {section} posture needs {abs(tau[j]):.1f} N·m at joint {joint} ({PAPER_TORQUE_NAMES[j]}) "
            f"to hold it against gravity (stance foot flat, at rest), more than the bound",
        )


def clearance_height_limit(bip: BipModel) -> float:
    """Height (m) above the ground that no point of the swing foot can exceed in single support.

    The stance ankle is ``ankle_height`` above the flat stance foot, the hip at most
    the stance leg's length (r2 + r3) from it, the swing ankle at most the swing leg's
    (r4 + r5) from the hip, and every sole point at most max(|O A|, |O B|) from its
    ankle.  A clearance curve higher than their sum cannot be cleared by any posture:
    a necessary condition only, which catches the clearly impossible heights.
    """
    f = bip.foot
    legs = leg_reach(bip, STANCE_LEG + SWING_LEG)
    return f.ankle_height + legs + max(f.tip_to_ankle, f.heel_to_ankle)


def check_clearance_height(bip: BipModel, cfg: GaitConfig) -> None:
    """``clearance.height_m`` below :func:`clearance_height_limit`, else ConfigError."""
    h = cfg.clearance.height_m
    h_max = clearance_height_limit(bip)
    if h >= h_max:
        raise ConfigError(
            "clearance.height_m", h,
            f"must be below {h_max:.3f} m, the highest the swing foot can be lifted (stance ankle height "
            f"+ both legs' length + the foot, with the stance foot flat)",
        )


def obstacle_zones(bip: BipModel, cfg: GaitConfig, step="cyclic") -> tuple:
    """The :class:`bip_opt.terrain.Zone` of the obstacles of ``step`` ("cyclic", or a
    ``[[step]]``'s index) in the step's frame, all of them checked (:func:`check_obstacles`)."""
    check_obstacles(bip, cfg)
    return tuple(o.zone(f"obstacle[{i}]") for i, o in enumerate(cfg.obstacles) if o.step == step)


def check_obstacles(bip: BipModel, cfg: GaitConfig) -> None:
    """Each ``[[obstacle]]``'s zone between the stance foot's tip (0) and the landing
    foot's heel (L - l), and lower than any sole point of the swing foot can rise over
    it; else ConfigError naming ``obstacle[i]``'s key, its value and the limit.

    The height bound is necessary only: every sole point of the swing foot lies within
    (r2 + r3) + (r4 + r5) + max(|OA|, |OB|) of the stance ankle O1 (both legs and the
    foot), so over the abscissa X no sole point rises above
    y_O1 + sqrt(R^2 - (X - x_O1)^2); each of the zone's top corners (the grown box's,
    a bell's apex: :meth:`bip_opt.terrain.Zone.corner_points`) must be below it."""
    if not cfg.obstacles:
        return
    f = bip.foot
    L, ell = cfg.gait.step_length_m, f.sole_length
    reach = leg_reach(bip, STANCE_LEG + SWING_LEG) + max(f.tip_to_ankle, f.heel_to_ankle)
    x_o1, y_o1 = stance_ankle(bip)
    for i, obstacle in enumerate(cfg.obstacles):
        zone = obstacle.zone()
        lo, hi = zone.support
        what = (f"its zone [{lo:.4g}, {hi:.4g}] m (the box and its margin_m = {zone.margin:g} m, with "
                f"shoulders a margin wide)" if zone.shape == "box" else f"its bell [{lo:.4g}, {hi:.4g}] m")
        if not lo > 0.0:
            raise ConfigError(f"obstacle[{i}].x_m", list(obstacle.x_m),
                              f"{what} overlaps the stance foot, which lies on [{-ell:g}, 0] m: the zone must "
                              f"start beyond its tip, at X > 0")
        if not hi < L - ell:
            raise ConfigError(f"obstacle[{i}].x_m", list(obstacle.x_m),
                              f"{what} overlaps the landing foot, which lies on [{L - ell:.4g}, {L:.4g}] m at "
                              f"gait.step_length_m = {L:g}: the zone must end before its heel, at X < {L - ell:.4g} m")
        for xc, yc in zone.corner_points():
            top_max = y_o1 + math.sqrt(max(reach**2 - (xc - x_o1) ** 2, 0.0))
            if not yc < top_max:
                raise ConfigError(f"obstacle[{i}].height_m", obstacle.height_m,
                                  f"the zone's top {yc:.4g} m must be below {top_max:.3f} m, the highest a sole "
                                  f"point of the swing foot can rise at X = {xc:.4g} m (both legs and the foot "
                                  f"stretched from the stance ankle)")


def swing_obstacles(zones, L: float, path, behind=None) -> tuple:
    """The copies z + k L of the step's obstacle zones that a swing from ``path[0]`` to
    ``path[1]`` (the swing foot's lift-off tip and landing heel, phase frame, m) passes
    over: an obstacle of the cyclic step lies between every two footprints, one step
    length L apart, so in a single support's frame it lies ahead of the stance foot and
    behind it (shifted by -L).  ``behind``: the zones of the gap behind the stance foot
    where they are not ``zones`` (a walk's steps, each with obstacles of its own)."""
    out = []
    for k in (-1, 0):
        for z in (zones if k == 0 or behind is None else behind):
            c = z.shifted(k * L, z.label + (" (one step back)" if k else ""))
            lo, hi = c.support
            if lo >= path[0] and hi <= path[1]:
                out.append(c)
    return tuple(out)


def com_velocity(bip: BipModel, state: TransitionState) -> np.ndarray:
    """Velocity (m/s) of the robot's centre of mass in the sagittal plane (X, Y)."""
    m = bip.full
    d = m.createData()
    pin.centerOfMass(m, d, bip.dsp.phi_from_theta(state.theta), bip.dsp.S_inv @ state.theta_dot)
    return np.array(d.vcom[0])[[0, 2]]


def loaded_point_seconds(spec) -> tuple[float, str]:
    """(sum over the contact points that must carry at least ``gait.min_normal_force_N``
    of the time each must, in s; their names) in a phase: the stance heel and tip in a
    single support; the rear tip and the front heel over the heel rocker, and the front
    tip too once the front foot lies flat (the rows of :class:`bip_opt.pmp.Piece`)."""
    if spec.kind == "ssp":
        return 2.0 * spec.duration, "stance heel and tip"
    eps = spec.heel_rocker
    return 2.0 * eps + 3.0 * (spec.duration - eps), "rear tip, front heel, and front tip once the foot is flat"


#: relative allowance of :func:`check_contact_momentum`: the solver holds the contact rows at
#: its nodes only, so a solved phase's impulses can differ from the balance by round-off and
#: the quadrature (measured on the cyclic step: 0.02 %); a margin within this of its bound is
#: left to the solver, not refused
MOMENTUM_SLACK = 1e-3


def check_contact_momentum(bip: BipModel, cfg, specs) -> None:
    """Refuse, before any solving, a normal-force margin or a friction coefficient that no
    motion between a phase's fixed end states can meet (docs/runs.md).

    Over a phase of duration T the ground's normal forces (all along the ground's normal
    Y) give the impulse m (g T + dv_y), dv the change of the centre of mass's velocity
    between the end states, which are fixed; their tangential forces give m dv_x (on a
    slope, m (dv - g T) in the ground's frame, g the gravity vector).  Hence
    two necessary conditions, exact consequences of the momentum balance:

    * ``gait.min_normal_force_N`` times the loaded points' seconds
      (:func:`loaded_point_seconds`) at most m (g T + dv_y): a margin above the weight
      that the points share cannot be met by any gait;
    * m |dv_x| at most ``gait.friction_coefficient`` m (g T + dv_y), since
      |sum T_i| <= f sum N_i at every instant.

    Raises
    ------
    ConfigError
        Naming the key, the phase, the impulse needed and the one the ground can give.
    """
    m = bip.total_mass
    gx, gy = bip.gravity_vector  # (0, -g) on level ground
    nmin, f = cfg.gait.min_normal_force_N, cfg.gait.friction_coefficient
    cos = " cos(slope)" if gx != 0.0 else ""  # the normal share of g, in the messages
    for spec in specs:
        T = spec.duration
        dv = com_velocity(bip, spec.end) - com_velocity(bip, spec.start)
        normal = m * (dv[1] - gy * T)  # N s, the integral of the total normal force
        tangential = m * (dv[0] - gx * T)  # N s, of the total tangential force
        seconds, points = loaded_point_seconds(spec)
        if nmin * seconds > (1.0 + MOMENTUM_SLACK) * normal:
            raise ConfigError(
                "gait.min_normal_force_N", nmin,
                f"{spec.name}: its loaded contact points ({points}) must each carry at least this, "
                f"{seconds:.4g} point-seconds over the phase's {T:.4g} s, an impulse of {nmin * seconds:.4g} N s, "
                f"but the ground gives only "
                f"m (g{cos} T + dv_y) = {normal:.4g} N s over the phase "
                f"({'normal' if gx != 0.0 else 'vertical'} momentum, dv_y = {dv[1]:+.3f} m/s "
                f"between its fixed end states): at most {normal / seconds:.4g} N per point on average",
            )
        if abs(tangential) > (1.0 + MOMENTUM_SLACK) * f * normal:
            along = f" and gravity's share along the slope is {-m * gx * T:+.4g} N s:" if gx != 0.0 else ","
            raise ConfigError(
                "gait.friction_coefficient", f,
                f"{spec.name}: the centre of mass's forward velocity changes by {dv[0]:+.3f} m/s over {T:.4g} s "
                f"between the phase's fixed end states{along} a tangential impulse of {abs(tangential):.4g} N s, but "
                f"friction gives at most f m (g{cos} T + dv_y) = {f * normal:.4g} N s: "
                f"f must be at least {abs(tangential) / normal:.4g}",
            )


def check_static_balance(bip: BipModel, state: TransitionState, cfg: GaitConfig, section: str) -> None:
    """Both sole-end forces at least the contact margin, else ConfigError on hip_x_m."""
    r = static_reactions(bip, state)
    nmin = cfg.gait.min_normal_force_N
    if min(r[1], r[2]) < nmin:
        ell = bip.foot.sole_length
        x_cop = -ell * r[1] / (r[1] + r[2])
        weight = -bip.total_mass * bip.gravity_vector[1]  # the normal load, m g on level ground
        if 2.0 * nmin > weight:  # no posture: the two ends share the weight
            raise ConfigError(
                "gait.min_normal_force_N", nmin,
                f"standing still ({section}), the heel and the tip of the sole share the weight m g{' cos(slope)' if bip.slope_rad else ''} = {weight:.1f} N: "
                f"both cannot carry {nmin:g} N, whatever the posture (at most {weight / 2:.1f} N each)",
            )
        key, value, note = blame(cfg, (f"{section}.hip_x_m", "gait.min_normal_force_N"))
        raise ConfigError(
            key, value,
            f"{note + ': ' if note else ''}statically unbalanced standing posture: centre of pressure at X = {x_cop:.4f} m, "
            f"heel force {r[1]:.1f} N, tip force {r[2]:.1f} N; both must be >= {nmin} N "
            f"(sole from X = {-ell:.3f} to 0)",
        )


def heel_touch_state(bip: BipModel, cfg: GaitConfig, rise: float = 0.0, hip_dy: float = 0.0,
                     name: str | None = None) -> TransitionState:
    """x^t of the cyclic step (end of the single support, start of the double support);
    ``rise`` and ``hip_dy`` (m): the front foot's ground above the stance foot's and the
    hip's shift (a stair's heel-touch), ``name`` the state's ("heel_touch" by default)."""
    state = _single_support_state(bip, cfg, "heel_touch", *_section_geometry(bip, cfg, "heel_touch", rise, hip_dy))
    return state if name is None else TransitionState(name, state.theta, state.theta_dot)


def swap_legs(bip: BipModel, state: TransitionState, name: str = "end_dsp") -> TransitionState:
    """The posture with the legs exchanged, eqs (21)-(22) (general form).

    theta_1^f = theta_6^i + gamma + pi, theta_2^f = theta_5^i + pi, theta_3^f = theta_4^i + pi,
    theta_4^f = theta_3^i - pi, theta_5^f = theta_2^i - pi, theta_6^f = theta_1^i - gamma - pi,
    theta_7^f = theta_7^i; the rates are exchanged the same way.
    """
    g = bip.foot.gamma
    th, w = state.theta, state.theta_dot
    theta = np.array([
        th[5] + g + math.pi, th[4] + math.pi, th[3] + math.pi,
        th[2] - math.pi, th[1] - math.pi, th[0] - g - math.pi, th[6],
    ])
    rates = np.array([w[5], w[4], w[3], w[2], w[1], w[0], w[6]])
    return TransitionState(name, theta, rates)


def legs_swapped(before: str, after: str) -> bool:
    """Whether the plan exchanges the legs (:func:`swap_legs`) between a phase of kind
    ``before`` and the next one of kind ``after``: at each toe-off, from a double support
    to a single support, the front foot becoming the stance foot L1."""
    return before == "dsp" and after == "ssp"


def point_velocity(bip: BipModel, state: TransitionState, frame: str) -> np.ndarray:
    """Velocity (m/s) of a named frame's origin in the sagittal plane."""
    ph = bip.dsp
    m = bip.full
    d = m.createData()
    phi = ph.phi_from_theta(state.theta)
    pin.computeJointJacobians(m, d, phi)
    pin.updateFramePlacements(m, d)
    J = pin.getFrameJacobian(m, d, m.getFrameId(frame), pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return J[[0, 2]] @ ph.S_inv @ state.theta_dot


# --------------------------------------------------------------------------------------
# a stair (``[stair]``, ``bip-opt step stair``; docs/gait.md, "Stairs")
# --------------------------------------------------------------------------------------
#: the steps (m) in which "auto" searches the hip's shift at a stair's transitions
STAIR_SHIFT_STEP_M = 1e-3
#: how far (m) inside the shifts that give a posture "auto" stays on both sides
STAIR_SHIFT_RESERVE_M = 5e-3


def stair_edge(bip: BipModel, cfg: GaitConfig) -> float:
    """The stair's edge (m) in the frame of the step onto it: ``stair.edge_fraction`` of
    the way from the stance foot's tip (0) to the landing heel (L - l)."""
    return cfg.stair.edge_fraction * (cfg.gait.step_length_m - bip.foot.sole_length)


def stair_rise_limit(bip: BipModel, cfg: GaitConfig, sign: float) -> float:
    """The largest |rise| (m) up (``sign`` = +1) or down (-1) at which the two ankles lie
    within both legs' reach at the stair's heel-touch and at its toe-off: a necessary
    condition of any posture (:func:`_check_feet_apart`), the hip aside."""
    reach = leg_reach(bip, STANCE_LEG + SWING_LEG) - 1e-9
    a0 = stance_ankle(bip)
    out = np.inf
    for section, s in (("heel_touch", sign), ("toe_off", -sign)):
        ankle = _section_geometry(bip, cfg, section)[4] - a0  # the swing ankle on level ground
        if abs(ankle[0]) >= reach:
            return 0.0
        dy_max = math.sqrt(reach * reach - ankle[0] ** 2)
        # |ankle_y + s r| <= dy_max for r in [0, limit]: the farther end of the range binds
        out = min(out, dy_max - s * ankle[1])
    return max(0.0, float(out))


def check_stair(bip: BipModel, cfg: GaitConfig) -> None:
    """The stair's geometry, before any posture or solve: its edge at least ``margin_m``
    from the stance foot's tip and from the landing heel, its rise within the legs'
    reach (:func:`stair_rise_limit`); ConfigError naming the key and the limit."""
    st = cfg.stair
    if cfg.gait.slope_deg != 0.0:
        raise ConfigError("gait.slope_deg", cfg.gait.slope_deg,
                          "a stair is on level ground: its rise is measured along the vertical, "
                          "the slope's kernels along its normal")
    gap = cfg.gait.step_length_m - bip.foot.sole_length
    e, m = stair_edge(bip, cfg), st.margin_m
    if not m < e < gap - m:
        lo, hi = m / gap, 1.0 - m / gap
        why = (f"the edge at {e:.4f} m must lie more than stair.margin_m = {m:g} m from the stance foot's tip (0) "
               f"and from the landing heel (L - l = {gap:.4f} m)")
        if lo >= hi:
            raise ConfigError("stair.margin_m", m, f"{why}: no edge can, the margin must be below {gap / 2:.4f} m")
        raise ConfigError("stair.edge_fraction", st.edge_fraction, f"{why}: edge_fraction in ({lo:.4f}, {hi:.4f})")
    limit = stair_rise_limit(bip, cfg, 1.0 if st.rise_m >= 0 else -1.0)
    if abs(st.rise_m) >= limit:
        raise ConfigError(
            "stair.rise_m", st.rise_m,
            f"a step {'up' if st.rise_m >= 0 else 'down'} must be lower than {limit:.4f} m at this step length: "
            f"beyond it the ankles at the stair's heel-touch or toe-off lie farther apart than the legs reach together "
            f"({leg_reach(bip, STANCE_LEG + SWING_LEG):.3f} m)")


def _stair_posture(bip, cfg, which: str, dy: float) -> TransitionState:
    h = cfg.stair.rise_m
    if which == "heel_touch":
        return heel_touch_state(bip, cfg, rise=h, hip_dy=dy, name="stair_heel_touch")
    return toe_off_state(bip, cfg, rise=-h, hip_dy=dy, name="stair_toe_off")


class _NoShift(Exception):
    """No hip shift gives the stair's posture (:func:`_auto_shift`)."""


def _auto_shift(bip, cfg, which: str) -> float:
    """The hip shift nearest to half the swing foot's rise (the hip's height measured from
    the middle of the two ground levels: + rise / 2 at the heel-touch onto the stair,
    - rise / 2 at the toe-off on it), on a grid of STAIR_SHIFT_STEP_M, with a posture at it
    and STAIR_SHIFT_RESERVE_M to either side (reachable by both legs, held against gravity
    within the torque bound); :class:`_NoShift` if none within MAX_HIP_SHIFT_M of the
    level table's height."""
    from .config import MAX_HIP_SHIFT_M

    step, r = STAIR_SHIFT_STEP_M, int(round(STAIR_SHIFT_RESERVE_M / STAIR_SHIFT_STEP_M))
    kmax = int(MAX_HIP_SHIFT_M / step) - r
    target = int(round(0.5 * cfg.stair.rise_m * (1.0 if which == "heel_touch" else -1.0) / step))
    seen = {}

    def ok(k):
        if k not in seen:
            try:
                _stair_posture(bip, cfg, which, k * step)
                seen[k] = True
            except ConfigError:
                seen[k] = False
        return seen[k]

    for k in range(2 * kmax + 1):
        for j in ((target + k, target - k) if k else (target,)):
            if abs(j) <= kmax and ok(j) and ok(j - r) and ok(j + r):
                return j * step
    raise _NoShift(which)


#: the resolution (m) of the highest stair a refusal names (:func:`_highest_stair`)
STAIR_LIMIT_RESOLUTION_M = 1e-3


def _highest_stair(bip, cfg, which: str) -> float:
    """The highest |rise| (m) on a grid of STAIR_LIMIT_RESOLUTION_M, in the direction of
    ``stair.rise_m``, at which "auto" finds the ``which`` posture (bisection between level
    ground, where the tables' own postures stand, and the given rise, where it finds none;
    on the grid the answer does not depend on the given rise)."""
    import dataclasses

    res = STAIR_LIMIT_RESOLUTION_M
    sign = 1.0 if cfg.stair.rise_m >= 0 else -1.0
    lo, hi = 0, int(math.ceil(abs(cfg.stair.rise_m) / res))
    while hi - lo > 1:
        mid = (lo + hi) // 2
        trial = dataclasses.replace(cfg, stair=dataclasses.replace(cfg.stair, rise_m=sign * mid * res))
        try:
            _auto_shift(bip, trial, which)
            lo = mid
        except _NoShift:
            hi = mid
    return lo * res


def stair_hip_shifts(bip: BipModel, cfg: GaitConfig) -> tuple[float, float]:
    """(heel-touch, toe-off) shifts of the hip's height (m) at the stair's transitions:
    ``stair.heel_touch_hip_dy_m`` and ``stair.toe_off_hip_dy_m``, or for "auto" the
    shift nearest to half the rise that leaves a posture with STAIR_SHIFT_RESERVE_M to
    spare on both sides (:func:`_auto_shift`)."""
    from .config import MAX_HIP_SHIFT_M

    st = cfg.stair
    out = []
    for which, value in (("heel_touch", st.heel_touch_hip_dy_m), ("toe_off", st.toe_off_hip_dy_m)):
        try:
            out.append(_auto_shift(bip, cfg, which) if value == "auto" else float(value))
        except _NoShift:
            limit = _highest_stair(bip, cfg, which)
            raise ConfigError(
                "stair.rise_m", st.rise_m,
                f"a step {'up' if st.rise_m >= 0 else 'down'} can be at most {limit:.3f} m high at this gait (to "
                f"{1e3 * STAIR_LIMIT_RESOLUTION_M:g} mm): above it no hip height within {MAX_HIP_SHIFT_M} m of {which}.hip_y_m gives the "
                f"stair's {which} a posture both legs reach and the joints hold within limits.torque_Nm = "
                f"{cfg.limits.torque_Nm:g} N·m (lower the stair, or shorten the step)") from None
    return out[0], out[1]


def stair_states(bip: BipModel, cfg: GaitConfig) -> tuple[TransitionState, TransitionState]:
    """The stair's heel-touch (the front foot landing on it, ``rise_m`` above the stance
    foot) and its toe-off (the stance foot on it, the rear foot ``rise_m`` below),
    checked (:func:`check_stair`); a given shift that leaves no posture is reported
    against its key."""
    check_stair(bip, cfg)
    shifts = stair_hip_shifts(bip, cfg)
    out = []
    for which, dy in zip(("heel_touch", "toe_off"), shifts):
        try:
            out.append(_stair_posture(bip, cfg, which, dy))
        except ConfigError as exc:
            raise ConfigError(f"stair.{which}_hip_dy_m", dy, f"the stair's {which}: {exc}") from None
    return out[0], out[1]


def stair_zones(bip: BipModel, cfg: GaitConfig) -> tuple:
    """The stair's edge as a ledge (:class:`bip_opt.terrain.Zone`) in the frames of the
    single support onto it and of the one after it (L further on, rise_m higher)."""
    from ..terrain import Zone

    h, L, e = cfg.stair.rise_m, cfg.gait.step_length_m, stair_edge(bip, cfg)
    onto = Zone("ledge", e, e, 0.0, cfg.stair.margin_m, corners=True, label="stair edge",
                unit=1e-3 * cfg.stair.penalty_unit_mm, y0=0.0, y1=h)
    return onto, onto.shifted(-L, dy=-h)
