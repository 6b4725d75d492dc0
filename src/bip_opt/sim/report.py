"""``bip-opt simulate DIR``: a results directory played in MuJoCo, written to a directory.

The output directory (default ``DIR-sim`` beside ``DIR``) is written all-or-nothing
(:class:`bip_opt.io.StagedDirectory`):

=====================  ==============================================================
``simulation.json``    settings, per-phase figures (:func:`bip_opt.sim.run.phase_metrics`),
                       the criteria each phase misses, success and message
``simulation.npz``     the simulated time series (one row per MuJoCo step)
``tracking.png``       joint-angle error, hip path error, trunk angle against the plan
``contacts.png``       normal force per foot, simulated against planned; slip of held contacts
``torques.png``        applied torques against the planned (feedforward) ones, the bounds
``simulation.html``    the Meshcat page of the plan, the simulated robot over it (grey)
``simulation.mp4``     the simulated walk side-on (MuJoCo's renderer, EGL), ``.gif``, and
                       ``still.png`` (its middle frame)
=====================  ==============================================================

Without an offscreen OpenGL (EGL) the video is skipped with a message, never a traceback.
"""

from __future__ import annotations

import dataclasses
import io
import os
import sys
from pathlib import Path

import numpy as np

from ..gait.config import load_config
from ..io import StagedDirectory, atomic_write, write_summary
from ..model import BipModel
from ..viz.results import check_playable, load
from .model import SimModel, SimSettings
from .run import CRITERIA, SimulationResult, simulate_results

VIDEO_FPS = 30
VIDEO_SIZE = (640, 360)  # width, height (px)
GIF_EVERY = 2  # every second video frame


def default_out(directory) -> Path:
    d = Path(directory)
    return d.parent / f"{d.name}-sim"


def run_config(res, config_path=None):
    """The run's configuration (summary.json), its ``[simulation]`` table replaced by the
    one of ``config_path`` if given."""
    cfg = load_config(overrides=res.summary.get("config") or {})
    if config_path is not None:
        cfg = dataclasses.replace(cfg, simulation=load_config(config_path).simulation)
    return cfg


def simulate_directory(directory, out=None, *, config_path=None, feedforward_only: bool = False,
                       video: bool = True, html: bool = True, say=None) -> tuple[SimulationResult, Path]:
    """Simulate a results directory and write the output directory.

    Parameters
    ----------
    directory : path-like
        A walk or step directory of converged phases.
    out : path-like, optional
        Output directory (default ``<directory>-sim``).
    config_path : path-like, optional
        A gait TOML whose ``[simulation]`` table replaces the run's.
    feedforward_only : bool
    video : bool
        Render ``simulation.mp4`` and ``simulation.gif``.
    html : bool
        Write ``simulation.html``: the Meshcat page of the plan with the simulated robot
        over it (grey, translucent).
    say : callable, optional
        Progress lines (default: stderr).

    Returns
    -------
    (SimulationResult, pathlib.Path)

    Raises
    ------
    BipOptError
        A directory without a converged run, a bad configuration, an output directory
        that cannot be written: before any simulation.
    """
    say = say or (lambda s: print(s, file=sys.stderr, flush=True))
    res = load(directory)
    check_playable(res)
    cfg = run_config(res, config_path)
    settings = SimSettings.from_config(cfg)
    out = Path(out) if out is not None else default_out(directory)
    with StagedDirectory(out, what="simulation directory") as stage:
        bip = BipModel.for_config(cfg)
        sm = SimModel.build(bip, settings)
        result = simulate_results(sm, res.phases, feedforward_only=feedforward_only)
        for m in result.phases:
            drift = f", 0.05 rad off after {m['joint_drift_s']:.3f} s" if m["joint_drift_s"] else ""
            say(f"simulate {m['name']}: {m['simulated_s']:.3f} s, joint error {m['max_joint_error_deg']:.2f} deg, "
                f"hip {1e3 * m['max_hip_path_error_m']:.1f} mm, slip {1e3 * m['max_slip_all_m']:.2f} mm"
                f"{drift}{' FELL: ' + m['fell_reason'] if m['fell'] else ''}"
                f"{' (misses: ' + ', '.join(m['failed']) + ')' if m['failed'] else ''}")
        summary = {
            "success": result.success, "message": result.message, "mode": result.mode,
            "results_directory": str(Path(directory).resolve()), "run_id": res.summary.get("run_id"),
            "settings": dataclasses.asdict(settings), "criteria": CRITERIA if not feedforward_only else None,
            "phases": result.phases, "leg_swaps": result.swaps,
        }
        write_summary(stage.path / "simulation.json", summary)
        _write_traces(stage.path / "simulation.npz", result)
        from .figures import draw_all

        draw_all(result, settings, stage.path)
        if video:
            said = write_video(sm, result, stage.path / "simulation.mp4", stage.path / "simulation.gif")
            if said:
                say(said)
        if html:
            from ..viz.meshcat_view import view_results

            view_results(directory, static_html=stage.path / "simulation.html", simulated=(
                np.concatenate([tr.t for tr in result.traces]), np.vstack([tr.root for tr in result.traces]),
                np.vstack([tr.phi for tr in result.traces])))
        stage.commit()
    return result, out


def _write_traces(path: Path, result: SimulationResult) -> None:
    arrays = {}
    for tr in result.traces:
        for f in dataclasses.fields(tr):
            v = getattr(tr, f.name)
            if isinstance(v, np.ndarray):
                arrays[f"{tr.name}/{f.name}"] = v
            elif isinstance(v, dict):
                for c, a in v.items():
                    arrays[f"{tr.name}/{f.name}/{c}"] = a

    def write(fh):
        np.savez_compressed(fh, **arrays)

    atomic_write(path, write)


def write_video(sm: SimModel, result: SimulationResult, mp4: Path, gif: Path) -> str:
    """Render the simulated motion side-on; returns a message if the video was skipped."""
    try:  # MUJOCO_GL: bip_opt.sim sets egl unless the environment says otherwise
        import imageio_ffmpeg
        import mujoco

        width, height = VIDEO_SIZE
        renderer = mujoco.Renderer(sm.model, height, width)
    except Exception as exc:  # no EGL, no ffmpeg: the rest of the output stands
        return f"simulate: video skipped (offscreen rendering unavailable: {type(exc).__name__}: {exc})"
    try:
        d = mujoco.MjData(sm.model)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.distance, cam.azimuth, cam.elevation = 3.2, 90.0, -5.0
        frames = []
        t_next = result.traces[0].t[0]
        for tr in result.traces:
            for i, t in enumerate(tr.t):
                if t + 1e-12 < t_next:
                    continue
                t_next += 1.0 / VIDEO_FPS
                d.qpos[sm.root_qpos] = tr.root[i]
                d.qpos[sm.hinge_qpos] = tr.phi[i]
                mujoco.mj_forward(sm.model, d)
                cam.lookat[:] = [tr.hip[i][0], 0.0, 0.7]
                renderer.update_scene(d, cam)
                frames.append(renderer.render().copy())
        if not frames:
            return "simulate: video skipped (no frames)"
        if sm.bip.slope_rad:  # simulated in the ground's frame: turned into the world's, as the other views
            from PIL import Image

            deg = float(np.degrees(sm.bip.slope_rad))
            frames = [np.asarray(Image.fromarray(f).rotate(deg, resample=Image.BICUBIC)) for f in frames]

        tmp = mp4.with_name(f".{mp4.name}.tmp.mp4")
        writer = imageio_ffmpeg.write_frames(str(tmp), (width, height), fps=VIDEO_FPS, quality=7,
                                             macro_block_size=8, ffmpeg_log_level="error")
        writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(f))
        writer.close()
        os.replace(tmp, mp4)
        from PIL import Image

        imgs = [Image.fromarray(f).resize((width // 2, height // 2)) for f in frames[::GIF_EVERY]]
        buf = io.BytesIO()
        imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:],
                     duration=int(1000 * GIF_EVERY / VIDEO_FPS), loop=0)
        atomic_write(gif, lambda fh: fh.write(buf.getvalue()))
        # a still of the middle of the walk, for docs
        Image.fromarray(frames[len(frames) // 2]).save(mp4.with_name("still.png"))
    finally:
        renderer.close()
    return ""


__all__ = ["simulate_directory", "default_out", "write_video", "run_config"]
