"""The robot of a results directory animated in meshcat (0.3.x), live or as static HTML.

The robot's boxes come from the URDF visuals (``BipModel.visual_model``), placed by
Pinocchio forward kinematics of the seven-joint model rooted at the rear-foot tip B1;
each phase's root is put at (origin_x, 0, 0) of the world (world x = paper X, world
z = paper Y, world y = lateral).  Ground reactions are drawn as arrows: the resultant
force on each foot, applied at its centre of pressure on the sole.

Notes
-----
meshcat 0.3.2 has no ``Visualizer.close``; a server this module starts is stopped by
terminating its own process (``vis.window.server_proc``).  ``static_html`` asks the
server for the scene, so a server is needed for it too.  Pinocchio's camera helpers
fail with meshcat 0.3.2; the camera is set through the scene tree instead.
"""

from __future__ import annotations

import contextlib
import io
import math
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..errors import BipOptError
from ..io import STOP_SIGNALS, atomic_write, check_file_target, signals_deferred
from ..model import BipModel
from .results import Results, load

#: m of arrow per N of force: the robot's weight (~1050 N) is drawn 0.5 m long.
FORCE_SCALE = 0.5 / 1000.0
REAR_FORCE_COLOR = 0x2ca02c
FRONT_FORCE_COLOR = 0xd62728
GROUND_COLOR = 0xb0b0b0
#: the ground at another level than the walk's first (a stair's tread, or below a step down)
STAIR_COLOR = 0x9c8468


@dataclass
class MeshcatAnimation:
    """What :func:`build_animation` prepared.

    Attributes
    ----------
    vis : meshcat.Visualizer
        With the robot, ground, force arrows and camera set.
    animation : meshcat.animation.Animation
        One frame per 1/fps s of the sequence; play with ``vis.set_animation``.
    fps : float
        Frames per second.
    n_frames : int
    duration : float
        s.
    started_server : bool
        Whether ``vis`` runs a server process that this module started (to stop it).
    results : Results, optional
        The results directory shown.
    """

    vis: object
    animation: object
    fps: float
    n_frames: int
    duration: float
    started_server: bool
    results: Results | None = None

    def play(self, repetitions: int = 1000):
        """Start the animation in the viewer (loops ``repetitions`` times)."""
        self.vis.set_animation(self.animation, play=True, repetitions=repetitions)

    def stop_server(self):
        """Terminate the server process this module started (meshcat 0.3.2 lacks close).

        SIGINT and SIGTERM are held back while the process is stopped and waited for, and
        raised after it (:func:`bip_opt.io.signals_deferred`).
        """
        proc = getattr(self.vis.window, "server_proc", None) if self.started_server else None
        if proc is None:
            return
        with signals_deferred():
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:  # still alive after 5 s: force it, it is ours
                    proc.kill()
                    proc.wait()


def _rgb_int(rgba) -> int:
    r, g, b = (int(round(255 * float(c))) for c in rgba[:3])
    return (r << 16) | (g << 8) | b


def _visual_objects(bip: BipModel):
    """(name, parent joint id, placement in the joint frame (4, 4), size (3,) m, rgba)."""
    out = []
    for g in bip.visual_model.geometryObjects:
        geom = g.geometry
        # duck-typed: the Box class lives in hppfcl or coal depending on the pinocchio build
        if type(geom).__name__ != "Box" or not hasattr(geom, "halfSide"):
            raise BipOptError(f"visual {g.name!r}: only box visuals are supported, got {type(geom).__name__}")
        out.append((g.name, int(g.parentJoint), g.placement.homogeneous.copy(),
                    2.0 * np.asarray(geom.halfSide, dtype=float), np.asarray(g.meshColor, dtype=float)))
    return out


#: grey of the obstacles
OBSTACLE_COLOR = 0x595959
#: slices of a bell-shaped obstacle drawn as blocks
BELL_SLICES = 9


def _obstacle_blocks(res: Results) -> list:
    """(x0, x1, h, y) of the blocks that draw the walk's obstacles (m, the walk's frame; y
    the ground's height under them, h above it): a box as itself, a bell as BELL_SLICES
    blocks under its curve; each obstacle once, though the two single supports on either
    side of it both list it."""
    seen, blocks = set(), []
    for ph in res.phases:
        ox, oy = float(ph.get("origin_x", 0.0)), float(ph.get("origin_y", 0.0))
        for z in res.obstacles(ph.get("name", "")):
            if z["shape"] == "ledge":  # a stair: the ground's levels (_ground_segments)
                continue
            a, b, h = z["a_m"] + ox, z["b_m"] + ox, z["height_m"]
            key = (round(a, 9), round(b, 9), round(h, 9), round(oy, 9), z["shape"])
            if key in seen:
                continue
            seen.add(key)
            if z["shape"] == "box":
                blocks.append((a, b, h, oy))
                continue
            edges = np.linspace(a, b, BELL_SLICES + 1)
            mid = 0.5 * (edges[:-1] + edges[1:])
            heights = h * ((mid - a) * (b - mid) / (0.5 * (b - a)) ** 2) ** 2
            blocks += [(float(e0), float(e1), float(hh), oy) for e0, e1, hh in zip(edges[:-1], edges[1:], heights)]
    return blocks


def _resample(res: Results, fps: float):
    """Frame times (s) and, per frame, (phase, theta (7,) rad, contact_rear, contact_front).

    Linear interpolation inside the phase that holds each frame time; a frame time on a
    boundary goes to the later phase.
    """
    t0, t1 = res.t_start, res.t_end
    n = max(2, int(math.floor((t1 - t0) * fps + 1e-9)) + 1)
    times = t0 + np.arange(n) / fps
    times[-1] = min(times[-1], t1)
    ordered = sorted(res.phases, key=lambda p: float(p["t"][0]))
    frames = []
    for t in times:
        ph = ordered[0]
        for p in ordered:
            if p["t"][0] - 1e-12 <= t:
                ph = p
        tt = ph["t"]

        def interp(a, t=t, tt=tt):
            return np.array([np.interp(t, tt, a[:, k]) for k in range(a.shape[1])])

        frames.append((ph, interp(ph["theta"]), interp(ph["contact_rear"]), interp(ph["contact_front"])))
    return times, frames


def _arrow_transform(base_xz, force_xz) -> np.ndarray:
    """Place a unit arrow along local +z at ``base`` pointing along ``force`` (world x-z).

    The arrow's length is set by the z scale, so the rotation is about world y only:
    local z -> (sin phi, 0, cos phi).
    """
    fx, fz = float(force_xz[0]), float(force_xz[1])
    phi = math.atan2(fx, fz)
    T = np.eye(4)
    T[:3, :3] = pin.utils.rotate("y", phi)
    T[0, 3], T[2, 3] = base_xz
    return T


def _arrow_length(force_xz) -> float:
    """Arrow length (m) of a force (N); never 0, which three.js cannot invert."""
    return max(float(np.hypot(*force_xz)) * FORCE_SCALE, 1e-4)


def _cop(pa, pb, na, nb):
    """Centre of pressure (m) on the sole A-B from the two normal forces (N)."""
    s = na + nb
    if abs(s) < 1e-6:
        return 0.5 * (pa + pb)
    w = np.clip(nb / s, 0.0, 1.0)
    return (1.0 - w) * pa + w * pb


def slope_turn(slope: float) -> np.ndarray:
    """(4, 4) the turn by ``slope`` (rad) in the sagittal plane (x, z) that takes the ground's
    frame, where everything is drawn, to the world's (the ground rising at ``slope``)."""
    c, s = math.cos(slope), math.sin(slope)
    W = np.eye(4)
    W[0, 0], W[0, 2], W[2, 0], W[2, 2] = c, -s, s, c
    return W


def _set_camera(vis, center_xz, distance: float, turn=None):
    """Side view: camera on world -y looking at ``center``, world x to the right, z up.

    The orbit controls of meshcat's viewer look at the world origin whatever the
    transform of /Cameras/default, so the scene (/meshcat) is shifted to put ``center``
    (m) at the origin instead.  The camera object sits under /Cameras/default/rotated, a
    frame rotated +90 deg about x (three.js is y-up): position (0, 0, d) there is world
    (0, -d, 0).  ``turn`` (4, 4): the scene turned first (a slope, :func:`slope_turn`),
    ``center`` given in the world's frame.
    """
    T = np.eye(4)
    T[0, 3], T[2, 3] = -center_xz[0], -center_xz[1]
    vis.set_transform(T if turn is None else T @ turn)
    vis["/Cameras/default"].set_transform(np.eye(4))
    vis["/Cameras/default/rotated/<object>"].set_property("position", [0.0, 0.0, float(distance)])


#: the simulated robot beside the plan (``simulated=``): one grey, translucent robot
SIMULATED_COLOR = 0x555555
SIMULATED_OPACITY = 0.45


def _simulated_poses(bip: BipModel, objects, simulated, times) -> list:
    """Per frame time, the world transforms of the visuals of a simulated robot given as
    (t (n,), root (n, 2) the rear-foot tip's world (x, z), phi (n, 7)): the sample at or
    just before each frame time (the last one after its end)."""
    t, root, phi = (np.asarray(a, dtype=float) for a in simulated)
    model = bip.full
    data = model.createData()
    out = []
    for ft in times:
        i = int(np.clip(np.searchsorted(t, ft + 1e-12, side="right") - 1, 0, t.size - 1))
        pin.forwardKinematics(model, data, phi[i])
        shift = np.eye(4)
        shift[0, 3], shift[2, 3] = root[i]
        out.append([shift @ data.oMi[j].homogeneous @ M for _, j, M, _, _ in objects])
    return out


def build_animation(directory, fps: float = 50, vis=None, simulated=None) -> MeshcatAnimation:
    """Load a results directory into meshcat: robot, ground, force arrows, animation.

    Parameters
    ----------
    directory : path-like
        Results directory (see :mod:`bip_opt.io`).
    fps : float
        Animation frame rate (frames/s); the samples are resampled to it.
    vis : meshcat.Visualizer, optional
        Draw into this one; by default a new server is started (stop it with
        :meth:`MeshcatAnimation.stop_server`).
    simulated : tuple of arrays, optional
        (t (n,) s, root (n, 2) m, phi (n, 7) rad) of a simulated motion (``bip-opt
        simulate``), drawn as a second, grey and translucent robot over the planned one.

    Returns
    -------
    MeshcatAnimation

    Raises
    ------
    BipOptError
        Bad results directory, or fps <= 0.
    """
    with warnings.catch_warnings():
        # meshcat 0.3.2 imports zmq.eventloop.ioloop, deprecated since pyzmq 17
        warnings.simplefilter("ignore", DeprecationWarning)
        import meshcat
        import meshcat.geometry as mg
        from meshcat.animation import Animation

    if not (fps > 0 and math.isfinite(fps)):
        raise BipOptError(f"animation fps must be > 0, got {fps!r}")
    res = load(directory)
    bip = res.model()
    objects = _visual_objects(bip)
    times, frames = _resample(res, fps)

    # poses first, so that a failure leaves no server behind
    model = bip.full
    data = model.createData()
    fid = {n: model.getFrameId(n) for n in ("A1", "B1", "A6", "B6")}
    poses, arrows, xs = [], [], []
    for ph, theta, rear, front in frames:
        ox, oy = float(ph.get("origin_x", 0.0)), float(ph.get("origin_y", 0.0))
        pin.framesForwardKinematics(model, data, bip.dsp.phi_from_theta(theta))
        shift = np.eye(4)
        shift[0, 3], shift[2, 3] = ox, oy
        poses.append([shift @ data.oMi[j].homogeneous @ M for _, j, M, _, _ in objects])
        pt = {n: data.oMf[i].translation[[0, 2]] + np.array([ox, oy]) for n, i in fid.items()}
        xs.extend(p[0] for p in pt.values())
        # contact_rear = (T, N_A, N_B) on L1, contact_front = (T_AB6, N_A6, N_B6) on L6
        arrows.append((
            (_cop(pt["A1"], pt["B1"], rear[1], rear[2]), np.array([rear[0], rear[1] + rear[2]])),
            (_cop(pt["A6"], pt["B6"], front[1], front[2]), np.array([front[0], front[1] + front[2]])),
        ))

    sim_poses = _simulated_poses(bip, objects, simulated, times) if simulated is not None else None
    started = vis is None
    if started:
        # meshcat prints its URL on start; view_results prints its own line instead
        with contextlib.redirect_stdout(io.StringIO()):
            vis = meshcat.Visualizer()
    try:
        robot = vis["bip"]
        for name, _, _, size, rgba in objects:
            robot[name].set_object(mg.Box(size.tolist()), mg.MeshLambertMaterial(
                color=_rgb_int(rgba), opacity=float(rgba[3]), transparent=bool(rgba[3] < 1.0)))
        if sim_poses is not None:
            for name, _, _, size, _ in objects:
                vis["simulated"][name].set_object(mg.Box(size.tolist()), mg.MeshLambertMaterial(
                    color=SIMULATED_COLOR, opacity=SIMULATED_OPACITY, transparent=True))
        x_min, x_max = min(xs) - 0.5, max(xs) + 0.5
        segments = res.ground_segments(x_min, x_max)
        bottom = min(y for _, _, y in segments) - 0.01
        for k, (x0, x1, y) in enumerate(segments):  # level ground: one box 1 cm thick, as before
            ground = np.eye(4)
            ground[0, 3], ground[2, 3] = 0.5 * (x0 + x1), 0.5 * (y + bottom)
            name = "ground" if len(segments) == 1 else f"ground/{k}"
            color = GROUND_COLOR if y == 0.0 else STAIR_COLOR
            vis[name].set_object(mg.Box([x1 - x0, 1.0, y - bottom]), mg.MeshLambertMaterial(color=color))
            vis[name].set_transform(ground)
        for k, (x0, x1, h, y) in enumerate(_obstacle_blocks(res)):  # the obstacles on the ground
            block = np.eye(4)
            block[0, 3], block[2, 3] = 0.5 * (x0 + x1), y + 0.5 * h
            vis["obstacles"][str(k)].set_object(mg.Box([x1 - x0, 0.6, h]), mg.MeshLambertMaterial(color=OBSTACLE_COLOR))
            vis["obstacles"][str(k)].set_transform(block)
        shaft = np.eye(4)
        shaft[2, 3] = 0.5  # unit box from z = 0 to z = 1, scaled along z by the force
        for name, color in (("rear", REAR_FORCE_COLOR), ("front", FRONT_FORCE_COLOR)):
            vis["forces"][name]["shaft"].set_object(mg.Box([0.02, 0.02, 1.0]), mg.MeshLambertMaterial(color=color))
            vis["forces"][name]["shaft"].set_transform(shaft)
        vis["/Grid"].set_property("visible", False)  # the ground box replaces it
        vis["/Axes"].set_property("visible", False)
        # light, neutral background: the robot's blue and orange links stand out
        vis["/Background"].set_property("top_color", [1.0, 1.0, 1.0])
        vis["/Background"].set_property("bottom_color", [0.82, 0.82, 0.85])
        # whole robot (~1.6 m tall) in the 75 deg vertical field of view, and the walk's width
        turn = slope_turn(res.slope_rad) if res.slope_rad else None  # drawn in the ground's frame, seen in the world
        centre = np.array([0.5 * (min(xs) + max(xs)), 0.0, 0.8, 1.0])
        centre = centre if turn is None else turn @ centre
        _set_camera(vis, (centre[0], centre[2]), max(1.6, 1.0 * (max(xs) - min(xs))), turn)

        anim = Animation(default_framerate=fps)
        for k, (pose, forces) in enumerate(zip(poses, arrows)):
            with anim.at_frame(vis, k) as frame:
                for (name, *_), T in zip(objects, pose):
                    frame["bip"][name].set_transform(T)
                if sim_poses is not None:
                    for (name, *_), T in zip(objects, sim_poses[k]):
                        frame["simulated"][name].set_transform(T)
                for fname, (base, f) in zip(("rear", "front"), forces):
                    frame["forces"][fname].set_transform(_arrow_transform(base, f))
                    frame["forces"][fname].set_property("scale", "vector3", [1.0, 1.0, _arrow_length(f)])
        # the first frame as the static state: shown before playing and after it ends
        for (name, *_), T in zip(objects, poses[0]):
            robot[name].set_transform(T)
        if sim_poses is not None:
            for (name, *_), T in zip(objects, sim_poses[0]):
                vis["simulated"][name].set_transform(T)
        for fname, (base, f) in zip(("rear", "front"), arrows[0]):
            vis["forces"][fname].set_transform(_arrow_transform(base, f))
            vis["forces"][fname].set_property("scale", [1.0, 1.0, _arrow_length(f)])
    except BaseException:
        if started:
            MeshcatAnimation(vis, None, fps, 0, 0.0, True).stop_server()
        raise
    return MeshcatAnimation(vis, anim, float(fps), len(frames), float(times[-1] - times[0]), started, res)


def _block_until_interrupted(proc, poll_s: float = 0.25):
    """Wait for Ctrl-C or SIGTERM while the server lives; print "meshcat: stopped" on one.

    The signals are taken with ``signal.sigtimedwait`` inside
    :func:`bip_opt.io.signals_deferred` and never raised inside ``proc``'s methods.  So
    ``proc`` can still be stopped after.  A kill without a handler would skip the cleanup
    and orphan the server, which runs in its own session.

    Raises
    ------
    BipOptError
        The server exited by itself.
    """
    import signal
    import threading
    import time

    main = threading.current_thread() is threading.main_thread()
    with signals_deferred(reraise=False) as received:
        while not received and proc.poll() is None:
            if not main:
                time.sleep(poll_s)
            elif (info := signal.sigtimedwait(STOP_SIGNALS, poll_s)) is not None:
                received.append(info.si_signo)
    if not received:
        raise BipOptError(f"the meshcat server exited unexpectedly with code {proc.returncode}")
    print("meshcat: stopped", flush=True)


def view_results(directory, static_html=None, open_browser: bool = False, fps: float = 50, simulated=None):
    """Show the robot of a results directory in meshcat.

    Parameters
    ----------
    directory : path-like
        Results directory.
    static_html : path-like, optional
        Write one self-contained HTML file (meshcat's JavaScript bundle and the scene
        with its animation, ~1 MB) and return without blocking.  Without it, serve the
        scene, print the URL, play the animation and block until Ctrl-C.
    open_browser : bool
        Open the URL in a web browser (live mode only).
    fps : float
        Animation frame rate (frames/s).
    simulated : tuple of arrays, optional
        A simulated motion drawn beside the plan (:func:`build_animation`).

    Returns
    -------
    pathlib.Path or None
        The HTML file written, or None in live mode.

    Raises
    ------
    BipOptError
        Bad results directory; HTML file not writable (checked before the server starts).

    Notes
    -----
    A run with a phase that did not converge is said so: a red banner on the static
    page (and in its title), a line on stdout in live mode.  The static page carries
    the run id of summary.json in ``<meta name="bip-opt-run-id">``.
    """
    # the HTML path is checked before the server starts
    out = check_file_target(static_html, "static HTML file") if static_html is not None else None
    # static_html() asks the server for the scene tree, so a server runs in both modes
    anim = build_animation(directory, fps=fps, simulated=simulated)
    try:
        anim.play()
        if out is not None:
            try:
                page = _mark_page(anim.vis.static_html(), anim.results).encode("utf-8")
                atomic_write(out, lambda fh: fh.write(page))
            except OSError as exc:
                raise BipOptError(f"cannot write {out}: {exc.strerror or exc}") from None
            return Path(static_html)
        print(f"meshcat: {anim.vis.url()}  ({anim.n_frames} frames, {anim.duration:.2f} s); Ctrl-C to stop",
              flush=True)
        if anim.results.not_converged:
            kinds = anim.results.not_indirect
            print(f"meshcat: NOT CONVERGED: {', '.join(anim.results.not_converged)} (see summary.json)"
                  + "".join(f"; {n}: the {w}'s motion" for n, w in kinds.items()), flush=True)
        if open_browser:
            anim.vis.open()
        _block_until_interrupted(anim.vis.window.server_proc)
        return None
    finally:
        anim.stop_server()


def _mark_page(page: str, res: Results) -> str:
    """The static page with the run id in a <meta> tag and, for a run with a phase that did
    not converge, a red banner saying so over the scene and in the window title."""
    import html

    run_id = html.escape(str(res.summary.get("run_id")))
    head = f'<meta name="bip-opt-run-id" content="{run_id}">'
    page = page.replace("<head>", "<head> " + head, 1)
    bad = res.not_converged
    if not bad:
        return page
    kinds = res.not_indirect
    what = "; ".join(f"{n}: the {kinds[n]}'s motion, not the maximum principle's" for n in bad if n in kinds)
    text = html.escape(f"NOT CONVERGED: {', '.join(bad)} (see summary.json); this motion is not a solution"
                       + (f" ({what})" if what else ""))
    banner = ('<div id="bip-opt-not-converged" style="position:fixed;top:0;left:0;right:0;z-index:1000;'
              'padding:6px 12px;background:#c00000;color:#fff;font:bold 16px sans-serif;text-align:center">'
              f'{text}</div>')
    page = page.replace("<title>MeshCat</title>", f"<title>MeshCat — {text}</title>", 1)
    return page.replace("<body>", "<body> " + banner, 1)
