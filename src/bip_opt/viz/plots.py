"""Time charts and stick diagrams of a results directory, after Figures 6-19 of the paper.

Everything is drawn with matplotlib's object-oriented API on Agg canvases (no pyplot,
no display), so it runs headless and never touches the caller's pyplot state.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.transforms import Affine2D

from ..errors import BipOptError
from ..io import StagedDirectory, publish
from ..model import PAPER_TORQUE_NAMES, BipModel
from .results import Results, load
from .figures import check_formats, save_all, save_figure

JOINT_RATE_NAMES = ("V(L2/L1)", "V(L3/L2)", "V(L7/L3)", "V(L4/L7)", "V(L5/L4)", "V(L6/L5)")
GIF_MAX_FRAMES = 60
STANCE_COLOR = (0.2, 0.4, 0.8)  # the URDF's L1-L3 material
SWING_COLOR = (0.9, 0.5, 0.1)  # L4-L6
TRUNK_COLOR = (0.35, 0.35, 0.4)

# --- time charts -------------------------------------------------------------------------
def _mark_phases(ax, res: Results, label: bool = True):
    """Phase boundaries (solid grey) and heel-rocker switches (dashed), named on top."""
    bounds = sorted({float(p["t"][0]) for p in res.phases} | {float(p["t"][-1]) for p in res.phases})
    for tb in bounds:
        ax.axvline(tb, color="0.5", lw=0.8, zorder=0)
    switch_drawn = False
    for p in res.phases:
        ts = p.get("switch_time", np.nan)
        if np.isfinite(ts):
            ax.axvline(ts, color="0.3", lw=0.8, ls="--", zorder=0,
                       label=None if switch_drawn else "heel-rocker end")
            switch_drawn = True
        if label:
            mid = 0.5 * (p["t"][0] + p["t"][-1])
            bad = p["name"] in res.not_converged
            ax.text(mid, 1.01, f"{p['name']} ({p['kind'].upper()})" + (" NOT CONVERGED" if bad else ""),
                    transform=ax.get_xaxis_transform(), ha="center", va="bottom", fontsize=7,
                    color="red" if bad else "0.3")


def _flag_style(flag) -> dict:
    """Title keywords: red for a figure that shows a phase that did not converge."""
    return {"color": "red"} if flag else {}


def _time_chart(ax, res: Results, series, ylabel: str, title: str | None = None):
    """Curves over the whole sequence, one line per phase (torques jump at phase changes).

    ``series`` is a list of (label, function phase -> (N,) array).
    """
    colors = [f"C{i}" for i in range(10)]
    for k, (name, get) in enumerate(series):
        for j, p in enumerate(res.phases):
            ax.plot(p["t"], get(p), color=colors[k % 10], lw=1.3, label=name if j == 0 else None)
    _mark_phases(ax, res)
    ax.set_xlim(res.t_start, res.t_end)
    ax.set_ylabel(ylabel)
    ax.grid(True, lw=0.3, alpha=0.6)
    ax.legend(fontsize=7, ncol=4, loc="best", framealpha=0.8)
    if title:
        flag = res.flag(p["name"] for p in res.phases)
        ax.set_title(title + flag, pad=14, **_flag_style(flag))


def _torques(res: Results) -> Figure:
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    _time_chart(ax, res, [(n, lambda p, i=i: p["tau_paper"][:, i]) for i, n in enumerate(PAPER_TORQUE_NAMES)],
                "joint torque (N·m)", "Actuating torques T_ij (link L_i on L_j)")
    ax.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def _contact_forces(res: Results) -> Figure:
    fig = Figure(figsize=(8, 6.5))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    # contact_rear is (T, N_A, N_B), contact_front (T_AB6, N_A6, N_B6), see bip_opt.io
    _time_chart(ax1, res, [("N_A (heel)", lambda p: p["contact_rear"][:, 1]),
                           ("N_B (tip)", lambda p: p["contact_rear"][:, 2]),
                           ("T (tangential)", lambda p: p["contact_rear"][:, 0])],
                "force (N)", "Rear / stance foot L1: ground contact forces")
    _time_chart(ax2, res, [("N_A6 (heel)", lambda p: p["contact_front"][:, 1]),
                           ("N_B6 (tip)", lambda p: p["contact_front"][:, 2]),
                           ("T_AB6 (tangential)", lambda p: p["contact_front"][:, 0])],
                "force (N)", "Front foot L6: ground contact forces")
    ax2.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


def _joint_velocities(res: Results) -> Figure:
    fig = Figure(figsize=(8, 6.5))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    _time_chart(ax1, res, [(n, lambda p, i=i: p["joint_rates"][:, i]) for i, n in enumerate(JOINT_RATE_NAMES)],
                "joint velocity (rad/s)", "Relative joint velocities")
    _time_chart(ax2, res, [("V(L1/gd)", lambda p: p["theta_dot"][:, 0]),
                           ("V(L6/gd)", lambda p: p["theta_dot"][:, 5])],
                "angular velocity (rad/s)", "Feet rotation rates w.r.t. the ground")
    ax2.set_xlabel("time (s)")
    fig.tight_layout()
    return fig


# --- stick diagrams ----------------------------------------------------------------------
_FRAMES = ("A1", "B1", "O2", "O3", "hip", "O5", "O6", "A6", "B6")


def _posture(bip: BipModel, theta, origin_x: float, origin_y: float = 0.0) -> dict:
    """Named sagittal points (m) of one posture, shifted to the sequence frame."""
    pts = bip.frame_positions(np.asarray(theta, dtype=float), _FRAMES)
    shift = np.array([origin_x, origin_y])
    pts = {k: v + shift for k, v in pts.items()}
    th7 = float(theta[6])
    pts["head"] = pts["hip"] + bip.trunk_length * np.array([np.cos(th7), np.sin(th7)])
    return pts


def _draw_posture(ax, pts: dict, alpha: float = 1.0, lw: float = 1.2):
    """Stance foot/leg in blue, swing foot/leg in orange (the URDF colours), trunk grey."""
    def line(names, color, lw=lw):
        xy = np.array([pts[n] for n in names])
        return ax.plot(xy[:, 0], xy[:, 1], color=color, lw=lw, alpha=alpha, solid_capstyle="round")

    line(("A1", "B1", "O2", "A1"), STANCE_COLOR)
    line(("O2", "O3", "hip"), STANCE_COLOR)
    line(("A6", "B6", "O6", "A6"), SWING_COLOR)
    line(("O6", "O5", "hip"), SWING_COLOR)
    line(("hip", "head"), TRUNK_COLOR, lw=2.0 * lw)


def _bell(h: float, L: float, sole: float, origin_x: float, interval=None, levels=(0.0, 0.0)):
    """Clearance curve f(x) = h ((x-a)(b-x) / ((c-a)(b-c)))^2 on [a, b], eq. (27).

    ``interval``: (a, b) of the phase (summary.json's ``clearance_curve``); without it the
    cyclic single support's, a = -L (rear tip at toe-off), b = L - l (front heel at
    heel-touch); c = (a+b)/2.  ``levels``: the ground's heights at a and b (a stair's
    single support: the curve rides on the ramp between them, :class:`bip_opt.terrain.Zone`).
    Returns (x, y, base) arrays in m, x in the sequence frame (base: the ramp).
    """
    a, b = (-L, L - sole) if interval is None else interval
    c = 0.5 * (a + b)
    x = np.linspace(a, b, 200)
    y = h * ((x - a) * (b - x) / ((c - a) * (b - c))) ** 2
    r = (x - a) / (b - a)
    base = levels[0] + (levels[1] - levels[0]) * r * r * (3 - 2 * r)
    return x + origin_x, y + base, base


def _to_world(ax, slope: float, box):
    """Turn everything ``ax`` holds, drawn in the ground's frame, by ``slope`` (rad) about the
    origin: the world's view, the ground rising at ``slope``.  ``box`` (x0, x1, y0, y1), the
    drawing's extent in the ground's frame, is returned turned (its bounding box)."""
    if slope == 0.0:
        return box
    turn = Affine2D().rotate(slope)
    for art in (*ax.lines, *ax.collections, *ax.patches):
        art.set_transform(turn + ax.transData)
    x0, x1, y0, y1 = box
    w = turn.transform(np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]))
    return w[:, 0].min(), w[:, 0].max(), w[:, 1].min(), w[:, 1].max()


def _slope_note(res: Results) -> str:
    return f" (slope {np.degrees(res.slope_rad):+g}°)" if res.slope_rad else ""


def _stick_axes(ax, res: Results, bip: BipModel, phases, n_postures: int, title: str):
    """Postures of ``phases`` at regular time intervals, with swing-foot traces."""
    all_x, all_y = [], []
    t0 = min(p["t"][0] for p in phases)
    t1 = max(p["t"][-1] for p in phases)
    times = np.linspace(t0, t1, n_postures)
    clear = res.clearance()
    for p in phases:
        ox, oy = float(p.get("origin_x", 0.0)), float(p.get("origin_y", 0.0))
        # postures: nearest sample to each regular time inside this phase
        inside = times[(times >= p["t"][0] - 1e-12) & (times <= p["t"][-1] + 1e-12)]
        idx = np.unique(np.abs(p["t"][None, :] - inside[:, None]).argmin(axis=1)) if inside.size else []
        for i in idx:
            pts = _posture(bip, p["theta"][i], ox, oy)
            frac = (p["t"][i] - t0) / max(t1 - t0, 1e-12)
            _draw_posture(ax, pts, alpha=0.35 + 0.65 * frac)
            xy = np.array(list(pts.values()))
            all_x.extend(xy[:, 0])
            all_y.extend(xy[:, 1])
        if p["kind"] == "ssp":
            tr = [_posture(bip, th, ox, oy) for th in p["theta"]]
            for name, style in (("B6", "-"), ("A6", ":")):
                xy = np.array([q[name] for q in tr])
                have = f"{name} path" in ax.get_legend_handles_labels()[1]
                ax.plot(xy[:, 0], xy[:, 1], color="k", lw=0.8, ls=style, label=None if have else f"{name} path")
            for z in res.obstacles(p["name"]):  # the obstacle itself, and its zone's outline
                a, b, h = z["a_m"] + ox, z["b_m"] + ox, z["height_m"]
                have = "obstacle" in ax.get_legend_handles_labels()[1]
                if z["shape"] == "ledge":  # a stair: the ground's levels, drawn below
                    all_y.extend(v + oy for v in z["levels_m"])
                    continue
                if z["shape"] == "box":
                    ax.fill_between([a, b], oy, oy + h, color="0.35", lw=0, label=None if have else "obstacle")
                    m = z["margin_m"]
                    ax.plot([a - m, a - m, b + m, b + m], [oy, oy + h + m, oy + h + m, oy], color="0.35", lw=0.8,
                            ls="--")
                else:
                    bx = np.linspace(a, b, 100)
                    by = h * ((bx - a) * (b - bx) / (0.5 * (b - a)) ** 2) ** 2
                    ax.fill_between(bx, oy, oy + by, color="0.35", lw=0, label=None if have else "obstacle")
                all_y.append(oy + h)
            if clear is not None:
                bx, by, base = _bell(clear[0], clear[1], bip.foot.sole_length, ox, res.clearance_interval(p["name"]),
                                     res.ground_levels(p["name"]))
                have = any(s.startswith("clearance curve") for s in ax.get_legend_handles_labels()[1])
                ax.fill_between(bx, base + oy, by + oy, color="r", alpha=0.25, lw=0,
                                label=None if have else f"clearance curve (h = {clear[0] * 1e3:.0f} mm)")
    if not all_x:
        raise BipOptError(f"no samples to draw in {title}")
    xmin, xmax = min(all_x) - 0.1, max(all_x) + 0.1
    low = min(0.0, min(all_y))  # a step down's lower level
    ground = res.ground_segments(xmin, xmax)  # level ground, or a stair's levels
    for x0, x1, y in ground:
        ax.fill_between([x0, x1], low - 0.03, y, color="0.85", zorder=0, lw=0)
        ax.plot([x0, x1], [y, y], color="k", lw=1.5, zorder=0)
    for (_, e, y0), (_, _, y1) in zip(ground, ground[1:]):
        ax.plot([e, e], [y0, y1], color="k", lw=1.5, zorder=0)  # a riser
    x0, x1, y0, y1 = _to_world(ax, res.slope_rad, (xmin, xmax, low - 0.03, max(all_y) + 0.08))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)" + (", the world's horizontal" if res.slope_rad else ""))
    ax.set_ylabel("Y (m)")
    flag = res.flag(p["name"] for p in phases)
    ax.set_title(title + _slope_note(res) + flag, **_flag_style(flag))
    if ax.get_legend_handles_labels()[1]:
        ax.legend(fontsize=7, loc="upper left")


def _stick_figure(res, bip, phases, n_postures, title) -> Figure:
    fig = Figure(figsize=(8, 5))
    ax = fig.add_subplot()
    _stick_axes(ax, res, bip, phases, n_postures, title)
    # equal aspect: size the figure to the drawing instead of padding it with white
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    height = 5.0
    fig.set_size_inches(float(np.clip(height * (x1 - x0) / (y1 - y0) + 1.2, 4.0, 16.0)), height)
    fig.tight_layout()
    return fig


def stick_comparison(directories, titles, path, n_postures: int = 16) -> Path:
    """Stick diagrams of the whole sequence of each results directory, side by side on
    the same scale (e.g. the fixed-transition and the optimized cyclic step);
    written atomically to ``path`` (its suffix is the format)."""
    if len(directories) != len(titles):
        raise BipOptError(f"{len(directories)} directories but {len(titles)} titles")
    fig = Figure(figsize=(4.6 * len(directories), 6.0))
    axes = [fig.add_subplot(1, len(directories), k + 1) for k in range(len(directories))]
    for ax, d, title in zip(axes, directories, titles):
        res = load(d)
        _stick_axes(ax, res, res.model(), res.phases, n_postures, title)
    x0 = min(ax.get_xlim()[0] for ax in axes)
    x1 = max(ax.get_xlim()[1] for ax in axes)
    y0 = min(ax.get_ylim()[0] for ax in axes)
    y1 = max(ax.get_ylim()[1] for ax in axes)
    for ax in axes:
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    fig.tight_layout()
    return save_figure(fig, Path(path))


# --- animation ---------------------------------------------------------------------------
def _gif(res: Results, bip: BipModel, path: Path, max_frames: int = GIF_MAX_FRAMES) -> Path:
    """Animated stick figure, <= max_frames frames of 400 x 300 px, real-time pace."""
    from PIL import Image

    samples = [(p, i) for p in res.phases for i in range(p["t"].shape[0])]
    times = np.array([p["t"][i] for p, i in samples])
    n = min(max_frames, len(samples))
    pick = np.unique(np.round(np.linspace(0, len(samples) - 1, n)).astype(int))
    postures = [_posture(bip, p["theta"][i], float(p.get("origin_x", 0.0)), float(p.get("origin_y", 0.0))) for p, i in
                (samples[k] for k in pick)]
    xy = np.array([v for pts in postures for v in pts.values()])
    box = (xy[:, 0].min() - 0.15, xy[:, 0].max() + 0.15, -0.05, xy[:, 1].max() + 0.1)
    frames = []
    for k, pts in zip(pick, postures):
        fig = Figure(figsize=(4, 3), dpi=100)
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_axes((0.02, 0.02, 0.96, 0.9))
        ax.plot(box[:2], (0.0, 0.0), color="k", lw=1.2)  # the ground
        _draw_posture(ax, pts, lw=2.0)
        x0, x1, y0, y1 = _to_world(ax, res.slope_rad, box)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        ax.axis("off")
        p, _ = samples[k]
        bad = p["name"] in res.not_converged
        ax.set_title(f"{p['name']}{' NOT CONVERGED' if bad else ''}  t = {times[k]:.3f} s{_slope_note(res)}", fontsize=8,
                     **_flag_style(bad))
        canvas.draw()
        frames.append(np.asarray(canvas.buffer_rgba())[:, :, :3].copy())
    dt = (times[pick[-1]] - times[pick[0]]) / max(len(pick) - 1, 1)
    duration_ms = int(np.clip(dt * 1000.0, 20, 500))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".gif")
    os.close(fd)
    try:
        # Pillow (a matplotlib dependency) writes the GIF: no extra package needed
        first, *rest = (Image.fromarray(f) for f in frames)
        first.save(tmp, format="GIF", save_all=True, append_images=rest, duration=duration_ms, loop=0)
        publish(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# --- entry point -------------------------------------------------------------------------
def plot_results(directory, out_dir=None, formats=("png", "svg"), gif: bool = True) -> list[Path]:
    """Draw the time charts, stick diagrams and a stick animation of a results directory,
    or the maps of a sweep directory (one with a ``sweep.csv``: :func:`bip_opt.viz.maps.plot_sweep`).

    Parameters
    ----------
    directory : path-like
        Results directory (``summary.json`` and ``<phase>.npz``, see :mod:`bip_opt.io`).
    out_dir : path-like, optional
        Where to write; default ``directory/plots``.  Created if needed.
    formats : sequence of str
        File formats of the figures, among png, svg, pdf, eps, ps.
    gif : bool
        Also write ``stick.gif`` (animated stick figure, <= 60 frames of 400 x 300 px).

    Returns
    -------
    list of pathlib.Path
        The files written: ``torques.*`` (N·m vs s), ``contact_forces.*`` (N vs s),
        ``joint_velocities.*`` (rad/s vs s), ``stick_<phase>.*`` per phase,
        ``stick_sequence.*``, ``stick.gif``.

    Raises
    ------
    BipOptError
        Missing or malformed results directory, unknown format, an output directory
        that cannot be written or holds other files, or one being written by another run.

    Notes
    -----
    The output directory is written all-or-nothing (:class:`bip_opt.io.StagedDirectory`):
    the previous plots stay until the new ones are all drawn.  An existing output
    directory is replaced only if it holds nothing but plot files.  A phase that
    summary.json reports as not converged is marked in the title of every figure
    that shows it ("— NOT CONVERGED", in red).
    """
    if (Path(directory) / "sweep.csv").is_file():
        from .maps import plot_sweep

        return plot_sweep(directory, out_dir=out_dir, formats=formats)
    formats = check_formats(formats)
    res = load(directory)
    out = Path(out_dir) if out_dir is not None else res.directory / "plots"
    # the plot directory is replaced as a whole, or not at all (Ctrl-C, an error)
    with StagedDirectory(out, what="plot directory") as stage:
        names = [p.name for p in _draw_all(res, stage.path, formats, gif)]
        stage.commit()
    return [out / n for n in names]


def _draw_all(res: Results, out: Path, formats, gif: bool) -> list[Path]:
    bip = res.model()
    written: list[Path] = []
    written += save_all(_torques(res), out, "torques", formats)
    written += save_all(_contact_forces(res), out, "contact_forces", formats)
    written += save_all(_joint_velocities(res), out, "joint_velocities", formats)
    for p in res.phases:
        fig = _stick_figure(res, bip, [p], 12, f"Stick diagram: {p['name']} ({p['kind'].upper()})")
        written += save_all(fig, out, f"stick_{p['name']}", formats)
    n_seq = max(12, 8 * len(res.phases))
    written += save_all(_stick_figure(res, bip, res.phases, n_seq, "Stick diagram: whole sequence"),
                         out, "stick_sequence", formats)
    if gif:
        written.append(_gif(res, bip, out / "stick.gif"))
    return written
