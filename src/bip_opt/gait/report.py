"""Diagnostics of a solved phase, its result file and its summary entry.

Every figure is measured on the mesh of the last converged stage; nothing is
assumed.  docs/ocp.md explains each check.
"""

from __future__ import annotations


import numpy as np
from scipy.integrate import solve_ivp

from ..constraints import contact_forces_from_lambda, energy
from ..io import write_phase
from ..model import BipModel
from .phase import PhaseResult, PhaseSpec
from .transitions import point_velocity, TransitionState


def _node_outputs(res: PhaseResult):
    outs = []
    ny1 = res.pieces[0][0].ny
    for j in range(res.t.size):
        sp, _ = res.pieces[res.piece_index[j]]
        outs.append(sp.node(res.y[j, :ny1], res.r_S, res.r_h, out=True)[1])
    return outs


def analyse(bip: BipModel, cfg: dict, res: PhaseResult) -> tuple[dict, dict]:
    """(summary entry, phase arrays) of a phase result."""
    spec = res.spec
    kind = spec.kind
    n = res.pieces[0][0].n
    nx = 2 * n
    t = res.t
    X = res.y[:, :nx]
    W = res.y[:, nx:]
    outs = _node_outputs(res)
    U = np.array([o.u[:6] for o in outs])
    lam = np.zeros((t.size, 3))
    for j, o in enumerate(outs):
        lam[j, : o.u.size - 6] = o.u[6:]
    D_tau = cfg["weights"]["D_tau"]
    D_lam = cfg["weights"]["D_lambda"]
    dens = D_tau * (U * U).sum(1) + D_lam * (lam * lam).sum(1)
    J = 0.5 * float(np.trapezoid(dens, t))
    pen = np.array([o.penalty for o in outs])
    J_aug = J + float(np.trapezoid(pen, t))
    theta = np.array([bip.theta7(kind, x[:n]) for x in X])
    qdot = np.zeros((t.size, n))
    for j in range(t.size):
        sp, _ = res.pieces[res.piece_index[j]]
        qdot[j] = sp.dyn.calc(sp.ddata, X[j], np.concatenate([U[j], lam[j, : sp.nu - 6]]))[:n]
    theta_dot = np.array([bip.theta7(kind, v) if kind == "dsp" else np.concatenate([[0.0], v]) for v in qdot])
    rel_rates = np.array([bip.dsp.phidot_from_thetadot(v)[1:] for v in theta_dot])
    E = energy(t, rel_rates, U)
    ell = bip.foot.sole_length
    rear = np.zeros((t.size, 3))
    front = np.zeros((t.size, 3))
    for j, o in enumerate(outs):
        if kind == "ssp":
            rear[j] = o.reactions
        else:
            rear[j] = (o.reactions[0], 0.0, o.reactions[1])
            front[j] = contact_forces_from_lambda(lam[j], ell)
    # contact checks
    f = cfg["gait"]["friction_coefficient"]
    if kind == "ssp":
        min_N = {"N_A1": float(rear[:, 1].min()), "N_B1": float(rear[:, 2].min())}
        ratio = {"stance": float((np.abs(rear[:, 0]) / (rear[:, 1] + rear[:, 2])).max())}
    else:
        in_flat = res.piece_index == 1
        min_N = {"N_B1": float(rear[:, 2].min()), "N_A6": float(front[:, 1].min()),
                 "N_B6": float(front[in_flat, 2].min()) if in_flat.any() else None}
        ratio = {"rear": float((np.abs(rear[:, 0]) / rear[:, 2]).max()),
                 "front": float((np.abs(front[:, 0]) / (front[:, 1] + front[:, 2])).max())}
    slack = max(o.slack for o in outs)
    # state constraints
    jv, cv, closure = 0.0, 0.0, 0.0
    for j in range(t.size):
        sp, _ = res.pieces[res.piece_index[j]]
        q = X[j, :n]
        jv = max(jv, float(sp.pen.joint_violation(q).max()))
        if sp.pen.points:
            cv = max(cv, float(sp.pen.clearance_violation(sp.pdata, q)[0].max()))
        if sp.closure is not None:
            C = sp.closure.calc(sp.closure.create_data(), q)
            closure = max(closure, float(np.abs(C[:2]).max()))
            if sp.closure.nh == 3:
                closure = max(closure, float(abs(C[2]) * ell))
    ny1 = res.pieces[0][0].ny
    kkt = max(res.pieces[res.piece_index[j]][0].kkt_residual(X[j], res.y[j, nx:ny1]) for j in range(t.size))
    # impact at heel-touch: velocity of the front foot's heel and tip at the end of SSP
    impact = None
    end_state = TransitionState("end", theta[-1], theta_dot[-1])
    if kind == "ssp":
        impact = float(max(np.linalg.norm(point_velocity(bip, end_state, p)) for p in ("A6", "B6")))
    drift = _forward_drift(res, U, lam)
    q_start = bip.dsp.phi_from_theta(theta[0])
    q_end = bip.dsp.phi_from_theta(theta[-1])
    entry = {
        "name": spec.name,
        "kind": kind.upper(),
        "t0": float(t[0]),
        "t1": float(t[-1]),
        "converged": bool(res.success),
        "paper_level_converged": bool(res.paper_level_converged),
        "message": res.message,
        "newton_iterations": int(sum(s.niter for s in res.stages)),
        "mesh_nodes": int(t.size),
        "max_bvp_residual": float(res.stages[-1].max_residual) if res.stages else None,
        "stages": [s.__dict__ for s in res.stages],
        "cost": J,
        "augmented_cost": J_aug,
        "warm_start_cost": float(res.warm_cost),
        "energy_J": E,
        "max_closure_residual_m": closure if kind == "dsp" else None,
        "min_normal_force_N": min_N,
        "max_tangential_ratio": ratio,
        "friction_coefficient": f,
        "max_elastic_slack_N": float(slack),
        "max_abs_torque_Nm": np.abs(U).max(0).tolist(),
        "max_joint_limit_violation_rad": max(jv, 0.0),
        "max_clearance_violation_m": max(cv, 0.0) if kind == "ssp" else None,
        "max_impact_velocity_m_s": impact,
        "max_hamiltonian_kkt_residual": float(kkt),
        "forward_sim_drift": drift,
        "x_start": np.concatenate([theta[0], theta_dot[0]]).tolist(),
        "x_end": np.concatenate([theta[-1], theta_dot[-1]]).tolist(),
        "q_start": q_start.tolist(),
        "v_start": bip.dsp.phidot_from_thetadot(theta_dot[0]).tolist(),
        "q_end": q_end.tolist(),
        "v_end": bip.dsp.phidot_from_thetadot(theta_dot[-1]).tolist(),
        "weights": {
            "D_tau": D_tau, "D_lambda": D_lam,
            "D_S": {"joint_unit_deg": cfg["weights"]["joint_unit_deg"],
                    "clearance_unit_mm": cfg["weights"]["clearance_unit_mm"]},
            "D_h": {"closure_unit_mm": cfg["weights"]["closure_unit_mm"]},
            "r_S": res.r_S, "r_h": res.r_h,
        },
        "solve_seconds": float(res.seconds),
        "warm_start_seconds": float(res.warm_seconds),
    }
    arrays = dict(
        t=t, theta=theta, theta_dot=theta_dot, q=X[:, :n], qdot=qdot, p=X[:, n:], w=W,
        tau=U, tau_paper=bip.paper_torques(U), joint_rates=rel_rates, lam=lam,
        contact_rear=rear, contact_front=front,
    )
    return entry, arrays


def _forward_drift(res: PhaseResult, U, lam) -> dict:
    """Integrate xdot = F(x, u(t)) with u linear between mesh nodes (RK45, rtol 1e-9)
    from the BVP's initial state; max deviation of the angles from the BVP solution."""
    out = {"integrator": "RK45 rtol=1e-9 atol=1e-9, u piecewise linear between mesh nodes"}
    n = res.pieces[0][0].n
    worst = 0.0
    for k, (sp, _) in enumerate(res.pieces):
        sel = res.piece_index == k
        t = res.t[sel]
        u = np.concatenate([U[sel], lam[sel][:, : sp.nu - 6]], axis=1)
        x0 = res.y[sel][0, : 2 * n]
        dd = sp.dyn.create_data()

        def rhs(tt, x):
            uu = np.array([np.interp(tt, t, u[:, i]) for i in range(u.shape[1])])
            return sp.dyn.calc(dd, x, uu).copy()

        sol = solve_ivp(rhs, (t[0], t[-1]), x0, t_eval=t, rtol=1e-9, atol=1e-9)
        if not sol.success:
            out["failed"] = sol.message
            return out
        worst = max(worst, float(np.abs(sol.y[:n].T - res.y[sel][:, :n]).max()))
    out["max_angle_deviation_rad"] = worst
    return out


def write_phase_file(path, spec: PhaseSpec, arrays: dict, run_id: str | None = None) -> None:
    """The phase file of ``spec`` with the arrays of :func:`analyse`, tagged with ``run_id``."""
    switch = spec.t0 + spec.heel_rocker if spec.kind == "dsp" else np.nan
    write_phase(path, name=spec.name, kind=spec.kind, origin_x=spec.origin_x, switch_time=switch,
                run_id=run_id, **arrays)
