"""Gait maps of a sweep directory (``sweep.csv``, :mod:`bip_opt.gait.sweep`): step energy,
steady power and cost of transport over speed V and step length L, one figure per
quantity and per double-support fraction k.

Converged points colour their cell and carry its value; points that did not converge
(or failed) are marked with a red cross, infeasible points (a transition posture out
of reach) are hatched grey; grid points without a row yet are left blank.  The
cheapest step length of each speed, the converged point of lowest cost of transport at
that speed (at a fixed speed, also the lowest steady power: P = E V / L), is drawn as
a curve, and the paper's single point (V = 0.75 m/s, L = 0.5 m: 205.8 J, 307 W) as a
star.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle
from matplotlib.patheffects import withStroke

from ..errors import BipOptError
from ..io import StagedDirectory
from .figures import check_formats, save_all

#: the paper's cyclic step (Section 7.1): V (m/s), L (m), step energy (J), power (W)
PAPER_POINT = (0.75, 0.5, 205.8, 307.0)
#: (column, file stem, colour-bar label, format of the cell values)
MAPS = (
    ("step_energy_J", "map_step_energy", "step energy E (J)", "{:.0f}"),
    ("steady_power_W", "map_steady_power", "steady power E / T (W)", "{:.0f}"),
    ("cost_of_transport", "map_cost_of_transport", "cost of transport E / (m g L)", "{:.2f}"),
)


def read_sweep(directory) -> list:
    """The rows of ``directory/sweep.csv`` (:func:`bip_opt.gait.sweep.read_csv`).

    Raises
    ------
    BipOptError
        Missing directory or sweep.csv, unreadable or foreign table, no rows.
    """
    from ..gait.sweep import read_csv

    d = Path(directory)
    if not (d / "sweep.csv").is_file():
        raise BipOptError(f"not a sweep directory (no sweep.csv): {d}")
    rows = read_csv(d / "sweep.csv")
    if not rows:
        raise BipOptError(f"{d / 'sweep.csv'} has no rows yet")
    return rows


def _edges(values) -> np.ndarray:
    """Cell edges around sorted centres (half-way between neighbours)."""
    v = np.asarray(values, dtype=float)
    if v.size == 1:
        half = 0.05 * abs(v[0]) or 0.05
        return np.array([v[0] - half, v[0] + half])
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def cheapest_step_lengths(rows) -> list:
    """(V, L, row) of the converged point of lowest cost of transport at each speed, by V."""
    best = {}
    for r in rows:
        if r["status"] != "converged" or r["cost_of_transport"] is None:
            continue
        b = best.get(r["speed_m_s"])
        if b is None or r["cost_of_transport"] < b["cost_of_transport"]:
            best[r["speed_m_s"]] = r
    return [(V, best[V]["step_length_m"], best[V]) for V in sorted(best)]


def _paper_values(mass_kg: float, gravity: float) -> dict:
    V, L, E, P = PAPER_POINT
    return {"step_energy_J": E, "steady_power_W": P, "cost_of_transport": E / (mass_kg * gravity * L)}


def _map(rows, column: str, label: str, fmt: str, k: float, paper: dict) -> Figure:
    Vs = sorted({r["speed_m_s"] for r in rows})
    Ls = sorted({r["step_length_m"] for r in rows})
    Z = np.full((len(Ls), len(Vs)), np.nan)
    iV = {v: i for i, v in enumerate(Vs)}
    iL = {v: i for i, v in enumerate(Ls)}
    for r in rows:
        if r["status"] == "converged" and r[column] is not None:
            Z[iL[r["step_length_m"]], iV[r["speed_m_s"]]] = r[column]
    eV, eL = _edges(Vs), _edges(Ls)
    fig = Figure(figsize=(7.5, 5.5))
    ax = fig.add_subplot()
    mesh = ax.pcolormesh(eV, eL, np.ma.masked_invalid(Z), cmap="viridis", shading="flat")
    fig.colorbar(mesh, ax=ax, label=label)
    text = len(Vs) * len(Ls) <= 150
    counts = {"converged": 0, "not converged": 0, "certified infeasible": 0, "infeasible": 0, "error": 0}
    handles = []
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
        i, j = iV[r["speed_m_s"]], iL[r["step_length_m"]]
        x, y = r["speed_m_s"], r["step_length_m"]
        if r["status"] == "infeasible":
            ax.add_patch(Rectangle((eV[i], eL[j]), eV[i + 1] - eV[i], eL[j + 1] - eL[j], facecolor="0.88",
                                   edgecolor="0.55", hatch="//", lw=0.5))
        elif r["status"] in ("not converged", "error"):
            ax.plot(x, y, "x", color="red", ms=11, mew=2.2)
        elif r["status"] == "certified infeasible":
            ax.add_patch(Rectangle((eV[i], eL[j]), eV[i + 1] - eV[i], eL[j + 1] - eL[j], facecolor="0.75",
                                   edgecolor="0.35", hatch="xx", lw=0.5))
        elif text and np.isfinite(Z[j, i]):  # below the centre, where the curve's markers are
            lo, hi = np.nanmin(Z), np.nanmax(Z)
            light = hi > lo and (Z[j, i] - lo) / (hi - lo) < 0.6
            ax.text(x, y - 0.25 * (eL[j + 1] - eL[j]), fmt.format(Z[j, i]), ha="center", va="center",
                    fontsize=7, color="white" if light else "black")
    if counts["infeasible"]:
        handles.append(Patch(facecolor="0.88", edgecolor="0.55", hatch="//",
                             label=f"infeasible: transition posture out of reach ({counts['infeasible']})"))
    if counts["certified infeasible"]:
        handles.append(Patch(facecolor="0.75", edgecolor="0.35", hatch="xx",
                             label=f"certified infeasible: contact rows cannot hold ({counts['certified infeasible']})"))
    failed = counts["not converged"] + counts["error"]
    if failed:
        handles.append(ax.plot([], [], "x", color="red", ms=9, mew=2, label=f"did not converge ({failed})")[0])
    best = cheapest_step_lengths(rows)
    if best:
        style = dict(color="white", mec="black", mew=1.2, lw=2.0, ms=6, path_effects=[withStroke(linewidth=3.5,
                                                                                               foreground="black")])
        ax.plot([b[0] for b in best], [b[1] for b in best], "-o", zorder=5, **style)
        handles.append(ax.plot([], [], "-o", label="cheapest L per speed (lowest E/(m g L), = lowest power at that V)",
                               **style)[0])
    V0, L0 = PAPER_POINT[:2]
    if eV[0] <= V0 <= eV[-1] and eL[0] <= L0 <= eL[-1]:
        ax.plot(V0, L0, "*", color="orange", mec="black", ms=15, zorder=6)
        handles.append(ax.plot([], [], "*", color="orange", mec="black", ms=12,
                               label=f"paper (V = {V0} m/s, L = {L0} m): {fmt.format(paper[column])}")[0])
    ax.set_xlim(eV[0], eV[-1])
    ax.set_ylim(eL[0], eL[-1])
    ax.set_xticks(Vs if len(Vs) <= 12 else ax.get_xticks())
    ax.set_yticks(Ls if len(Ls) <= 12 else ax.get_yticks())
    ax.set_xlabel("speed V (m/s)")
    ax.set_ylabel("step length L (m)")
    ax.set_title(f"{label}, k = {k:g}: {counts['converged']} converged, {failed} not converged, "
                 f"{counts['infeasible']} infeasible", fontsize=9)
    if handles:
        ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2,
                  framealpha=0.9)
    fig.tight_layout()
    return fig


def plot_sweep(directory, out_dir=None, formats=("png", "svg")) -> list[Path]:
    """Draw the maps of a sweep directory.

    Parameters
    ----------
    directory : path-like
        A sweep directory (``sweep.csv``).
    out_dir : path-like, optional
        Default ``directory/plots``; written all-or-nothing, and replaced only if it holds
        nothing but map files.
    formats : sequence of str

    Returns
    -------
    list of pathlib.Path
        ``map_step_energy.*`` (J), ``map_steady_power.*`` (W), ``map_cost_of_transport.*``
        (-), with a ``_k<k>`` suffix when the sweep has several values of k.

    Raises
    ------
    BipOptError
        Not a sweep directory, unreadable table, unknown format, an output directory
        that cannot be written or holds other files.
    """
    from ..model import BipModel

    formats = check_formats(formats)
    rows = read_sweep(directory)
    bip = BipModel()
    paper = _paper_values(bip.total_mass, bip.gravity)
    ks = sorted({r["dsp_fraction"] for r in rows})
    out = Path(out_dir) if out_dir is not None else Path(directory) / "plots"
    names = []
    with StagedDirectory(out, what="plot directory") as stage:
        for k in ks:
            sel = [r for r in rows if r["dsp_fraction"] == k]
            suffix = f"_k{k:g}" if len(ks) > 1 else ""
            for column, stem, label, fmt in MAPS:
                names += [p.name for p in save_all(_map(sel, column, label, fmt, k, paper), stage.path,
                                                    stem + suffix, formats)]
        stage.commit()
    return [out / n for n in names]
