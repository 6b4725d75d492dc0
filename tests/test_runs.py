"""Runs as a user drives them: interrupts, all-or-nothing results directories, the lock,
the run id, paths checked before solving, infeasible settings refused before solving.

Every case goes through the command line as a subprocess.  The interrupt tests start a
real ``bip-opt walk --jobs 2``, wait until both workers are solving, send the signal
a few seconds later and measure the time the command takes to exit.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from fake_results import make_fake_results
from helpers import children, sigint_as_in_a_terminal, still_running, wait_for

CLI = [sys.executable, "-m", "bip_opt.cli"]
EXIT_TIME_S = 2.0  # the bound: a command stops within 2 s of SIGINT or SIGTERM


def run(*args, timeout=120, **kw):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=timeout, **kw)


def timed(*args, **kw):
    t0 = time.perf_counter()
    out = run(*args, **kw)
    return out, time.perf_counter() - t0


def one_line_error(out, *needles):
    """Exit 2, a single stderr line that contains every needle, no traceback."""
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


def snapshot(root: Path) -> dict:
    """Every file and folder below ``root``: relative path -> (mode, bytes or None)."""
    snap = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        snap[str(p.relative_to(root))] = (st.st_mode, p.read_bytes() if p.is_file() else None)
    return snap


@contextlib.contextmanager
def running(*args):
    """``bip-opt *args`` started in its own session (a terminal's Ctrl-C reaches its whole
    process group, which os.killpg(p.pid, ...) imitates); killed with its group at the end."""
    p = subprocess.Popen(CLI + [str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True, preexec_fn=sigint_as_in_a_terminal)
    try:
        yield p
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def stop(p, send):
    """Send a signal by ``send()`` and wait: (stderr, seconds from the signal to the exit)."""
    t0 = time.perf_counter()
    send()
    _, err = p.communicate(timeout=30)
    return err, time.perf_counter() - t0


@pytest.fixture
def prior(tmp_path):
    """A results directory of an earlier run (fake results), and a snapshot of its parent."""
    out = make_fake_results(tmp_path / "res", n=10)
    return out, snapshot(tmp_path)


# --- interrupts ---------------------------------------------------------------------------
@pytest.mark.parametrize("sig,to_group", [(signal.SIGINT, True), (signal.SIGTERM, False)],
                         ids=["ctrl-c to the process group", "SIGTERM to bip-opt"])
def test_interrupted_walk_stops_at_once_and_leaves_the_results(tmp_path, prior, sig, to_group):
    out, before = prior
    with running("walk", "--jobs", "2", "--out", out) as p:
        workers = wait_for(lambda: len(children(p.pid)) == 2 and children(p.pid), 30, "two workers", p)
        time.sleep(3.0)  # both phases well into their solves
        assert len(still_running(workers)) == 2
        err, dt = stop(p, lambda: os.killpg(p.pid, sig) if to_group else p.send_signal(sig))
    print(f"{signal.Signals(sig).name}: exit {p.returncode} after {dt:.3f} s")
    assert p.returncode == 130, err
    assert dt <= EXIT_TIME_S, f"took {dt:.2f} s to exit"
    assert "interrupted" in err.strip().splitlines()[-1]
    assert still_running(workers) == [], "a worker process is left"
    assert snapshot(tmp_path) == before  # results byte for byte, no staging, no lock left


def test_interrupted_plot_leaves_the_plots_as_they_were(prior, tmp_path):
    out, before = prior
    with running("plot", out) as p:
        wait_for(lambda: list(out.glob(".plots.staging-*/torques.*")), 30, "the first plot", p)
        err, dt = stop(p, lambda: os.killpg(p.pid, signal.SIGINT))
    assert p.returncode == 130, err
    assert dt <= EXIT_TIME_S
    assert snapshot(tmp_path) == before  # no plots directory, no half of one


def test_live_viewer_exits_130_on_sigterm(prior):
    out, _ = prior
    with running("view", out) as p:
        line = p.stdout.readline()
        assert line.startswith("meshcat: http://"), line
        err, dt = stop(p, lambda: p.send_signal(signal.SIGTERM))
    assert p.returncode == 130, err
    assert dt <= EXIT_TIME_S


def test_an_error_in_one_worker_stops_the_others(tmp_path):
    """An exception in a phase (here a spec without a start state) ends the whole run at
    once, queued phases dropped, running workers terminated, nothing written."""
    code = textwrap.dedent(f"""
        import dataclasses, os, time
        from bip_opt.model import BipModel
        from bip_opt.gait.config import load_config
        from bip_opt.gait.sequence import run, walk_specs
        bip = BipModel(); cfg = load_config()
        specs = walk_specs(bip, cfg)
        specs[1] = dataclasses.replace(specs[1], start=None)
        t0 = time.perf_counter()
        try:
            run(specs, bip, cfg, {str(tmp_path / 'res')!r}, workers=2)
        except RuntimeError as exc:
            print("raised", round(time.perf_counter() - t0, 2), str(exc).splitlines()[0])
        print("children", open(f"/proc/{{os.getpid()}}/task/{{os.getpid()}}/children").read().split())
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    lines = dict(line.split(" ", 1) for line in r.stdout.strip().splitlines())
    assert "raised" in lines, r.stdout + r.stderr
    seconds, message = lines["raised"].split(" ", 1)
    assert float(seconds) < 10.0  # start_ssp alone takes about a minute and a half
    assert "cyclic_dsp" in message and "AttributeError" in message
    assert lines["children"] == "[]"
    assert sorted(os.listdir(tmp_path)) == []  # no results, no staging, no lock


# --- one writer per results directory, and the run id --------------------------------------
def test_second_run_into_the_same_out_refuses_at_once(prior, tmp_path):
    out, before = prior
    with running("walk", "--jobs", "1", "--out", out) as first:
        wait_for(lambda: (tmp_path / ".res.lock").exists(), 30, "the lock of the first run", first)
        second, dt = timed("step", "--out", out)
        stop(first, lambda: first.send_signal(signal.SIGINT))
    line = one_line_error(second, out, f"pid {first.pid}", "another run")
    assert dt < 5.0, line  # refused before any solving (a second of it is Python's start)
    assert first.returncode == 130
    assert snapshot(tmp_path) == before


def test_a_phase_file_of_another_run_is_an_error(tmp_path):
    a = make_fake_results(tmp_path / "a", n=10)
    b = make_fake_results(tmp_path / "b", n=10)
    shutil.copy(b / "cyclic_dsp.npz", a / "cyclic_dsp.npz")
    one_line_error(run("plot", a, "--no-gif", "--formats", "png"), a / "cyclic_dsp.npz", "another run")
    one_line_error(run("view", a, "--static-html", tmp_path / "a.html"), a / "cyclic_dsp.npz", "another run")
    assert not (a / "plots").exists() and not (tmp_path / "a.html").exists()


@pytest.mark.parametrize("damage", ["truncated", "not a zip"])
def test_a_corrupt_phase_file_is_named(tmp_path, damage):
    d = make_fake_results(tmp_path / "res", n=10)
    f = d / "cyclic_ssp.npz"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2] if damage == "truncated" else b"\x80\x04 not a zip file")
    for cmd in (["plot", d], ["view", d, "--static-html", tmp_path / "a.html"]):
        line = one_line_error(run(*cmd), f)
        assert "pickle" not in line


# --- paths checked before any solving -------------------------------------------------------
@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("a regular file\n")
    return f


@pytest.mark.parametrize("case", ["walk --out", "walk --html", "step --out", "plot --out", "view --static-html"])
def test_a_path_under_a_regular_file_is_refused_before_any_work(tmp_path, a_file, case):
    d = make_fake_results(tmp_path / "res", n=10)
    bad = a_file / "sub" / "x"
    args = {
        "walk --out": ["walk", "--out", bad],
        "walk --html": ["walk", "--out", tmp_path / "new", "--html", bad],
        "step --out": ["step", "--out", bad],
        "plot --out": ["plot", d, "--out", bad],
        "view --static-html": ["view", d, "--static-html", bad],
    }[case]
    before = snapshot(tmp_path)
    out, dt = timed(*args)
    one_line_error(out, bad, f"{a_file} is not a directory")
    assert dt < 5.0  # walk/step: before any solving
    assert snapshot(tmp_path) == before


@pytest.mark.skipif(os.geteuid() == 0, reason="running as root: a read-only mode does not stop root's writes")
def test_a_read_only_folder_is_refused_before_solving(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        out, dt = timed("walk", "--out", ro / "res")
    finally:
        ro.chmod(0o755)
    one_line_error(out, ro / "res", "Permission denied")
    assert dt < 5.0


def test_an_out_folder_not_written_by_bip_opt_is_not_replaced(tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "notes.txt").write_text("keep me\n")
    one_line_error(run("walk", "--out", d), d, "not written by bip-opt")
    assert [p.name for p in d.iterdir()] == ["notes.txt"]


# --- infeasible settings refused before any solving ----------------------------------------
def test_a_10_Nm_torque_limit_fails_fast_naming_posture_joint_and_torque(tmp_path, bip):
    from bip_opt.gait.config import load_config
    from bip_opt.gait.transitions import standing_state, static_torques

    cfg = tmp_path / "weak.toml"
    cfg.write_text("[limits]\ntorque_Nm = 10.0\n")
    out, dt = timed("walk", "--config", cfg, "--out", tmp_path / "res")
    print(f"10 N·m limit refused in {dt:.2f} s")
    tau = np.abs(static_torques(bip, standing_state(bip, load_config(), "start")))  # the walk's first posture
    joint = bip.ssp.joint_names[int(tau.argmax())]
    one_line_error(out, "limits.torque_Nm", "start posture", joint, f"{tau.max():.1f} N·m")
    assert dt < 5.0  # before any solving (a solve takes tens of seconds; a second or two is Python's start)
    assert not (tmp_path / "res").exists()


def test_nan_clearance_is_refused_by_the_command(tmp_path):
    cfg = tmp_path / "nan.toml"
    cfg.write_text("[clearance]\nheight_m = nan\n")
    one_line_error(run("walk", "--config", cfg, "--out", tmp_path / "res"), "clearance.height_m", "finite")
    assert not (tmp_path / "res").exists()


# --- the files written ----------------------------------------------------------------------
@pytest.mark.parametrize("umask,file_mode,dir_mode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700)],
                         ids=["umask 022", "umask 077"])
def test_result_files_have_the_mode_of_the_umask(tmp_path, umask, file_mode, dir_mode):
    """summary.json, the phase files and the plots: the mode a new file gets (0644 under the
    usual umask), not the 0600 of their temporary files; the directory likewise."""
    code = textwrap.dedent(f"""
        import os
        os.umask({umask:#o})
        from fake_results import make_fake_results
        from bip_opt.io import StagedDirectory
        from bip_opt.viz import plot_results
        with StagedDirectory({str(tmp_path / 'res')!r}) as stage:
            make_fake_results(stage.path, n=10)
            stage.commit()
        plot_results(stage.target, formats=("png",), gif=False)
    """)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).parent))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr
    res = tmp_path / "res"
    files = [res / "summary.json", res / "cyclic_ssp.npz", res / "cyclic_dsp.npz", res / "plots" / "torques.png"]
    assert {str(f.relative_to(res)): f.stat().st_mode & 0o777 for f in files} == \
        {str(f.relative_to(res)): file_mode for f in files}
    assert (res.stat().st_mode & 0o777, (res / "plots").stat().st_mode & 0o777) == (dir_mode, dir_mode)


def test_phase_jobs_start_the_longest_first_and_run_meanwhile_once():
    """bip_opt.jobs.run_jobs on two workers in the phase solves' order
    (sequence.expected_longest_first), the solves replaced by sleeps: results in the jobs'
    order; the double supports start first, the error-controlled ones before the
    fixed-mesh ones; ``meanwhile`` runs once, in this process, while a worker is still
    solving; in one process it runs before the solves."""
    import types

    from bip_opt.gait import sequence
    from bip_opt.jobs import run_jobs

    def fake_solve(job, say):
        spec = job[1]
        started = time.time()
        time.sleep({"dsp_refined": 1.2, "dsp_fixed": 1.0, "ssp_refined": 0.8, "ssp_fixed": 0.2}[spec.name])
        return {"name": spec.name, "started": started, "finished": time.time()}, {}

    solve_jobs = lambda jobs, workers, **kw: run_jobs(fake_solve, jobs, workers,  # noqa: E731
                                                      order=sequence.expected_longest_first, **kw)
    spec = lambda kind, name: types.SimpleNamespace(kind=kind, name=name)  # noqa: E731
    jobs = [(None, spec("ssp", "ssp_fixed"), {"error_control": False}),
            (None, spec("dsp", "dsp_fixed"), {"error_control": False}),
            (None, spec("ssp", "ssp_refined"), {"error_control": True}),
            (None, spec("dsp", "dsp_refined"), None)]
    calls = []
    out = solve_jobs(jobs, workers=2, meanwhile=lambda: calls.append((time.time(), os.getpid())))
    entries = [e for e, _ in out]
    assert [e["name"] for e in entries] == ["ssp_fixed", "dsp_fixed", "ssp_refined", "dsp_refined"]
    order = [e["name"] for e in sorted(entries, key=lambda e: e["started"])]
    # the two double supports together, then the single supports as the workers free up
    assert set(order[:2]) == {"dsp_refined", "dsp_fixed"} and order[2:] == ["ssp_refined", "ssp_fixed"]
    assert len(calls) == 1 and calls[0][1] == os.getpid()
    # called once nothing is left to start, while the last solves still run
    assert max(e["started"] for e in entries) <= calls[0][0] < max(e["finished"] for e in entries)
    calls.clear()
    out = solve_jobs(jobs[:2], workers=1, meanwhile=lambda: calls.append(time.time()))
    assert len(calls) == 1 and calls[0] < min(e["started"] for e, _ in out)


def test_spare_jobs_fill_idle_workers_and_stop_with_the_batch(tmp_path):
    """bip_opt.jobs.run_jobs(spare=SpareJobs(make, done)) on two workers, the solves
    replaced by sleeps: ``make`` is called once, after ``meanwhile``, once a worker is idle; the
    spare jobs run shortest first on that worker, those finished before the batch's own
    jobs reach ``done`` (an error in one is dropped), the one still running is stopped
    with the batch: the batch does not wait for it and leaves no process behind."""
    import types

    from bip_opt.gait import sequence
    from bip_opt.jobs import SpareJobs, run_jobs

    naps = {"main_dsp": 1.5, "main_ssp": 0.2, "spare_ssp_fixed": 0.3, "spare_error": 0.1, "spare_dsp": 30.0}

    def fake_solve(job, say):
        spec = job[1]
        started = time.time()
        (tmp_path / spec.name).write_text(str(os.getpid()))
        time.sleep(naps[spec.name])
        if spec.name == "spare_error":
            raise RuntimeError("a spare job's error")
        return {"name": spec.name, "started": started, "finished": time.time()}, {}

    spec = lambda kind, name: types.SimpleNamespace(kind=kind, name=name)  # noqa: E731
    jobs = [(None, spec("ssp", "main_ssp"), None), (None, spec("dsp", "main_dsp"), None)]
    spares = [(None, spec("dsp", "spare_dsp"), None),
              (None, spec("ssp", "spare_ssp_fixed"), {"error_control": False}),
              (None, spec("ssp", "spare_error"), {"error_control": False})]
    calls, done = [], {}

    def make():
        calls.append(("make", time.time()))
        return spares

    t0 = time.time()
    out = run_jobs(fake_solve, jobs, 2, order=sequence.expected_longest_first,
                   meanwhile=lambda: calls.append(("meanwhile", time.time())),
                   spare=SpareJobs(make, lambda k, r: done.update({k: r})))
    elapsed = time.time() - t0
    assert [e["name"] for e, _ in out] == ["main_ssp", "main_dsp"]
    assert [c[0] for c in calls] == ["meanwhile", "make"]
    main_ssp, main_dsp = (e for e, _ in out)
    assert main_ssp["finished"] <= calls[1][1] < main_dsp["finished"]  # once a worker was idle
    assert list(done) == [1]  # the short one; the error dropped; the long one stopped
    assert done[1][0]["started"] >= main_ssp["finished"] and done[1][0]["finished"] <= main_dsp["finished"]
    assert elapsed < 5.0, elapsed  # not the 30 s of the spare still running
    from helpers import start_time

    assert start_time(int((tmp_path / "spare_dsp").read_text())) is None  # stopped and reaped
