"""A fake but plausible results directory, for testing the plotting and viewing code.

THIS IS TEST DATA ONLY: the motion is a smooth interpolation between the transition
states of the default cyclic step, and the torques and contact forces are sinusoids of
plausible magnitude.  None of it solves the equations of motion or any optimal-control
problem; do not use it to judge the physics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bip_opt.gait.config import load_config
from bip_opt.gait.transitions import heel_touch_state, swap_legs, toe_off_state
from bip_opt.io import new_run_id, write_manifest, write_phase, write_summary
from bip_opt.model import BipModel

T_SSP = 0.5  # s, single support of the default gait (T = L / V = 0.667 s, k = 0.25)
T_DSP = 0.1667  # s
HEEL_ROCKER = 0.05  # s


def _smooth(u):
    """Quintic smoothstep on [0, 1]: zero slope and curvature at both ends."""
    return u**3 * (10 - 15 * u + 6 * u**2)


def _phase_arrays(bip, kind, t, theta, rng_phase):
    """All PHASE_ARRAYS of one phase from its (N,) times and (N, 7) angles."""
    N = t.shape[0]
    theta_dot = np.gradient(theta, t, axis=0)
    rel = np.array([bip.relative_angles(th) for th in theta])
    joint_rates = np.gradient(rel, t, axis=0)
    idx = slice(0, 7) if kind == "dsp" else slice(1, 7)
    q, qdot = theta[:, idx], theta_dot[:, idx]
    nq = q.shape[1]
    u = (t - t[0]) / (t[-1] - t[0])
    # torques: a few tens of N m, as in the paper's Figure 7
    amp = np.array([60.0, 80.0, 40.0, 30.0, 20.0, 10.0])
    tau = amp * np.sin(2 * np.pi * (u[:, None] + rng_phase + np.arange(6) / 6.0))
    weight = bip.total_mass * bip.gravity  # N
    shift = 0.1 * weight * np.sin(np.pi * u)
    if kind == "ssp":
        # stance foot flat: weight moves from heel A to tip B
        rear = np.column_stack([0.1 * weight * np.sin(2 * np.pi * u),
                                weight * (1 - u) * 0.8 + 0.1 * weight + shift * 0.5,
                                weight * u * 0.8 + 0.1 * weight + shift * 0.5])
        front = np.zeros((N, 3))
        lam = np.zeros((N, 3))
    else:
        # rear foot on its tip only (N_A = 0), load transferred to the front foot
        rear = np.column_stack([0.1 * weight * np.sin(np.pi * u),
                                np.zeros(N), weight * (1 - u) + 5.0])
        front = np.column_stack([-0.1 * weight * np.sin(np.pi * u),
                                 weight * u * 0.6 + 5.0, weight * u * 0.4])
        lam = front.copy()
    return dict(
        t=t, theta=theta, theta_dot=theta_dot, q=q, qdot=qdot, p=qdot * 2.0,
        w=np.zeros((N, 2 * nq)), tau=tau, tau_paper=bip.paper_torques(tau),
        joint_rates=joint_rates, lam=lam, contact_rear=rear, contact_front=front,
    )


def make_fake_results(directory, n: int = 40, not_converged=(), solution=None) -> Path:
    """Write a fake cyclic-step results directory (see the module docstring: test data).

    Parameters
    ----------
    directory : path-like
        Created if needed; receives ``summary.json``, ``cyclic_ssp.npz``,
        ``cyclic_dsp.npz`` and the file list ``.bip-opt-files.json`` (so that a run may
        replace it, as one it wrote).
    n : int
        Samples per phase.
    not_converged : sequence of str
        Phases that summary.json reports as not converged.
    solution : dict, optional
        Phase name -> its summary entry's ``solution`` ("direct NLP", ...); "indirect" otherwise.

    Returns
    -------
    pathlib.Path
        ``directory``.
    """
    d = Path(directory)
    bip = BipModel()
    cfg = load_config()
    xi = toe_off_state(bip, cfg)
    xt = heel_touch_state(bip, cfg)
    xf = swap_legs(bip, xi)

    # SSP: toe-off -> heel-touch, with a knee bump so the swing foot clears the ground
    t_ssp = np.linspace(0.0, T_SSP, n)
    s = _smooth((t_ssp - t_ssp[0]) / T_SSP)[:, None]
    th_ssp = xi.theta + s * (xt.theta - xi.theta)
    bump = np.sin(np.pi * s[:, 0])
    th_ssp[:, 3] += 0.25 * bump  # thigh forward
    th_ssp[:, 4] -= 0.35 * bump  # shank back: knee flexion lifts the foot
    th_ssp[:, 5] -= 0.35 * bump  # foot follows the shank

    # DSP: heel-touch -> legs-swapped toe-off, same frame (B1 at the origin)
    t0 = T_SSP
    t_dsp = np.linspace(t0, t0 + T_DSP, n)
    s = _smooth((t_dsp - t0) / T_DSP)[:, None]
    th_dsp = xt.theta + s * (xf.theta - xt.theta)

    a_dsp = _phase_arrays(bip, "dsp", t_dsp, th_dsp, 0.3)
    a_ssp = _phase_arrays(bip, "ssp", t_ssp, th_ssp, 0.0)
    run_id = new_run_id()
    write_phase(d / "cyclic_ssp.npz", name="cyclic_ssp", kind="ssp", origin_x=0.0, run_id=run_id, **a_ssp)
    write_phase(d / "cyclic_dsp.npz", name="cyclic_dsp", kind="dsp", origin_x=0.0,
                switch_time=t0 + HEEL_ROCKER, run_id=run_id, **a_dsp)
    summary = {
        "run_id": run_id,
        "success": not not_converged,
        "sequence": ["cyclic_ssp", "cyclic_dsp"],
        "phases": [
            {"name": "cyclic_ssp", "kind": "ssp", "t0": 0.0, "t1": T_SSP,
             "converged": "cyclic_ssp" not in not_converged,
             "solution": (solution or {}).get("cyclic_ssp", "indirect")},
            {"name": "cyclic_dsp", "kind": "dsp", "t0": t0, "t1": t0 + T_DSP,
             "converged": "cyclic_dsp" not in not_converged, "switch_time": t0 + HEEL_ROCKER,
             "solution": (solution or {}).get("cyclic_dsp", "indirect")},
        ],
        "config": cfg.to_dict(),
        "fake": "test data from tests/fake_results.py, not a solution",
    }
    write_summary(d / "summary.json", summary)
    write_manifest(d, "results directory", run_id)  # as a run's commit writes it
    return d


if __name__ == "__main__":  # handy for looking at the plots by hand
    import sys

    print(make_fake_results(sys.argv[1] if len(sys.argv) > 1 else "/tmp/bip_fake"))
