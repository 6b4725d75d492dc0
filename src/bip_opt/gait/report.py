"""Diagnostics of a solved phase, its result file and its summary entry.

Every figure is measured on the mesh of the last converged stage; nothing is
assumed.  docs/ocp.md explains each check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..bvp import HermiteSimpson
from ..constraints import contact_forces_from_lambda, energy
from ..control import QPResult, kkt_residual
from ..io import write_phase
from ..model import BipModel
from ..terrain import ground_height
from .phase import PhaseResult, PhaseSpec, break_gradient
from .transitions import point_velocity, TransitionState

if TYPE_CHECKING:  # annotations only: no import at run time
    from .config import GaitConfig


def node_outputs(res: PhaseResult):
    """Per node of the result: NodeEval fields (u, reactions, penalty, multipliers) and
    the scaled KKT residual of its pointwise QP, one piece at a time (a switch node is
    evaluated one-sidedly, as the collocation scheme sees it)."""
    out = {"u": np.zeros((res.t.size, 9)), "reactions": np.zeros((res.t.size, 3)),
           "penalty": np.zeros(res.t.size), "slack": np.zeros(res.t.size), "kkt": np.zeros(res.t.size),
           "hamiltonian": np.zeros(res.t.size), "multipliers": []}
    for k, piece in enumerate(res.pieces):
        sel = np.flatnonzero(res.piece_index == k)
        tt = res.t[sel] - res.spec.t0
        if k + 1 < len(res.pieces):
            tt[-1] = np.nextafter(tt[-1], -np.inf)
        ev = piece.evaluate(tt, res.y[sel], res.params)
        out["u"][sel, : piece.nu] = ev.u
        out["reactions"][sel, : piece.nr] = ev.reactions
        out["penalty"][sel] = ev.penalty
        out["hamiltonian"][sel] = ev.hamiltonian
        out["slack"][sel] = ev.slack.max(axis=1, initial=0.0)
        g, G, lo, hi = piece.qp_problem(res.y[sel], res.params)
        z = np.concatenate([ev.u, ev.slack], axis=1)
        for j in range(sel.size):
            sol = QPResult(z[j], ev.z_rows[j], ev.z_box[j], 0, None)
            out["kkt"][sel[j]] = kkt_residual(piece.Dz, g[j], G[j], lo[j], hi[j], piece.z_lo, piece.z_hi, sol)
        out["multipliers"].append(qp_multipliers(piece, res.t[sel], ev.z_rows, ev.z_box))
    return out


def qp_multipliers(piece, t, z_rows, z_box) -> dict:
    """The pointwise QP's multiplier of each side of one piece's control set over its nodes:
    name -> {"max_abs", "integral", "time_s", "t_max_s"} for the sides whose multiplier is
    not zero at some node.

    A multiplier is the rate at which the maximized Hamiltonian would grow if its side were
    relaxed by one unit (J/s per N for a contact row, per N m for a torque bound; ProxSuite's
    sign, control.py: > 0 on an upper side, < 0 on a lower one); ``integral`` is the
    trapezoidal integral of its absolute value over the piece (J per unit), ``time_s`` the
    time over which it is not zero, ``t_max_s`` the time of the largest (s)."""
    out = {}
    sides = [(name, z_rows[:, i]) for i, name in enumerate(piece.row_names)]
    sides += [(name, z_box[:, i]) for i, name in enumerate(piece.box_names)]
    for name, z in sides:
        a = np.abs(z)
        if not np.any(a > 0):
            continue
        on = a > 0
        seg = np.diff(t)
        out[name] = {"max_abs": float(a.max()), "integral": float(np.trapezoid(a, t)),
                     "time_s": float(np.sum(seg * 0.5 * (on[:-1] + on[1:]))), "t_max_s": float(t[a.argmax()])}
    return out


def midpoint_outputs(bip, res: PhaseResult) -> dict:
    """Hermite–Simpson's controls and contact forces at the interval midpoints.

    Row j describes the midpoint of the interval [t_j, t_j+1] (the state there is the
    scheme's, (y_j + y_j+1)/2 - h/8 (f_j+1 - f_j)); rows of zero-length intervals (the
    copies of a switch node) and the last row are NaN.  Between a node and its
    neighbours the scheme's control is the quadratic through (u_j, u_mid, u_j+1).

    Returns
    -------
    dict
        ``tau_mid`` (m, 6) N m, ``contact_rear_mid`` and ``contact_front_mid`` (m, 3) N,
        laid out as ``contact_rear`` and ``contact_front``.
    """
    m = res.t.size
    tau = np.full((m, 6), np.nan)
    rear = np.full((m, 3), np.nan)
    front = np.full((m, 3), np.nan)
    kind = res.spec.kind
    ell = bip.foot.sole_length
    for k, piece in enumerate(res.pieces):
        sel = np.flatnonzero(res.piece_index == k)
        if sel.size < 2:
            continue
        tt = res.t[sel] - res.spec.t0
        te = tt.copy()
        if k + 1 < len(res.pieces):
            te[-1] = np.nextafter(te[-1], -np.inf)  # one-sided at the switch, as the scheme sees it
        y = res.y[sel]
        F = piece.evaluate(te, y, res.params).ydot
        h = np.diff(tt)
        ok = h > 0
        ym = HermiteSimpson.midpoint_state(y[:-1], y[1:], F[:-1], F[1:], h[:, None])
        ev = piece.evaluate((tt[:-1] + 0.5 * h)[ok], ym[ok], res.params)
        rows = sel[:-1][ok]
        tau[rows] = ev.u[:, :6]
        if kind == "ssp":
            rear[rows] = ev.reactions[:, :3]
            front[rows] = 0.0
        else:
            rear[rows] = np.stack([ev.reactions[:, 0], np.zeros(rows.size), ev.reactions[:, 1]], axis=1)
            lam = np.zeros((rows.size, 3))
            lam[:, : piece.nh] = ev.u[:, 6:6 + piece.nh]
            front[rows] = contact_forces_from_lambda(lam, ell)
    return {"tau_mid": tau, "contact_rear_mid": rear, "contact_front_mid": front}


def _pinocchio_reactions(bip, res: PhaseResult, U, lam):
    """Rear/stance reactions recomputed with Pinocchio (ABA, RNEA, centre of mass): an
    independent check of the closed forms the solver uses."""
    from ..constraints import Closure, ReactionMap
    from ..dynamics import HamiltonianDynamics

    kind = res.spec.kind
    n = res.pieces[0].n
    out = np.zeros((res.t.size, 3))
    for k, piece in enumerate(res.pieces):
        closure = Closure(bip, piece.spec.heel_x, piece.nh, piece.spec.heel_y) if kind == "dsp" else None
        dyn = HamiltonianDynamics(bip, kind, closure)
        rm = ReactionMap(dyn)
        dd, rd = dyn.create_data(), rm.create_data()
        for j in np.flatnonzero(res.piece_index == k):
            r0, R = rm.calc(rd, dd, res.y[j, : 2 * n])
            u = np.concatenate([U[j], lam[j, : piece.nh]])
            out[j, : rm.nr] = r0 + R @ u
    return out


@dataclass
class PhaseOutcome:
    """What a solved phase gives its caller: the report and the solver's extras.

    Attributes
    ----------
    entry : dict
        The phase's summary.json entry (plain JSON values).
    arrays : dict
        The phase file's arrays (:mod:`bip_opt.io`), nothing else.
    plan : PlanState or None
        ``solve_phase(keep_plan=True)``'s plan, for a later solve to resume from
        (the transition optimization); never written.
    end_state_hessian : ndarray or None
        d^2 J* / d(x0, x1)^2 (``solve_phase(end_state_hessian=True)``); never written.
    """

    entry: dict
    arrays: dict
    plan: object = None
    end_state_hessian: np.ndarray | None = None

    @property
    def converged(self) -> bool:
        return bool(self.entry["converged"])

    @property
    def message(self) -> str:
        return str(self.entry["message"])

    @property
    def augmented_cost(self) -> float:
        """J of the phase with its penalties (what the transition optimization sums)."""
        return float(self.entry["augmented_cost"])


def analyse(bip: BipModel, cfg: GaitConfig, res: PhaseResult) -> PhaseOutcome:
    """The :class:`PhaseOutcome` of a phase result: its summary entry and phase arrays,
    with the solver's plan and end-state Hessian beside them.

    The controls and multipliers come from the solver's pointwise QPs; every checked
    quantity (reactions, closure, joint ranges, clearance, rates, heel-touch speed,
    forward simulation) is recomputed here with Pinocchio's algorithms.
    """
    spec = res.spec
    kind = spec.kind
    n = res.pieces[0].n
    nx = 2 * n
    t = res.t
    X = res.y[:, :nx]
    W = res.y[:, nx:]
    outs = node_outputs(res)
    U = outs["u"][:, :6]
    lam = outs["u"][:, 6:9]
    D_tau = cfg.weights.D_tau
    D_lam = cfg.weights.D_lambda
    dens = D_tau * (U * U).sum(1) + D_lam * (lam * lam).sum(1)
    J = _integral(res, dens) / 2
    J_state = J + _integral(res, _state_penalty(res, outs))
    J_aug = J + _integral(res, outs["penalty"])
    theta = np.array([bip.theta7(kind, x[:n]) for x in X])
    dyn = {k: _dyn(bip, kind, piece) for k, piece in enumerate(res.pieces)}
    qdot = np.zeros((t.size, n))
    for j in range(t.size):
        d, data = dyn[res.piece_index[j]]
        nh = res.pieces[res.piece_index[j]].nh
        qdot[j] = d.calc(data, X[j], np.concatenate([U[j], lam[j, :nh]]))[:n]
    theta_dot = np.array([bip.theta7(kind, v) if kind == "dsp" else np.concatenate([[0.0], v]) for v in qdot])
    rel_rates = np.array([bip.dsp.phidot_from_thetadot(v)[1:] for v in theta_dot])
    E = energy(t, rel_rates, U)
    ell = bip.foot.sole_length
    rear_pin = _pinocchio_reactions(bip, res, U, lam)
    rear = np.zeros((t.size, 3))
    front = np.zeros((t.size, 3))
    if kind == "ssp":
        rear[:] = rear_pin
    else:
        rear[:, 0], rear[:, 2] = rear_pin[:, 0], rear_pin[:, 1]
        front[:] = contact_forces_from_lambda(lam, ell)
    nr = res.pieces[0].nr
    reaction_check = float(np.abs(outs["reactions"][:, :nr] - rear_pin[:, :nr]).max())
    # contact checks
    f = cfg.gait.friction_coefficient
    if kind == "ssp":
        min_N = {"N_A1": float(rear[:, 1].min()), "N_B1": float(rear[:, 2].min())}
        ratio = {"stance": float((np.abs(rear[:, 0]) / (rear[:, 1] + rear[:, 2])).max())}
    else:
        in_flat = res.piece_index == 1
        min_N = {"N_B1": float(rear[:, 2].min()), "N_A6": float(front[:, 1].min()),
                 "N_B6": float(front[in_flat, 2].min()) if in_flat.any() else None}
        ratio = {"rear": float((np.abs(rear[:, 0]) / rear[:, 2]).max()),
                 "front": float((np.abs(front[:, 0]) / (front[:, 1] + front[:, 2])).max())}
    slack = float(outs["slack"].max())
    # state constraints
    jv = _joint_violation(bip, cfg, theta)
    cv = _clearance_violation(bip, cfg, res, theta) if kind == "ssp" else None
    obstacles = obstacle_clearance(bip, res, t, theta, theta_dot) if kind == "ssp" else []
    hit = [o for o in obstacles if not o["clear"]]
    message = res.message
    if hit:  # the penalized problem may be solved with the foot through an obstacle: not a gait
        message += "; " + "; ".join(f"the swing foot's sole cuts {o['zone']['label'] or 'an obstacle'} by "
                                    f"{-1e3 * o['min_clearance_m']:.2f} mm at t = {o['t_s']:.3f} s" for o in hit)
    closure = closure_rate = 0.0  # m and m/s (the foot angle as the tip's displacement)
    if kind == "dsp":
        from ..constraints import Closure

        for k, piece in enumerate(res.pieces):
            cl = Closure(bip, piece.spec.heel_x, piece.nh, piece.spec.heel_y)
            cd = cl.create_data()
            for j in np.flatnonzero(res.piece_index == k):
                C = cl.calc(cd, X[j, :n])
                Cdot = cd.Phi @ qdot[j]
                closure = max(closure, float(np.abs(C[:2]).max()))
                closure_rate = max(closure_rate, float(np.abs(Cdot[:2]).max()))
                if piece.nh == 3:
                    closure = max(closure, float(abs(C[2]) * ell))
                    closure_rate = max(closure_rate, float(abs(Cdot[2]) * ell))
    kkt = float(outs["kkt"].max())
    # impact at heel-touch: velocity of the front foot's heel and tip at the end of SSP
    impact = None
    end_state = TransitionState("end", theta[-1], theta_dot[-1])
    if kind == "ssp":
        impact = float(max(np.linalg.norm(point_velocity(bip, end_state, p)) for p in ("A6", "B6")))
    acc = res.accuracy or {}
    drift = acc.get("forward_drift", {"note": "no replay: the phase did not reach the error control"})
    q_start = bip.dsp.phi_from_theta(theta[0])
    q_end = bip.dsp.phi_from_theta(theta[-1])
    entry = {
        "name": spec.name,
        "kind": kind.upper(),
        "t0": float(t[0]),
        "t1": float(t[-1]),
        "converged": bool(res.success) and not hit,
        "paper_level_converged": bool(res.paper_level_converged),
        "message": message,
        "newton_iterations": int(sum(s.niter for s in res.stages)),
        "mesh_nodes": int(sum(acc.get("nodes_per_piece", [np.unique(t).size]))),
        "mesh_nodes_per_piece": acc.get("nodes_per_piece"),
        "scheme": acc.get("scheme"),
        "closure_treatment": res.closure,
        "closure_fallback": res.closure_fallback,
        "defect_tol": acc.get("defect_tol_used"),
        "solver_tol": acc.get("tol"),
        "max_defect_states": acc.get("max_defect_states"),
        "max_defect_costates": acc.get("max_defect_costates"),
        "drift_tol_rad": acc.get("drift_tol_rad"),
        "max_closure_between_nodes_m": acc.get("max_closure_between_nodes_m"),
        # of the last stage that met its tolerance (a failed tightening of the error control
        # may follow it: check_accuracy)
        "max_bvp_residual": (float(next((s for s in reversed(res.stages) if s.success), res.stages[-1]).max_residual)
                             if res.stages else None),
        "stages": [s.__dict__ for s in res.stages],
        "cost": J,
        "augmented_cost": J_aug,
        "cost_with_state_penalties": J_state,
        "warm_start_cost": float(res.warm_cost),
        "warm_start_objective": float(res.warm_objective),
        "energy_J": E,
        "max_closure_residual_m": closure if kind == "dsp" else None,
        "max_closure_rate_m_s": closure_rate if kind == "dsp" else None,
        "min_normal_force_N": min_N,
        "max_tangential_ratio": ratio,
        "friction_coefficient": f,
        "max_elastic_slack_N": slack,
        "max_reaction_crosscheck_N": reaction_check,
        "max_abs_torque_Nm": np.abs(U).max(0).tolist(),
        "max_joint_limit_violation_rad": max(jv, 0.0),
        "max_clearance_violation_m": max(cv, 0.0) if kind == "ssp" else None,
        "obstacles": obstacles,
        # the clearance curve (27) of a single support, in its frame (the plots draw it)
        "clearance_curve": next(({"a_m": z.a, "b_m": z.b, "height_m": z.height,
                                  **({"levels_m": [z.y0, z.y1]} if (z.y0, z.y1) != (0.0, 0.0) else {})}
                                 for z in res.pieces[0].curves if not z.corners), None) if kind == "ssp" else None,
        "max_impact_velocity_m_s": impact,
        "max_hamiltonian_kkt_residual": kkt,
        # per piece: each side of the control set whose pointwise multiplier is not zero somewhere
        "qp_multipliers": outs["multipliers"],
        # dJ*/db of the pieces' end times (the last: the duration), from the Hamiltonian
        # (phase.break_gradient), and the range of H on each piece (constant on an extremal
        # of this autonomous problem, to the discretization's accuracy)
        "dJ_dbreaks_J_s": break_gradient(t, outs["hamiltonian"]).tolist(),
        "hamiltonian_range_per_piece_J_s": [[float(outs["hamiltonian"][res.piece_index == k].min()),
                                             float(outs["hamiltonian"][res.piece_index == k].max())]
                                            for k in range(len(res.pieces))],
        "forward_sim_drift": drift,
        "x_start": np.concatenate([theta[0], theta_dot[0]]).tolist(),
        "x_end": np.concatenate([theta[-1], theta_dot[-1]]).tolist(),
        "q_start": q_start.tolist(),
        "v_start": bip.dsp.phidot_from_thetadot(theta_dot[0]).tolist(),
        "q_end": q_end.tolist(),
        "v_end": bip.dsp.phidot_from_thetadot(theta_dot[-1]).tolist(),
        "weights": {
            "D_tau": D_tau, "D_lambda": D_lam,
            "D_S": {"joint_unit_deg": cfg.weights.joint_unit_deg,
                    "clearance_unit_mm": cfg.weights.clearance_unit_mm},
            "D_h": {"closure_unit_mm": cfg.weights.closure_unit_mm},
            "r_S": res.r_S, "r_h": res.r_h,
        },
        "solve_seconds": float(res.seconds),
        "warm_start_seconds": float(res.warm_seconds),
        "warm_start_converged": res.warm_converged,
        "warm_start_evaluations": int(res.warm_evaluations),
        "direct_nlp": res.direct_nlp,
        "solution": res.solution,
        "infeasible": res.infeasible is not None,
        # the direct stage and the homotopy were an earlier solve's (solve_phase's resume;
        # solve_seconds include theirs)
        "plan_resumed": bool(res.resumed),
    }
    arrays = dict(
        t=t, theta=theta, theta_dot=theta_dot, q=X[:, :n], qdot=qdot, p=X[:, n:], w=W,
        tau=U, tau_paper=bip.paper_torques(U), joint_rates=rel_rates, lam=lam,
        contact_rear=rear, contact_front=front, hamiltonian=outs["hamiltonian"],
    )
    if cfg.solver.scheme == "hermite-simpson":
        arrays.update(midpoint_outputs(bip, res))
    return PhaseOutcome(entry, arrays, res.plan, res.end_state_hessian)


def _integral(res: PhaseResult, values) -> float:
    """Trapezoidal integral over each piece's nodes (one-sided values at a switch)."""
    return float(sum(np.trapezoid(values[res.piece_index == k], res.t[res.piece_index == k])
                     for k in range(len(res.pieces))))


def _state_penalty(res: PhaseResult, outs) -> np.ndarray:
    """r_S psi_S at the nodes (the closure term left out)."""
    from dataclasses import replace

    vals = np.zeros(res.t.size)
    params = replace(res.params, r_h=0.0)
    for k, piece in enumerate(res.pieces):
        sel = np.flatnonzero(res.piece_index == k)
        kin = piece.kinematics(res.y[sel, : piece.n])
        for factor, v, _ in piece.penalty_terms(kin, params.r_S, 0.0):
            vals[sel] += 0.5 * factor * (v * v).sum(axis=1)
    del outs
    return vals


def _dyn(bip, kind, piece):
    from ..constraints import Closure
    from ..dynamics import HamiltonianDynamics

    d = HamiltonianDynamics(bip, kind, Closure(bip, piece.spec.heel_x, piece.nh, piece.spec.heel_y) if kind == "dsp" else None)
    return d, d.create_data()


def _joint_violation(bip, cfg, theta) -> float:
    """Largest excess over the joint ranges (25) (rad), from Pinocchio's joint angles."""
    lim = cfg.limits
    phi = np.array([bip.relative_angles(th) for th in theta])  # ankle, knee, hip, hip, knee, ankle
    knee_r, knee_f, ankle_f = phi[:, 1], phi[:, 4], phi[:, 5]
    over = [
        -knee_r, knee_r - math.radians(lim.rear_knee_max_deg),
        math.radians(lim.front_knee_min_deg) - knee_f, knee_f,
        -bip.foot.gamma - ankle_f, ankle_f,
    ]
    return float(np.max(over))


def _clearance_violation(bip, cfg, res: PhaseResult, theta) -> float:
    """Largest depth (m) of a swing-foot point under the clearance curve, from Pinocchio frames
    (the obstacles' zones are :func:`obstacle_clearance`'s: their margins are meant to be entered)."""
    piece = res.pieces[0]
    worst = -np.inf
    names = piece.points or ()
    curves = [z for z in piece.curves if not z.corners]
    for th in theta:
        pos = bip.frame_positions(th, names)
        for name in names:
            X, Y = pos[name]
            worst = max(worst, ground_height(piece.curves, X) - Y)  # the ground (a stair's level)
            for zone in curves:
                worst = max(worst, float(zone.profile(X)[0]) - Y)
    return float(worst) if np.isfinite(worst) else 0.0


#: samples per mesh interval at which the obstacles' clearance is checked between the nodes
OBSTACLE_SAMPLES_PER_INTERVAL = 8


def obstacle_clearance(bip, res: PhaseResult, t, theta, theta_dot) -> list:
    """The clearance of each obstacle zone of a single support (``Zone.corners``): the
    least height (m) of the swing foot's straight sole (A6 to B6, Pinocchio frames) above
    the obstacle, at the nodes and between them on the scheme's interpolant of the
    angles (cubic Hermite through theta and theta_dot, :mod:`bip_opt.gait.interpolant`;
    OBSTACLE_SAMPLES_PER_INTERVAL per interval), with the time of the least.  ``clear``:
    it is >= 0 everywhere (the margin is the zone's; the obstacle itself must not be cut)."""
    zones = [z for z in res.pieces[0].curves if z.corners]
    if not zones:
        return []
    from scipy.interpolate import CubicHermiteSpline

    keep = np.r_[True, np.diff(t) > 0]  # one piece in a single support; a repeated node once
    t, theta, theta_dot = t[keep], theta[keep], theta_dot[keep]
    s = np.linspace(0.0, 1.0, OBSTACLE_SAMPLES_PER_INTERVAL + 1)[1:-1]
    t_between = (t[:-1, None] + s[None, :] * np.diff(t)[:, None]).ravel()
    theta_between = CubicHermiteSpline(t, theta, theta_dot)(t_between)
    sole = {}
    for where, th in (("nodes", theta), ("between", theta_between)):
        pos = [bip.frame_positions(row, ("A6", "B6")) for row in th]
        sole[where] = (np.array([p["A6"] for p in pos]), np.array([p["B6"] for p in pos]))
    out = []
    for zone in zones:
        at_nodes = zone.sole_clearance(*sole["nodes"])
        between = zone.sole_clearance(*sole["between"])
        least = min(float(at_nodes.min()), float(between.min()))
        t_least = float(t[at_nodes.argmin()] if at_nodes.min() <= between.min() else t_between[between.argmin()])
        out.append({"zone": zone.to_dict(), "min_clearance_at_nodes_m": float(at_nodes.min()),
                    "min_clearance_between_nodes_m": float(between.min()), "min_clearance_m": least,
                    "t_s": t_least, "samples_per_interval": OBSTACLE_SAMPLES_PER_INTERVAL, "clear": least >= 0.0})
    return out


def write_phase_file(path, spec: PhaseSpec, arrays: dict, run_id: str | None = None) -> None:
    """The phase file of ``spec`` with the arrays of :func:`analyse`, tagged with ``run_id``."""
    switch = spec.t0 + spec.heel_rocker if spec.kind == "dsp" else np.nan
    write_phase(path, name=spec.name, kind=spec.kind, origin_x=spec.origin_x, switch_time=switch,
                run_id=run_id, origin_y=spec.origin_y, **arrays)
