"""The figures of a simulation (``tracking.png``, ``contacts.png``, ``torques.png``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..viz.figures import save_figure

JOINTS = ("j2 ankle rear", "j3 knee rear", "j7 hip rear", "j4 hip front", "j5 knee front", "j6 ankle front")


def _boundaries(ax, result):
    for tr in result.traces[1:]:
        ax.axvline(tr.t[0], color="0.6", lw=0.6, ls=":")


def _title(result) -> str:
    return f"MuJoCo, {result.mode}: {'criteria met' if result.success else result.message[:110]}"


def draw_all(result, settings, out: Path) -> list[Path]:
    """Write the three figures into ``out``; returns their paths."""
    paths = []
    tr_all = result.traces

    fig = Figure(figsize=(10, 8), constrained_layout=True)
    ax = fig.subplots(3, 1, sharex=True)
    for tr in tr_all:
        ax[0].plot(tr.t, np.degrees(np.abs(tr.phi[:, 1:] - tr.phi_plan[:, 1:]).max(axis=1)), color="C0", lw=0.8)
        ax[1].plot(tr.t, 1e3 * np.linalg.norm(tr.hip - tr.hip_plan, axis=1), color="C1", lw=0.8)
        ax[2].plot(tr.t, np.degrees(tr.theta7 - math.pi / 2), color="C2", lw=0.8)
        ax[2].plot(tr.t, np.degrees(tr.theta7_plan - math.pi / 2), color="k", lw=0.6, ls="--")
    ax[0].axhline(2.0, color="r", lw=0.6, ls="--")
    ax[0].set_ylabel("largest joint error (deg)")
    ax[1].set_ylabel("hip path error (mm)")
    ax[2].set_ylabel("trunk from upright (deg)\nsimulated, plan dashed")
    ax[2].set_xlabel("t (s)")
    for a in ax:
        _boundaries(a, result)
    fig.suptitle(_title(result), fontsize=9)
    paths.append(save_figure(fig, out / "tracking.png"))

    fig = Figure(figsize=(10, 8), constrained_layout=True)
    ax = fig.subplots(3, 1, sharex=True)
    labelled = set()
    for tr in tr_all:
        for a, ends, name in ((ax[0], ("A1", "B1"), "rear (stance) foot"), (ax[1], ("A6", "B6"), "front foot")):
            a.plot(tr.t, sum(tr.normal[c] for c in ends), color="C0", lw=0.7)
            a.plot(tr.t, sum(tr.normal_plan[c] for c in ends), color="k", lw=0.7, ls="--")
            a.set_ylabel(f"{name}\nnormal force (N)")
        for k, c in enumerate(tr.normal):
            h = tr.held[c]
            if h.any():
                x = np.where(h, tr.contact_x[c], np.nan)
                first = x[np.flatnonzero(h)[0]]
                ax[2].plot(tr.t, 1e3 * (x - first), color=f"C{k}", lw=0.8, label=c if c not in labelled else None)
                labelled.add(c)
    ax[0].set_title("simulated (solid) and planned (dashed)", fontsize=9)
    ax[2].axhline(2.0, color="r", lw=0.6, ls="--")
    ax[2].axhline(-2.0, color="r", lw=0.6, ls="--")
    ax[2].set_ylabel("slip of held contacts (mm)")
    ax[2].set_xlabel("t (s)")
    ax[2].legend(fontsize=7, ncol=4)
    for a in ax:
        _boundaries(a, result)
    fig.suptitle(_title(result), fontsize=9)
    paths.append(save_figure(fig, out / "contacts.png"))

    fig = Figure(figsize=(10, 8), constrained_layout=True)
    ax = fig.subplots(3, 2, sharex=True).T.ravel()
    for tr in tr_all:
        for j in range(6):
            ax[j].plot(tr.t, tr.tau[:, j], color="C0", lw=0.7)
            ax[j].plot(tr.t, tr.tau_plan[:, j], color="k", lw=0.6, ls="--")
    for j in range(6):
        ax[j].set_title(JOINTS[j], fontsize=8)
        ax[j].axhline(settings.torque_Nm, color="r", lw=0.5)
        ax[j].axhline(-settings.torque_Nm, color="r", lw=0.5)
        ax[j].set_ylabel("N m")
        _boundaries(ax[j], result)
    ax[2].set_xlabel("t (s)")
    ax[5].set_xlabel("t (s)")
    fig.suptitle("applied torque (solid), planned feedforward (dashed), bounds (red)", fontsize=9)
    paths.append(save_figure(fig, out / "torques.png"))
    return paths
