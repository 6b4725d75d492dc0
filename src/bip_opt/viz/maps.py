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
from ..gait.sweep.store import NO_START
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


def optimized_rows(rows) -> list:
    """The rows of a sweep with ``--optimize-transitions`` as the optimized gaits' map sees
    them: each figure from its ``opt_`` column, the status the search's (a point out of reach
    before any solving stays "infeasible"; a search with no walkable start is
    :data:`NO_START`)."""
    out = []
    for r in rows:
        v = dict(r)
        s = r.get("opt_status") or ""
        v["status"] = "infeasible" if r["status"] == "infeasible" else s or "not converged"
        for c in ("step_energy_J", "steady_power_W", "cost_of_transport"):
            v[c] = r.get(f"opt_{c}")
        out.append(v)
    return out


def _grid(rows, column):
    Vs = sorted({r["speed_m_s"] for r in rows})
    Ls = sorted({r["step_length_m"] for r in rows})
    Z = np.full((len(Ls), len(Vs)), np.nan)
    iV = {v: i for i, v in enumerate(Vs)}
    iL = {v: i for i, v in enumerate(Ls)}
    for r in rows:
        if r["status"] == "converged" and r[column] is not None:
            Z[iL[r["step_length_m"]], iV[r["speed_m_s"]]] = r[column]
    return Vs, Ls, Z, iV, iL


def _map(rows, column: str, label: str, fmt: str, k: float, paper: dict, fig=None, ax=None, norm=None,
         what: str = "") -> Figure:
    """One map of ``column`` over (V, L); into ``ax`` of ``fig`` when given (a shared colour
    ``norm``), else a figure of its own."""
    Vs, Ls, Z, iV, iL = _grid(rows, column)
    eV, eL = _edges(Vs), _edges(Ls)
    if fig is None:
        fig = Figure(figsize=(7.5, 5.5))
        ax = fig.add_subplot()
    mesh = ax.pcolormesh(eV, eL, np.ma.masked_invalid(Z), cmap="viridis", shading="flat", norm=norm)
    fig.colorbar(mesh, ax=ax, label=label)
    text = len(Vs) * len(Ls) <= 150
    counts = {"converged": 0, "not converged": 0, "certified infeasible": 0, "infeasible": 0, "error": 0,
              NO_START: 0}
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
        elif r["status"] == NO_START:
            ax.add_patch(Rectangle((eV[i], eL[j]), eV[i + 1] - eV[i], eL[j + 1] - eL[j], facecolor="0.82",
                                   edgecolor="0.45", hatch="..", lw=0.5))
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
    if counts[NO_START]:
        handles.append(Patch(facecolor="0.82", edgecolor="0.45", hatch="..",
                             label=f"no walkable start for the search ({counts[NO_START]})"))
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
    ax.set_title(f"{what}{label}, k = {k:g}: {counts['converged']} converged, {failed} not converged, "
                 f"{counts['infeasible']} infeasible", fontsize=9)
    if handles:
        ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2,
                  framealpha=0.9)
    fig.tight_layout()
    return fig


def _compare(rows, column, label, fmt, k, paper) -> Figure:
    """The fixed-transition and the optimized map of ``column`` side by side, one colour scale."""
    from matplotlib.colors import Normalize

    opt = optimized_rows(rows)
    values = [r[column] for r in rows + opt if r["status"] == "converged" and r[column] is not None]
    norm = Normalize(min(values), max(values)) if values else None
    fig = Figure(figsize=(14.0, 6.0))
    axes = fig.subplots(1, 2)
    _map(rows, column, label, fmt, k, paper, fig, axes[0], norm, "fixed transitions: ")
    _map(opt, column, label, fmt, k, paper, fig, axes[1], norm, "optimized transitions: ")
    return fig


def optimal_step_lengths(rows) -> list:
    """The cheapest step length at each speed, interpolated between the grid points.

    At each speed, the converged point of lowest cost of transport; where it has converged
    neighbours on both sides in L, the vertex of the parabola through the three (L, CoT).

    Returns
    -------
    list of dict
        ``V`` (m/s), ``L`` (m, interpolated), ``cost_of_transport`` (at ``L``), ``L_grid``
        (the grid point's), ``edge`` (True where the cheapest point has no converged
        neighbour on one side: the grid's or the walkable region's edge, so ``L`` is a bound,
        not a minimum), by speed.
    """
    by_V = {}
    for r in rows:
        if r["status"] == "converged" and r["cost_of_transport"] is not None:
            by_V.setdefault(r["speed_m_s"], []).append((r["step_length_m"], r["cost_of_transport"]))
    all_L = sorted({r["step_length_m"] for r in rows})
    out = []
    for V in sorted(by_V):
        pts = sorted(by_V[V])
        j = int(np.argmin([c for _, c in pts]))
        L, c = pts[j]
        k = all_L.index(L)
        have = dict(pts)
        left = all_L[k - 1] if k > 0 else None
        right = all_L[k + 1] if k + 1 < len(all_L) else None
        entry = {"V": V, "L": L, "cost_of_transport": c, "L_grid": L, "edge": True}
        if left in have and right in have:
            x = np.array([left, L, right])
            y = np.array([have[left], c, have[right]])
            a, b, c0 = np.polyfit(x, y, 2)
            if a > 0:
                Lv = -b / (2 * a)
                entry.update(L=float(Lv), cost_of_transport=float(np.polyval([a, b, c0], Lv)), edge=False)
        out.append(entry)
    return out


def power_law_fit(points) -> tuple | None:
    """(a, beta) of L* = a V^beta, least squares in log-log over the points not on an edge
    (at least two), or None."""
    inner = [p for p in points if not p["edge"]]
    if len(inner) < 2:
        return None
    beta, log_a = np.polyfit(np.log([p["V"] for p in inner]), np.log([p["L"] for p in inner]), 1)
    return float(np.exp(log_a)), float(beta)


#: Human walking, for scale (docs/results.md says how it compares): the preferred step length
#: grows about as V^0.42 (Grieve 1968, as used by Kuo 2001, J. Biomech. Eng. 123:264-269); the
#: cost of transport of human walking is about 0.2 metabolic and 0.05 in the legs' positive
#: mechanical work (Collins, Ruina, Tedrake and Wisse 2005, Science 307:1082-1085)
HUMAN_STEP_LENGTH_EXPONENT = 0.42
HUMAN_COT_METABOLIC = 0.2
HUMAN_COT_MECHANICAL = 0.05


def _optimal_curves(rows, k, paper) -> tuple:
    """The cheapest step length per speed with its power-law fit, and the cost of transport
    there with its minimum over V, fixed and optimized transitions: two figures."""
    f1 = Figure(figsize=(7.0, 5.0))
    ax1 = f1.add_subplot()
    f2 = Figure(figsize=(7.0, 5.0))
    ax2 = f2.add_subplot()
    for label, sel, colour in (("fixed transitions", rows, "tab:blue"),
                               ("optimized transitions", optimized_rows(rows), "tab:red")):
        pts = optimal_step_lengths(sel)
        if not pts:
            continue
        V = np.array([p["V"] for p in pts])
        L = np.array([p["L"] for p in pts])
        C = np.array([p["cost_of_transport"] for p in pts])
        edge = np.array([p["edge"] for p in pts])
        fit = power_law_fit(pts)
        name = label + (f": L* = {fit[0]:.3f} V^{fit[1]:.2f}" if fit else "")
        ax1.plot(V, L, "-", color=colour, label=name)
        ax1.plot(V[~edge], L[~edge], "o", color=colour)
        ax1.plot(V[edge], L[edge], "o", mfc="white", color=colour)
        if fit:
            vv = np.linspace(V.min(), V.max(), 50)
            ax1.plot(vv, fit[0] * vv ** fit[1], ":", color=colour)
        ax2.plot(V, C, "-o", color=colour, label=label)
        i = int(np.argmin(C))
        ax2.plot(V[i], C[i], "*", ms=14, color=colour, mec="black",
                 label=f"{label}: lowest {C[i]:.3f} at V = {V[i]:g} m/s")
    ax1.plot([], [], "o", mfc="white", color="0.3", label="on the edge of the grid or of the walkable region")
    V0, L0 = PAPER_POINT[:2]
    ax1.plot(V0, L0, "*", color="orange", mec="black", ms=14, label=f"paper (V = {V0} m/s, L = {L0} m)")
    ax1.set_xlabel("speed V (m/s)")
    ax1.set_ylabel("cheapest step length L* (m)")
    ax1.set_title(f"cheapest step length per speed, k = {k:g} (human walking: L ∝ V^{HUMAN_STEP_LENGTH_EXPONENT})",
                  fontsize=9)
    ax1.legend(fontsize=7)
    ax2.plot(V0, paper["cost_of_transport"], "*", color="orange", mec="black", ms=14,
             label=f"paper: {paper['cost_of_transport']:.3f}")
    ax2.axhline(HUMAN_COT_METABOLIC, color="0.4", ls="--", lw=1, label=f"human, metabolic ({HUMAN_COT_METABOLIC})")
    ax2.axhline(HUMAN_COT_MECHANICAL, color="0.4", ls=":", lw=1,
                label=f"human, positive mechanical work ({HUMAN_COT_MECHANICAL})")
    ax2.set_xlabel("speed V (m/s)")
    ax2.set_ylabel("cost of transport E / (m g L) at L*")
    ax2.set_title(f"cost of transport at the cheapest step length, k = {k:g}", fontsize=9)
    ax2.legend(fontsize=7)
    f1.tight_layout()
    f2.tight_layout()
    return f1, f2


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
    from ..gait.sweep.store import SweepDirectory
    from ..model import BipModel
    from ..params import BipParams
    from .results import robot_urdf

    formats = check_formats(formats)
    rows = read_sweep(directory)
    sd = SweepDirectory(directory)  # its robot: the manifest's, when there is one
    bip = BipModel(robot_urdf((sd.read_manifest() or {}).get("configuration") if sd.manifest_path.is_file() else None))
    paper = _paper_values(BipParams().total_mass, bip.gravity)  # the paper's point: BIP's, on any robot's map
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
            if any(r.get("opt_status") for r in sel):  # --optimize-transitions
                for column, stem, label, fmt in MAPS:
                    names += [p.name for p in save_all(_compare(sel, column, label, fmt, k, paper), stage.path,
                                                        stem.replace("map_", "map_compare_") + suffix, formats)]
                f1, f2 = _optimal_curves(sel, k, paper)
                names += [p.name for p in save_all(f1, stage.path, "cheapest_step_length" + suffix, formats)]
                names += [p.name for p in save_all(f2, stage.path, "cost_of_transport_at_cheapest" + suffix,
                                                    formats)]
        stage.commit()
    return [out / n for n in names]
