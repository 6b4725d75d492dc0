"""Plots and meshcat viewer on a fake results directory (tests/fake_results.py)."""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import urllib.request

import numpy as np
import pytest

from bip_opt.errors import BipOptError

from fake_results import make_fake_results  # tests/ is on pytest's pythonpath
from helpers import sigint_as_in_a_terminal
from matplotlib import image as mpimg

STANCE_RGB = np.array([0.2, 0.4, 0.8])  # URDF materials of L1-L3 and L4-L6
SWING_RGB = np.array([0.9, 0.5, 0.1])


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    return make_fake_results(tmp_path_factory.mktemp("results"), n=30)


@pytest.fixture(scope="module")
def plotted(results):
    from bip_opt.viz import plot_results

    return plot_results(results)


def _find_chromium():
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None


# --- plots -------------------------------------------------------------------------------
def _screenshot(chromium, html, tmp_path):
    """A headless-Chromium screenshot (800 x 600) of a static Meshcat page."""
    shot = tmp_path / "shot.png"
    cmd = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}", "--window-size=800,600",
           f"--screenshot={shot}", "--virtual-time-budget=5000", html.resolve().as_uri()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert shot.exists(), f"no screenshot; chromium said: {r.stderr[-2000:]}"
    return shot


def test_plot_files_written(results, plotted):
    out = results / "plots"
    names = {p.name for p in plotted}
    expected = {f"{stem}.{ext}" for stem in ("torques", "contact_forces", "joint_velocities",
                                             "stick_cyclic_ssp", "stick_cyclic_dsp", "stick_sequence")
                for ext in ("png", "svg")} | {"stick.gif"}
    assert names == expected
    for p in plotted:
        assert p.parent == out and p.stat().st_size > 1000, p
    assert not list(out.glob(".*.tmp")), "temporary files left behind"
    svg = (out / "torques.svg").read_text()
    for label in ("T21", "T56", "N·m", "time (s)"):
        assert label in svg


def test_png_sizes_and_not_blank(results, plotted):
    for p in (x for x in plotted if x.suffix == ".png"):
        img = mpimg.imread(p)
        h, w = img.shape[:2]
        assert 300 <= h <= 2000 and 300 <= w <= 2500, (p.name, img.shape)
    img = mpimg.imread(results / "plots" / "torques.png")[:, :, :3]
    non_white = (img < 0.9).any(axis=2)
    assert non_white.mean() > 0.02, "torque chart looks blank"
    assert img.std() > 0.05
    # the six curves use six distinct colours
    colours = {tuple(c) for c in np.round(img.reshape(-1, 3) * 8).astype(int)}
    assert len(colours) > 10


def test_gif_is_small_animation(results, plotted):
    from PIL import Image, ImageSequence

    with Image.open(results / "plots" / "stick.gif") as gif:
        frames = np.array([np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(gif)])
    assert 10 <= frames.shape[0] <= 60
    assert frames.shape[1] <= 400 and frames.shape[2] <= 400
    assert np.abs(frames[0].astype(float) - frames[-1].astype(float)).mean() > 0.5, "frames do not move"


def test_plot_missing_directory(tmp_path):
    from bip_opt.viz import plot_results

    missing = tmp_path / "nope"
    with pytest.raises(BipOptError, match="nope"):
        plot_results(missing)
    assert not missing.exists()


def test_plot_bad_directory(tmp_path):
    from bip_opt.viz import plot_results

    (tmp_path / "summary.json").write_text('{"sequence": ["x"]}')
    with pytest.raises(BipOptError, match="x.npz"):
        plot_results(tmp_path)
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(BipOptError, match="cannot read"):
        plot_results(tmp_path)


def test_plot_bad_format(results):
    from bip_opt.viz import plot_results

    with pytest.raises(BipOptError, match="jpeg2"):
        plot_results(results, out_dir=results / "other", formats=("jpeg2",))


# --- meshcat -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def html(results, tmp_path_factory):
    from bip_opt.viz import view_results

    out = tmp_path_factory.mktemp("html") / "a.html"
    assert view_results(results, static_html=out) == out
    return out


def test_static_html_self_contained(html):
    text = html.read_text()
    assert html.stat().st_size > 500_000  # meshcat's main.min.js alone is ~850 kB
    assert "MeshCat.Viewer" in text and "<script>" in text
    assert not list(html.parent.glob(".*.tmp"))


def test_static_html_leaves_no_server(results, tmp_path):
    from bip_opt.viz.meshcat_view import build_animation

    anim = build_animation(results, fps=25)
    proc = anim.vis.window.server_proc
    assert anim.n_frames == int(anim.duration * 25 + 1e-9) + 1
    anim.stop_server()
    assert proc.poll() is not None


def test_screenshot_shows_robot(html, tmp_path):
    chromium = _find_chromium()
    if chromium is None:
        pytest.skip("chromium not installed (apt-get install chromium) - cannot render the static HTML")
    shot = _screenshot(chromium, html, tmp_path)
    img = mpimg.imread(shot)[:, :, :3]
    assert img.shape[:2] == (600, 800)
    flat = img.reshape(-1, 3)
    # robot's link colours (shading changes them somewhat: Lambert material, one light)
    for rgb, what in ((STANCE_RGB, "stance leg (blue)"), (SWING_RGB, "swing leg (orange)")):
        hue = flat / np.maximum(flat.max(axis=1, keepdims=True), 1e-6)
        ref = rgb / rgb.max()
        close = (np.abs(hue - ref).max(axis=1) < 0.12) & (flat.max(axis=1) > 0.3)
        assert close.sum() > 200, f"{what} not visible in the screenshot ({close.sum()} pixels)"
    assert len({tuple(c) for c in np.round(flat * 32).astype(int)}) > 50


def test_live_viewer_stops_its_server_on_ctrl_c(results):
    code = textwrap.dedent(f"""
        from bip_opt.viz import view_results
        view_results({str(results)!r})
        print("returned", flush=True)
    """)
    p = subprocess.Popen([sys.executable, "-u", "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, preexec_fn=sigint_as_in_a_terminal)
    try:
        line = p.stdout.readline()
        assert line.startswith("meshcat: http://"), line + p.stderr.read()
        url = line.split()[1]
        assert urllib.request.urlopen(url, timeout=5).status == 200
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
        assert p.returncode == 0, err
        assert "returned" in out
        with pytest.raises(OSError):
            urllib.request.urlopen(url, timeout=2)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_view_missing_directory_starts_no_server(tmp_path):
    from bip_opt.viz import view_results

    with pytest.raises(BipOptError, match="nope"):
        view_results(tmp_path / "nope", static_html=tmp_path / "a.html")
    assert not (tmp_path / "a.html").exists()
    with pytest.raises(BipOptError, match="is a directory"):
        view_results(tmp_path, static_html=tmp_path)


# --- a run with a phase that did not converge says so -------------------------------------
@pytest.fixture(scope="module")
def failed(tmp_path_factory):
    return make_fake_results(tmp_path_factory.mktemp("failed"), n=20, not_converged=["cyclic_ssp"])


def test_plots_of_a_non_converged_phase_say_so(failed):
    from bip_opt.viz import plot_results

    out = failed / "plots"
    plot_results(failed, formats=("svg",), gif=False)
    mark = "NOT CONVERGED"
    assert mark in (out / "stick_cyclic_ssp.svg").read_text()
    assert mark not in (out / "stick_cyclic_dsp.svg").read_text()
    for name in ("torques", "contact_forces", "joint_velocities", "stick_sequence"):
        assert f"{mark}: cyclic_ssp" in (out / f"{name}.svg").read_text(), name


def test_plots_of_a_converged_run_are_not_marked(results, plotted):
    for p in (x for x in plotted if x.suffix == ".svg"):
        assert "NOT CONVERGED" not in p.read_text(), p.name


def test_meshcat_page_of_a_non_converged_run_says_so(failed, html, tmp_path):
    import json

    from bip_opt.viz import view_results

    page = view_results(failed, static_html=tmp_path / "failed.html").read_text()
    assert 'id="bip-opt-not-converged"' in page and "NOT CONVERGED: cyclic_ssp" in page
    run_id = json.loads((failed / "summary.json").read_text())["run_id"]
    assert f'<meta name="bip-opt-run-id" content="{run_id}">' in page
    assert "NOT CONVERGED" not in html.read_text()  # the converged run's page


def test_a_phase_written_from_the_direct_nlp_says_so_in_its_figures_and_page(tmp_path):
    """A phase whose motion is the direct NLP's (its indirect stage failed): the figures
    and the Meshcat page say so beside NOT CONVERGED."""
    from bip_opt.viz import plot_results, view_results

    d = make_fake_results(tmp_path / "direct", n=20, not_converged=["cyclic_dsp"],
                          solution={"cyclic_dsp": "direct NLP"})
    plot_results(d, formats=("svg",), gif=False)
    assert "NOT CONVERGED (direct NLP)" in (d / "plots" / "stick_cyclic_dsp.svg").read_text()
    assert "NOT CONVERGED: cyclic_dsp (direct NLP: cyclic_dsp)" in (d / "plots" / "torques.svg").read_text()
    assert "direct NLP" not in (d / "plots" / "stick_cyclic_ssp.svg").read_text()
    page = view_results(d, static_html=tmp_path / "direct.html").read_text()
    assert "cyclic_dsp: the direct NLP&#x27;s motion, not the maximum principle&#x27;s" in page


_SIGNAL_IN_SERVER_CALLS = textwrap.dedent("""
    import os, signal, subprocess, sys, threading, time
    from bip_opt.viz.meshcat_view import MeshcatAnimation, _block_until_interrupted

    class SlowProc:
        # a server process whose poll and wait take 50 ms each, and record an exception
        # raised inside them (CPython's Popen holds its waitpid lock there)
        returncode = None
        def __init__(self):
            self.inside, self.terminated = [], False
        def _slow(self, name):
            try:
                time.sleep(0.05)
            except BaseException as exc:
                self.inside.append(f"{name}: {type(exc).__name__}")
                raise
        def poll(self):
            self._slow("poll")
            return 0 if self.terminated else None
        def wait(self, timeout=None):
            self._slow("wait")
            return 0
        def terminate(self):
            self.terminated = True

    def signal_in(seconds, signum):
        threading.Timer(seconds, os.kill, (os.getpid(), signum)).start()

    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    proc = SlowProc()
    signal_in(0.3, signal.SIGTERM)
    t0 = time.perf_counter()
    _block_until_interrupted(proc)
    waited = time.perf_counter() - t0
    # a second signal while the server is stopped: raised after it, not inside its calls
    signal_in(0.02, signal.SIGINT)
    window = type("W", (), {"server_proc": proc})()
    try:
        MeshcatAnimation(type("V", (), {"window": window})(), None, 1.0, 0, 0.0, True).stop_server()
        after = "returned"
    except KeyboardInterrupt:
        after = "KeyboardInterrupt"
    left = {s: signal.getsignal(s) is h for s, h in handlers.items()}
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    print(proc.inside, proc.terminated, after, all(left.values()), sorted(blocked), round(waited, 2))
""")


def test_a_stop_signal_never_lands_inside_the_server_process_calls():
    """Regression (CI, about 1 run in 20 under load): SIGTERM raised KeyboardInterrupt inside
    ``Popen.wait``, the Popen's waitpid lock stayed held and the cleanup's ``wait()`` hung.
    Now the signals are only recorded while the server is waited for and stopped.  A stand-in
    server makes both calls slow, so the old code's exception fell inside them in every run."""
    out = subprocess.run([sys.executable, "-c", _SIGNAL_IN_SERVER_CALLS], capture_output=True, text=True,
                         timeout=60, preexec_fn=sigint_as_in_a_terminal)
    assert out.returncode == 0, out.stderr
    stopped, last = out.stdout.strip().splitlines()
    assert stopped == "meshcat: stopped", out.stdout
    inside, terminated, after, restored, blocked, waited = last.rsplit(" ", 5)
    assert inside == "[]" and terminated == "True", out.stdout  # no exception inside poll/wait
    assert after == "KeyboardInterrupt", out.stdout  # the second signal is not lost
    assert restored == "True" and blocked == "[]", out.stdout  # handlers and mask as before
    assert float(waited) < 1.0, out.stdout  # the first signal ended the wait at once


def test_screenshot_shows_a_stair_and_an_obstacle(tmp_path):
    """The Meshcat page of a results directory whose single support lists a box obstacle and a
    stair's edge (fake motion, tests/fake_results.py): the box (OBSTACLE_COLOR) and the raised
    tread (STAIR_COLOR) are visible in a headless-Chromium screenshot, beside the robot."""
    import json

    from bip_opt.terrain import Zone
    from bip_opt.viz import view_results
    from bip_opt.viz.meshcat_view import OBSTACLE_COLOR, STAIR_COLOR

    chromium = _find_chromium()
    if chromium is None:
        pytest.skip("chromium not installed (apt-get install chromium) - cannot render the static HTML")
    d = make_fake_results(tmp_path / "res", n=20)
    summary = json.loads((d / "summary.json").read_text())
    box = Zone("box", -0.35, -0.2, 0.12, 0.02, corners=True, label="obstacle[0]")
    ledge = Zone("ledge", 0.7, 0.7, 0.0, 0.02, corners=True, label="stair edge", y0=0.0, y1=0.12)
    summary["phases"][0]["obstacles"] = [{"zone": box.to_dict()}, {"zone": ledge.to_dict()}]
    (d / "summary.json").write_text(json.dumps(summary))
    html = tmp_path / "a.html"
    view_results(d, static_html=html)
    shot = _screenshot(chromium, html, tmp_path)
    flat = mpimg.imread(shot)[:, :, :3].reshape(-1, 3)
    for color, what in ((OBSTACLE_COLOR, "the obstacle"), (STAIR_COLOR, "the stair")):
        rgb = np.array([(color >> 16) & 255, (color >> 8) & 255, color & 255]) / 255.0
        hue = flat / np.maximum(flat.max(axis=1, keepdims=True), 1e-6)
        ref = rgb / rgb.max()
        # its hue and a brightness within 0.1 of its own (Lambert shading): measured, 4007 pixels
        # of the box and 18671 of the tread here, 52 and 0 on the same page without them
        close = (np.abs(hue - ref).max(axis=1) < 0.05) & (np.abs(flat.max(axis=1) - rgb.max()) < 0.1)
        assert close.sum() > 1000, f"{what} not visible in the screenshot ({close.sum()} pixels)"


def _ground_top_rows(chromium, tmp_path, slope_deg):
    """Per screenshot column, the topmost row of the ground's grey (GROUND_COLOR, Lambert
    shading within 0.12) in the Meshcat page of fake results on a ground of ``slope_deg``."""
    import json

    from bip_opt.viz import view_results
    from bip_opt.viz.meshcat_view import GROUND_COLOR

    d = make_fake_results(tmp_path / f"res{slope_deg:g}", n=20)
    summary = json.loads((d / "summary.json").read_text())
    summary["config"]["gait"]["slope_deg"] = slope_deg
    (d / "summary.json").write_text(json.dumps(summary))
    html = tmp_path / f"s{slope_deg:g}.html"
    view_results(d, static_html=html)
    img = mpimg.imread(_screenshot(chromium, html, tmp_path))[:, :, :3]
    grey = ((GROUND_COLOR >> 16) & 255) / 255.0
    spread = img.max(axis=2) - img.min(axis=2)
    ground = (spread < 0.02) & (np.abs(img.mean(axis=2) - grey) < 0.12)
    return [int(np.argmax(ground[:, c])) if ground[:, c].any() else None for c in range(img.shape[1])]


def test_the_meshcat_scene_is_turned_by_the_slope(tmp_path):
    """On a 10 degree slope the scene (robot, ground, forces: drawn in the ground's frame) is
    turned into the world's: the ground's far edge rises to the right in the screenshot, by
    about tan(10 deg) of the width, where on level ground it is flat."""
    chromium = _find_chromium()
    if chromium is None:
        pytest.skip("chromium not installed (apt-get install chromium) - cannot render the static HTML")
    for slope, sign in ((0.0, 0), (10.0, 1)):
        rows = _ground_top_rows(chromium, tmp_path, slope)
        left, right = rows[250], rows[550]  # 300 px apart, both columns inside the ground's far edge
        assert left is not None and right is not None, (slope, left, right)
        rise = left - right  # rows count downwards
        if sign == 0:
            assert abs(rise) <= 3, rise
        else:
            assert rise > 0.5 * 300 * math.tan(math.radians(slope)), rise


def test_the_stick_diagram_is_turned_by_the_slope(tmp_path):
    """The stick diagram of a walk on a 10 degree slope shows the world: its ground line, drawn
    in the ground's frame, rises at 10 degrees on the (equal-aspect) axes; level: flat."""
    import json

    from bip_opt.model import BipModel
    from bip_opt.viz.plots import _stick_figure
    from bip_opt.viz.results import load

    for slope in (0.0, 10.0):
        d = make_fake_results(tmp_path / f"res{slope:g}", n=20)
        summary = json.loads((d / "summary.json").read_text())
        summary["config"]["gait"]["slope_deg"] = slope
        (d / "summary.json").write_text(json.dumps(summary))
        res = load(d)
        fig = _stick_figure(res, BipModel(), res.phases, 8, "t")
        ax = fig.axes[0]
        ground = [ln for ln in ax.lines if ln.get_linewidth() == 1.5 and ln.get_color() == "k"]
        assert len(ground) == 1
        # the line's ends in data coordinates of the axes, after its transform (the turn)
        ends = ax.transData.inverted().transform(ground[0].get_transform().transform(ground[0].get_xydata()))
        (x0, y0), (x1, y1) = ends[0], ends[-1]
        assert math.degrees(math.atan2(y1 - y0, x1 - x0)) == pytest.approx(slope, abs=1e-9)
        assert ("slope" in ax.get_title()) == (slope != 0.0)
