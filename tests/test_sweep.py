"""Gait maps (`bip-opt sweep`): grid parsing and bad input, the sweep directory, the choice
of neighbours, and real sweeps on Dask clusters.

The solving tests use a short mesh and a coarse defect (``solver.nodes = 11``, ``solver.tol = 3e-2``: one
point then solves in half the time; they test the sweep machinery, not accuracy), most of them
with the direct NLP's start (``solver.direct = "nlp"``, faster again), and grids of at most 2 x 2:
  * a 2 x 2 sweep on a LocalCluster of two worker processes, checked row by row against
    solving the same points one by one in this process;
  * a sweep killed (SIGKILL) after its first point and re-run: nothing recomputed, the
    infeasible points recorded, the remaining point solved from its neighbour's file;
  * Ctrl-C (SIGINT to the process group, as a terminal sends it) while both workers solve;
  * a sweep on an external scheduler and worker started here, stopped by their pids.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bip_opt import cli
from bip_opt.errors import ConfigError, ParameterError
from bip_opt.gait.config import load_config
from bip_opt.gait.report import analyse
from bip_opt.gait.sequence import cyclic_step_specs
from bip_opt.gait.sweep import (
    CSV_COLUMNS, NEIGHBOUR_RADIUS, Point, SweepGrid, Planner, build_point, format_csv, load_sweep_file,
    parse_axis, read_csv, solve_from_neighbour, user_settings,
)  # fmt: skip
from bip_opt.gait.sweep.store import seed_from_arrays
from bip_opt.io import read_results
from helpers import descendants, sigint_as_in_a_terminal, start_time, still_running, wait_for

CLI = [sys.executable, "-m", "bip_opt.cli"]
SHORT_TOL = 3.0e-2
SHORT = f"[solver]\nnodes = 11\ntol = {SHORT_TOL!r}\n"  # a short mesh, a coarse defect: the sweep machinery, not accuracy
#: the same with the direct NLP's start (2.4 times faster on a cyclic step: 5.6-6.2 s against 13.2-15.2 s):
#: for the sweeps whose points need not take long (the worker-kill test needs a point that does)
SHORT_NLP = SHORT + 'direct = "nlp"\n'


def run(*args, timeout=300, **kw):
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, **kw)


@pytest.fixture
def short_config(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(SHORT)
    return path


@pytest.fixture
def nlp_config(tmp_path):
    path = tmp_path / "short_nlp.toml"
    path.write_text(SHORT_NLP)
    return path


def one_line_error(code, err, *needles):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])


def in_process(capsys, *args):
    code = cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def solved_rows(path):
    return [r for r in read_csv(path) if r["status"] not in ("infeasible",)] if Path(path).exists() else []


# --------------------------------------------------------------------------------------
# grid and bad input (no solving)
# --------------------------------------------------------------------------------------
def test_parse_axis_forms():
    assert parse_axis("0.5:1.0:6", "speed_m_s") == (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    assert parse_axis("0.75", "speed_m_s") == (0.75,)
    assert parse_axis("0.5, 0.4,0.5", "step_length_m") == (0.4, 0.5)  # sorted, distinct
    assert parse_axis("0.4:0.6:5", "step_length_m")[2] == 0.5  # rounded to 1e-9: stable ids


@pytest.mark.parametrize("text,axis,needle", [
    ("0.5:1.0:0", "speed_m_s", "COUNT must be an integer >= 1"),
    ("0.5:1.0", "speed_m_s", "START:STOP:COUNT"),
    ("0.5:1.0:x", "speed_m_s", "START:STOP:COUNT"),
    ("-0.5", "speed_m_s", "must be > 0"),
    ("0,0.5", "step_length_m", "must be > 0"),
    ("0.25,1.0", "dsp_fraction", "must lie in (0, 1)"),
    ("nan", "speed_m_s", "finite"),
])
def test_parse_axis_errors_name_key_value_limit(text, axis, needle):
    with pytest.raises(ConfigError) as e:
        parse_axis(text, axis, "--opt")
    assert e.value.key == "--opt" and e.value.value == text and needle in str(e.value)


def test_sweep_file(tmp_path):
    f = tmp_path / "grid.toml"
    f.write_text('[sweep]\nspeed_m_s = "0.5:0.7:3"\nstep_length_m = [0.5, 0.4]\ndsp_fraction = 0.2\n')
    assert load_sweep_file(f) == {"speed_m_s": (0.5, 0.6, 0.7), "step_length_m": (0.4, 0.5), "dsp_fraction": (0.2,)}
    f.write_text("[sweep]\nspeed = 0.5\n")
    with pytest.raises(ConfigError, match="sweep.speed.*unknown key"):
        load_sweep_file(f)
    f.write_text("[sweep]\nspeed_m_s = 0.5\n[gait]\nstep_length_m = 0.5\n")
    with pytest.raises(ParameterError, match="sweep_file = .*nothing else.*gait settings go in the configuration"):
        load_sweep_file(f)
    f.write_text("[sweep]\nstep_length_m = true\n")
    with pytest.raises(ConfigError, match="sweep.step_length_m"):
        load_sweep_file(f)


@pytest.mark.parametrize("args,needles", [
    (["--speed", "0.5:1.0:0"], ["--speed", "0.5:1.0:0", "COUNT"]),
    (["--step-length", "-0.4"], ["--step-length", "must be > 0"]),
    (["--workers", "0"], ["--workers", ">= 1"]),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], ["--workers", "--scheduler"]),
    (["--sweep", "missing.toml"], ["--sweep", "missing.toml", "file not found"]),
    (["--config", "missing.toml"], ["--config", "missing.toml", "file not found"]),
])
def test_bad_input_exit_2_before_anything(capsys, tmp_path, args, needles):
    out = tmp_path / "res"
    code, _, err = in_process(capsys, "sweep", "--out", out, *args)
    one_line_error(code, err, *needles)
    assert not out.exists()


def test_unreachable_scheduler_exit_2_nothing_written(capsys, tmp_path, short_config):
    out = tmp_path / "res"
    code, _, err = in_process(capsys, "sweep", "--config", short_config, "--scheduler", "tcp://127.0.0.1:9",
                              "--connect-timeout", "1", "--out", out)
    one_line_error(code, err, "cannot connect", "tcp://127.0.0.1:9")
    assert sorted(os.listdir(tmp_path)) == ["short.toml"]  # no directory, no lock


def test_infeasible_points_recorded_with_reason_and_config_change_refused(capsys, tmp_path, short_config):
    """Every point out of the swing leg's reach: rows with the reason, no cluster needed;
    then the same directory with another configuration is refused, naming the key."""
    out = tmp_path / "res"
    code, stdout, err = in_process(capsys, "sweep", "--config", short_config, "--speed", "0.7,0.8",
                                   "--step-length", "0.58,0.6", "--out", out, "--quiet")
    assert code == 0, err
    rows = read_csv(out / "sweep.csv")
    assert [r["status"] for r in rows] == ["infeasible"] * 4
    for r in rows:
        assert "gait.step_length_m" in r["message"] and "unreachable" in r["message"], r["message"]
        assert r["converged"] is False and r["step_energy_J"] is None
    assert "4 infeasible" in stdout
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["configuration"]["solver"]["nodes"] == 11
    assert manifest["configuration"]["toe_off"]["hip_x_m"] == "auto"  # the user's settings, not the numbers
    before = (out / "sweep.csv").read_bytes()
    other = tmp_path / "other.toml"
    other.write_text("[solver]\nnodes = 31\n")
    code, _, err = in_process(capsys, "sweep", "--config", other, "--speed", "0.7,0.8", "--step-length", "0.6",
                              "--out", out)
    one_line_error(code, err, "another configuration", "solver.nodes: 11 in the directory, 31 now")
    assert (out / "sweep.csv").read_bytes() == before
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    code, _, err = in_process(capsys, "sweep", "--config", short_config, "--out", stranger)
    one_line_error(code, err, "not written by bip-opt sweep")


def test_point_configuration_is_the_users_with_the_grid_values(bip, short_config):
    cfg = load_config(short_config)
    assert load_config(overrides=user_settings(cfg)) == cfg  # the settings load back to the configuration
    p = build_point(bip, user_settings(cfg), 0.9, 0.45, 0.2)
    ref = load_config(short_config, overrides={"gait": {"speed_m_s": 0.9, "step_length_m": 0.45,
                                                        "dsp_fraction": 0.2}})
    assert p.infeasible is None and p.cfg == ref
    assert p.cfg.heel_touch.hip_vx_m_s == 0.9  # "auto": the transitions follow the gait
    assert p.id == "V0.9_L0.45_k0.2"


def test_csv_round_trip_exact(tmp_path):
    row = dict.fromkeys(CSV_COLUMNS, None)
    row.update(id="V0.7_L0.5_k0.25", speed_m_s=0.7, step_length_m=0.5, dsp_fraction=0.25, status="converged",
               converged=True, message='a "quoted", message', step_energy_J=1 / 3, dsp_newton_iterations=12,
               worker="tcp://127.0.0.1:1", finished_utc="2026-01-01T00:00:00Z")
    for c in ("dsp_start", "ssp_start", "dsp_neighbour", "ssp_neighbour", "opt_status", "opt_message", "opt_start",
              "opt_neighbour", "opt_active_bounds", "opt_active_conditions"):
        row[c] = ""  # text columns: empty, not missing
    (tmp_path / "s.csv").write_text(format_csv([row]))
    back = read_csv(tmp_path / "s.csv")[0]
    assert back == row  # floats exact (repr), booleans and ints typed, missing values None


def test_error_point_recorded_with_traceback(tmp_path):
    """An exception in a worker (here a made-up output) is a row with status "error" and a
    point folder with the traceback; a later successful solve may replace that folder."""
    from bip_opt.gait.sweep import SweepDirectory, point_row

    p = Point("V0.7_L0.5_k0.25", 0.7, 0.5, 0.25, None, None)
    out = {"id": p.id, "error": "FloatingPointError: overflow", "traceback": "Traceback (most recent call last): ...",
           "seconds": 1.5, "worker": "tcp://127.0.0.1:1"}
    row = point_row(p, out, ("", ""), 104.81, 9.81)
    assert row["status"] == "error" and row["converged"] is False and row["message"] == out["error"]
    sd = SweepDirectory(tmp_path / "map")
    sd.write_point(p, out, row)
    text = (tmp_path / "map" / "points" / p.id / "error.txt").read_text()
    assert text.startswith("FloatingPointError: overflow") and "Traceback" in text
    sd.write_point(p, dict(out, error="RuntimeError: again"), row)  # replaced as a whole
    assert (tmp_path / "map" / "points" / p.id / "error.txt").read_text().startswith("RuntimeError: again")


def test_progress_display_bar_and_lines():
    import io

    from bip_opt.gait.sweep import ProgressDisplay, SweepProgress

    row = {"id": "V0.7_L0.5_k0.25", "status": "converged", "message": "converged", "step_energy_J": 217.49,
           "steady_power_W": 304.5, "worker": "tcp://127.0.0.1:1", "solve_seconds": 6.4}
    state = SweepProgress(total=4, done=1, converged=1, running=1, elapsed_s=7.3, remaining_s=19.0, last=row)
    tty = io.StringIO()
    ProgressDisplay(tty, tty=True)(state)
    assert tty.getvalue().startswith("\r\x1b[2Ksweep [######------------------] 1/4 points | 1 converged")
    assert "0:07 elapsed, ~0:19 left" in tty.getvalue() and "\n" not in tty.getvalue()
    log = io.StringIO()
    show = ProgressDisplay(log, tty=False)
    show(replace_last(state, None))  # a periodic update: nothing in a log
    show(state)
    assert log.getvalue() == ("[    7.3 s] V0.7_L0.5_k0.25: converged, E = 217.5 J, 304 W (tcp://127.0.0.1:1, 6.4 s)"
                              " | 1/4 points | 1 converged, 0 failed, 0 infeasible | 1 running | 0:07 elapsed,"
                              " ~0:19 left\n")


def replace_last(state, last):
    from dataclasses import replace

    return replace(state, last=last)


def _fake_point(V, L):
    return Point(f"V{V}_L{L}", V, L, 0.25, None, None)


def test_planner_starts_from_nearest_solved_neighbour():
    grid = [(V, L) for V in (0.5, 0.6, 0.7) for L in (0.4, 0.45, 0.5)]
    pts = [_fake_point(V, L) for V, L in grid]
    pl = Planner(pts, (0.1, 0.05, 1.0), (0.6, 0.45, 0.25), continuation=True)
    p, seeds, ids = pl.next()
    assert (p.speed_m_s, p.step_length_m) == (0.6, 0.45) and seeds == (None, None)  # the configuration's gait
    p2, seeds, _ = pl.next()  # nothing solved yet: the next nearest to the configuration's gait, from scratch
    assert seeds == (None, None)
    assert abs(p2.speed_m_s - 0.6) / 0.1 + abs(p2.step_length_m - 0.45) / 0.05 == pytest.approx(1.0)
    for phase in ("cyclic_dsp", "cyclic_ssp"):
        pl.add(p.id, p.values, phase, f"seed of {p.id} {phase}")
    q, seeds, ids = pl.next()
    assert ids == (p.id, p.id) and seeds == (f"seed of {p.id} cyclic_dsp", f"seed of {p.id} cyclic_ssp")
    d = np.hypot((q.speed_m_s - 0.6) / 0.1, (q.step_length_m - 0.45) / 0.05)
    assert d == pytest.approx(1.0)  # an adjacent point before a diagonal one
    # a seed that cannot be loaded (a damaged file) is dropped and another choice made
    far = _fake_point(0.5, 0.4)
    pl2 = Planner([far], (0.1, 0.05, 1.0), (0.6, 0.45, 0.25), continuation=True)
    pl2.add("gone", (0.6, 0.45, 0.25), "cyclic_dsp", lambda: None)
    assert pl2.next() == (far, (None, None), ("", ""))
    assert NEIGHBOUR_RADIUS < 2  # two grid steps away is too far to start from


def test_grid_order_and_scales(short_config):
    g = SweepGrid.make(load_config(short_config), speed_m_s=(0.8, 0.7), step_length_m=(0.5,))
    assert g.values() == [(0.7, 0.5, 0.25), (0.8, 0.5, 0.25)] and g.size == 2
    assert g.scales() == pytest.approx((0.1, 1.0, 1.0))


# --------------------------------------------------------------------------------------
# maps (synthetic rows: a made-up table, only to exercise the drawing)
# --------------------------------------------------------------------------------------
def _synthetic_rows():
    rows = []
    for V in (0.6, 0.75, 0.9):
        for L in (0.4, 0.5, 0.6):
            r = dict.fromkeys(CSV_COLUMNS, None)
            E = 100 + 200 * (L - 0.45) ** 2 * 10 + 50 * V
            r.update(id=f"V{V}_L{L}", speed_m_s=V, step_length_m=L, dsp_fraction=0.25, status="converged",
                     converged=True, message="converged", step_energy_J=E, steady_power_W=E * V / L,
                     cost_of_transport=E / (104.81 * 9.81 * L))
            rows.append(r)
    rows[2].update(status="infeasible", step_energy_J=None, steady_power_W=None, cost_of_transport=None)
    rows[4].update(status="not converged")
    return rows


def test_sweep_maps_png_svg_and_cheapest_curve(tmp_path):
    from bip_opt.viz import plot_results
    from bip_opt.viz.maps import cheapest_step_lengths

    rows = _synthetic_rows()
    d = tmp_path / "sweep"
    d.mkdir()
    (d / "sweep.csv").write_text(format_csv(rows))
    written = plot_results(d)  # detected as a sweep by its sweep.csv
    names = sorted(p.name for p in written)
    assert names == sorted(f"{s}.{e}" for s in ("map_step_energy", "map_steady_power", "map_cost_of_transport")
                           for e in ("png", "svg"))
    for p in written:
        assert p.stat().st_size > 5000
    svg = (d / "plots" / "map_cost_of_transport.svg").read_text()
    assert "infeasible" in svg and "did not converge (1)" in svg and "cheapest L per speed" in svg
    best = cheapest_step_lengths(read_csv(d / "sweep.csv"))
    # V = 0.6: L = 0.6 infeasible, 0.4 and 0.5 converged; V = 0.75: L = 0.5 did not converge
    by_v = {V: L for V, L, _ in best}
    for V, L in by_v.items():
        conv = [r for r in rows if r["speed_m_s"] == V and r["status"] == "converged"]
        assert L == min(conv, key=lambda r: r["cost_of_transport"])["step_length_m"]
    assert by_v[0.75] != 0.5


# --------------------------------------------------------------------------------------
# real sweeps
# --------------------------------------------------------------------------------------
def test_two_by_two_on_two_local_workers_matches_one_by_one(bip, tmp_path, nlp_config):
    out = tmp_path / "map"
    res = run("sweep", "--config", nlp_config, "--speed", "0.7,0.75", "--step-length", "0.48,0.5",
              "--workers", "2", "--out", out)
    assert res.returncode == 0, res.stderr
    assert "4 converged" in res.stdout
    rows = {r["id"]: r for r in read_csv(out / "sweep.csv")}
    assert len(rows) == 4 and all(r["status"] == "converged" for r in rows.values())
    assert len({r["worker"] for r in rows.values()}) == 2  # both worker processes solved points
    lines = [ln for ln in res.stderr.splitlines() if "points |" in ln]
    assert len(lines) == 4 and "4/4 points" in lines[-1]  # a progress line per point (stderr is no terminal)
    # a point whose phases the sweep started from a neighbour's solutions, solved again here
    # from that neighbour's continuation.npz (what the sweep's own resume reads): the start
    # the sweep recorded, and the same figures (a point from scratch is the same library call,
    # solve_phase, and test_a_worker_killed_mid_point_loses_only_that_point compares such rows)
    starts = {(r["id"], ph): r[f"{ph}_start"] for r in rows.values() for ph in ("dsp", "ssp")}
    first = next(r for r in sorted(rows.values(), key=lambda r: r["id"])
                 if r["dsp_start"] == r["ssp_start"] == "scratch")
    second = [r for r in rows.values() if r["dsp_neighbour"] == r["ssp_neighbour"] == first["id"]]
    assert len(second) == 1, [(r["id"], r["dsp_neighbour"], r["ssp_neighbour"]) for r in rows.values()]

    def point_cfg(r):
        return load_config(nlp_config, overrides={"gait": {"speed_m_s": r["speed_m_s"],
                                                             "step_length_m": r["step_length_m"]}})

    with np.load(out / "points" / first["id"] / "continuation.npz") as z:
        seeds = [seed_from_arrays(spec, z) for spec in cyclic_step_specs(bip, point_cfg(first))]
    for r in second:
        cfg = point_cfg(r)
        phases = []
        for i, (spec, ph) in enumerate(zip(cyclic_step_specs(bip, cfg), ("dsp", "ssp"))):
            solved = solve_from_neighbour(bip, cfg, spec, seeds[i])
            assert solved.start == r[f"{ph}_start"]
            phases.append(solved.result)
        E = []
        for res1, ph in zip(phases, ("dsp", "ssp")):
            entry = analyse(bip, cfg, res1).entry
            assert entry["converged"]
            assert r[f"{ph}_cost"] == pytest.approx(entry["cost"], rel=1e-9)
            assert r[f"{ph}_energy_J"] == pytest.approx(entry["energy_J"], rel=1e-9)
            E.append(entry["energy_J"])
        T = r["step_length_m"] / r["speed_m_s"]
        assert r["step_energy_J"] == pytest.approx(sum(E), rel=1e-9)
        assert r["steady_power_W"] == pytest.approx(sum(E) / T, rel=1e-9)
        assert r["cost_of_transport"] == pytest.approx(sum(E) / (bip.total_mass * 9.81 * r["step_length_m"]), rel=1e-9)
    assert any(s != "scratch" for s in starts.values())  # continuation was exercised
    # each point's directory: phase files of one run, model built once per worker process
    for pid in rows:
        summary, phases = read_results(out / "points" / pid)
        assert [p["name"] for p in phases] == ["cyclic_dsp", "cyclic_ssp"]
        assert summary["sweep_point"]["worker_model_loads"] == 1
        assert summary["sweep_point"]["worker_malloc_trim_threshold"] is None  # not Dask's 65536 (docs/sweep.md)
        assert summary["sweep_point"]["row"]["step_energy_J"] == rows[pid]["step_energy_J"]
    # the map of this sweep
    code = cli.main(["plot", str(out), "--formats", "png"])
    assert code == 0 and (out / "plots" / "map_cost_of_transport.png").stat().st_size > 5000
    # the same command again, with --retry: only the point recorded as not converged (here: marked so by
    # hand) is solved again; the others are skipped
    marked = dict(rows)
    pid = sorted(rows)[0]
    marked[pid] = dict(rows[pid], status="not converged", converged=False)
    (out / "sweep.csv").write_text(format_csv(marked.values()))
    again = run("sweep", "--config", nlp_config, "--speed", "0.7,0.75", "--step-length", "0.48,0.5",
                "--workers", "1", "--retry", "--quiet", "--out", out)
    assert again.returncode == 0 and "1 solved in this run" in again.stdout, again.stderr
    assert "3 already done" in again.stdout
    after = {r["id"]: r for r in read_csv(out / "sweep.csv")}
    assert after[pid]["status"] == "converged" and after[pid]["finished_utc"] >= rows[pid]["finished_utc"]
    # the same solution, to the error control's accuracy: it may have started from another
    # neighbour this time, and the refined mesh differs with the start (defects <= solver.tol,
    # SHORT_TOL here)
    assert after[pid]["step_energy_J"] == pytest.approx(rows[pid]["step_energy_J"], rel=SHORT_TOL)
    assert all(after[q] == rows[q] for q in rows if q != pid)


def test_killed_sweep_resumes_without_recomputing(tmp_path, nlp_config):
    """SIGKILL after the first point; the re-run solves only the point that was in flight,
    from its neighbour's continuation file, and records the infeasible points."""
    out = tmp_path / "map"
    args = ["sweep", "--config", nlp_config, "--speed", "0.7,0.8", "--step-length", "0.5,0.56",
            "--workers", "1", "--out", out, "--quiet"]
    proc = subprocess.Popen(CLI + [str(a) for a in args], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=sigint_as_in_a_terminal)
    try:
        wait_for(lambda: len(solved_rows(out / "sweep.csv")) >= 1, 120, "the first point's row")
        procs = descendants(proc.pid)
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    wait_for(lambda: not still_running(procs), 10, "the local cluster's processes to end after the kill")
    rows = {r["id"]: r for r in read_csv(out / "sweep.csv")}
    first = [r for r in rows.values() if r["status"] != "infeasible"]
    assert len(first) == 1 and first[0]["status"] == "converged"
    infeasible = [r for r in rows.values() if r["status"] == "infeasible"]
    assert len(infeasible) == 2 and all("unreachable" in r["message"] for r in infeasible)
    point_dir = out / "points" / first[0]["id"]
    stamps = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in point_dir.iterdir()}
    res = run(*args)
    assert res.returncode == 0, res.stderr
    assert "1 solved in this run" in res.stdout and "3 already done" in res.stdout
    after = {r["id"]: r for r in read_csv(out / "sweep.csv")}
    assert after[first[0]["id"]] == first[0]  # the same row: same solve time, worker, finish time
    assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in point_dir.iterdir()} == stamps
    second = [r for pid, r in after.items() if pid not in rows]
    assert len(second) == 1 and second[0]["status"] == "converged"
    assert second[0]["dsp_neighbour"] == second[0]["ssp_neighbour"] == first[0]["id"]  # from the file of run 1
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp") or ".staging-" in p.name]
    manifest = json.loads((out / "sweep.json").read_text())
    assert [r.get("state") for r in manifest["runs"]] == [None, "finished"]  # the killed run never ended


def test_ctrl_c_stops_sweep_and_local_workers(tmp_path, short_config):
    out = tmp_path / "map"
    proc = subprocess.Popen(CLI + ["sweep", "--config", str(short_config), "--speed", "0.7,0.8",
                                   "--step-length", "0.5", "--workers", "2", "--out", str(out)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=sigint_as_in_a_terminal)
    try:
        # both workers up (a nanny's worker process each) and the points handed out
        wait_for(lambda: len(descendants(proc.pid)) >= 3 and (out / "sweep.json").exists(), 60, "the workers")
        time.sleep(1.0)
        procs = descendants(proc.pid)
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal does on Ctrl-C
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    assert took < 5.0, took
    wait_for(lambda: not still_running(procs), 5, "the worker processes to end")
    assert read_csv(out / "sweep.csv") == []  # nothing finished, nothing half-written
    assert not (tmp_path / ".map.lock").exists()
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["runs"][-1]["state"] == "interrupted"


def test_external_scheduler(tmp_path, nlp_config):
    sched_file = tmp_path / "scheduler.json"
    started = []
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                  "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    started.append(scheduler)
    try:
        wait_for(lambda: sched_file.exists() and sched_file.stat().st_size > 0, 60, "the scheduler file")
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        # the worker set up as docs/sweep.md advises: one thread, an allocator that keeps its memory
        env = dict(os.environ, MALLOC_TRIM_THRESHOLD_="134217728")
        worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                   "--nworkers", "1", "--no-dashboard", "--name", "external-1"],
                                  stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  env=env)
        started.append(worker)
        out = tmp_path / "map"
        # one point: the neighbour starts are tested on the local cluster (two by two, resume)
        res = run("sweep", "--config", nlp_config, "--scheduler", address, "--speed", "0.75",
                  "--step-length", "0.5", "--out", out)
        assert res.returncode == 0, res.stderr
        rows = read_csv(out / "sweep.csv")
        assert [r["status"] for r in rows] == ["converged"]
        worker_procs = [(worker.pid, start_time(worker.pid))] + descendants(worker.pid)
        worker_addresses = {r["worker"] for r in rows}
        assert len(worker_addresses) == 1 and worker_addresses.pop().startswith("tcp://127.0.0.1:")
        # the cluster is not ours: the sweep leaves it running
        assert scheduler.poll() is None and worker.poll() is None and len(still_running(worker_procs)) >= 2
        manifest = json.loads((out / "sweep.json").read_text())
        assert manifest["runs"][-1]["cluster"] == address
        summary, _ = read_results(out / "points" / rows[0]["id"])
        assert summary["sweep_point"]["worker_model_loads"] == 1
        assert summary["sweep_point"]["worker_malloc_trim_threshold"] == "134217728"  # not Dask's 65536
    finally:
        for p in reversed(started):  # worker first, then the scheduler, by their pids
            below = descendants(p.pid)
            os.kill(p.pid, signal.SIGTERM)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
            wait_for(lambda: not still_running(below), 10, f"the processes below pid {p.pid}")
    assert all(p.poll() is not None for p in started)


def test_continuation_file_keeps_the_seeds_junction_multipliers(bip, tmp_path, short_config):
    """What continuation.npz keeps of a seed is what a neighbour's start uses, the double
    support's junction multipliers included, so a resumed sweep starts its neighbours as an
    uninterrupted one does; a single support (no junctions) has none."""
    from bip_opt.gait.phase import PhaseResult
    from bip_opt.gait.sweep import seed_arrays, seed_from_arrays

    cfg = load_config(short_config)
    specs = cyclic_step_specs(bip, cfg)
    rng = np.random.default_rng(1)
    seeds = []
    for spec, jp in zip(specs, (rng.normal(size=4), None)):
        t = np.linspace(spec.t0, spec.t0 + spec.duration, 7)
        seeds.append(PhaseResult(spec, True, True, "converged", [], t, rng.normal(size=(7, 3)), np.zeros(7, int), [],
                                 np.array([0.0, spec.duration]), None, np.nan, np.nan, 0.0, 0.0, junction_params=jp))
    arrays = {}
    for s in seeds:
        arrays.update(seed_arrays(s))
    np.savez(tmp_path / "continuation.npz", **arrays)
    with np.load(tmp_path / "continuation.npz", allow_pickle=False) as z:
        back = [seed_from_arrays(spec, z) for spec in specs]
    for s, b in zip(seeds, back):
        for name in ("t", "y", "piece_index", "breaks"):
            np.testing.assert_array_equal(getattr(b, name), getattr(s, name))
    np.testing.assert_array_equal(back[0].junction_params, seeds[0].junction_params)
    assert back[1].junction_params is None
    # a file of an earlier version, without the multipliers: a seed without them
    old = {k: v for k, v in arrays.items() if not k.endswith("junction_params")}
    assert seed_from_arrays(specs[0], old).junction_params is None


def test_a_sweep_table_of_an_earlier_version_reads_with_empty_opt_cells(tmp_path):
    """sweep.csv written before the ``opt_`` columns (its header FIXED_COLUMNS) is read, the
    optimized cells empty (None, or "" for text); any other header is refused."""
    import csv as csv_mod

    from bip_opt.gait.sweep.store import FIXED_COLUMNS

    row = {c: "" for c in FIXED_COLUMNS}
    row.update(id="V0.7_L0.5_k0.25", speed_m_s="0.7", step_length_m="0.5", dsp_fraction="0.25",
               status="converged", converged="true", step_energy_J="221.0")
    with open(tmp_path / "old.csv", "w", newline="") as fh:
        w = csv_mod.writer(fh, lineterminator="\n")
        w.writerow(FIXED_COLUMNS)
        w.writerow([row[c] for c in FIXED_COLUMNS])
    back = read_csv(tmp_path / "old.csv")[0]
    assert set(back) == set(CSV_COLUMNS) and back["step_energy_J"] == 221.0
    assert back["opt_status"] == "" and back["opt_total_cost"] is None and back["opt_iterations"] is None
    (tmp_path / "bad.csv").write_text(",".join(FIXED_COLUMNS[:-1]) + "\n")
    with pytest.raises(Exception, match="not a sweep table of this version"):
        read_csv(tmp_path / "bad.csv")


def test_planner_hands_optimized_values_to_neighbours_and_retries_a_point_once_per_neighbour():
    """The outer problem's continuation (--optimize-transitions): a point's search starts at
    the nearest converged optimum within NEIGHBOUR_RADIUS; a point left with no walkable
    start is handed out again (next_retry) for each new optimized neighbour it has not
    tried, never for one it has, nor for one too far."""
    pts = [_fake_point(V, 0.5) for V in (0.6, 0.7, 0.8, 0.9)]
    pl = Planner(pts, (0.1, 0.05, 1.0), (0.7, 0.5, 0.25), continuation=True)
    a, b, c, d = pts
    assert pl.optimized_start(b) == (None, "")
    pl.add_optimized(a.id, a.values, {"toe_off.hip_y_m": 0.85})
    assert pl.optimized_start(b) == ({"toe_off.hip_y_m": 0.85}, a.id)
    assert pl.optimized_start(c) == (None, "")  # two grid steps: too far
    pl.wait_for_optimum(c, {"phases": []}, ("", ""))
    assert pl.next_retry() is None  # no optimized neighbour of c yet
    pl.add_optimized(d.id, d.values, lambda: {"toe_off.hip_y_m": 0.83})  # loaded when first needed
    p, first, ids, values, nid, tried = pl.next_retry()
    assert (p, first, nid, values, tried) == (c, {"phases": []}, d.id, {"toe_off.hip_y_m": 0.83}, (d.id,))
    assert pl.next_retry() is None  # handed out: no longer waiting
    pl.wait_for_optimum(c, first, ids, tried)  # failed from d: waits again, d already tried
    assert pl.next_retry() is None
    pl.add_optimized(b.id, b.values, {"toe_off.hip_y_m": 0.84})
    assert pl.next_retry()[4] == b.id


def test_a_failed_neighbour_start_falls_back_only_where_the_configured_step_walks(monkeypatch):
    """A point's search from a neighbour's optimum that cannot be solved there (status 3)
    starts again from the configured values only where the point's fixed-transition step
    converged; where it did not, that search could not start either: the point waits for
    another neighbour (no second search)."""
    from types import SimpleNamespace

    from bip_opt.gait import optimize as O
    from bip_opt.gait.sweep import worker

    calls = []

    def search(bip, cfg, sections, build_specs, *args):  # a stand-in: status 3 from the neighbour's values
        calls.append(cfg)
        status = 3 if len(calls) == 1 else 0
        point = SimpleNamespace(results=[], specs=(), cfg=cfg)
        return SimpleNamespace(status=status, success=status == 0, cfg=cfg, point=point, params=(), values=(),
                               summary=lambda: {"status": status}, label="", message="", initial_cost=0.0,
                               cost=0.0)

    monkeypatch.setattr(O, "optimize_transitions", search)
    monkeypatch.setattr(O, "optimized_toml", lambda *a: "")
    cfg = load_config()
    task = worker.PointTask("p", cfg, (), (None, None), ("", ""), True, {"toe_off.hip_y_m": 0.85}, "q")
    out = worker.optimize_point(None, task, configured_walks=False)
    assert len(calls) == 1 and out["start"] == "neighbour" and out["summary"]["status"] == 3
    calls.clear()
    out = worker.optimize_point(None, task, configured_walks=True)
    assert len(calls) == 2 and calls[1] is cfg and out["start"] == "fallback" and out["summary"]["status"] == 0


def test_optimized_map_point_its_files_and_where_a_neighbours_search_starts(tmp_path, capsys):
    """bip-opt sweep --optimize-transitions on one point (two free values, the others fixed by
    low = high, no checks at the optimum): the search converges (KKT criterion within gtol)
    below the fixed transitions' J*; the point's optimized/ is a results directory whose search
    block and phases are the row's, and optimized_gait.toml loads back to the optimum's values.
    A neighbour's search would start at that optimum, clipped to its own ranges.  A second run
    skips the point; the same directory without --optimize-transitions is refused."""
    from bip_opt.gait.config import load_config as load

    cfg_path = tmp_path / "opt.toml"
    cfg_path.write_text(OPT_MAP_CONFIG)
    out = tmp_path / "map"
    args = ("sweep", "--config", cfg_path, "--speed", "0.75", "--step-length", "0.5", "--workers", "1",
            "--out", out, "--optimize-transitions", "--quiet")
    code, stdout, err = in_process(capsys, *args)
    assert code == 0, err
    assert "optimized transitions: 1 converged, 0 not converged, 0 no walkable start" in stdout
    (r,) = read_csv(out / "sweep.csv")
    gtol = load(cfg_path).optimize.gtol
    assert r["status"] == "converged" and r["opt_status"] == "converged", r["opt_message"]
    assert r["opt_start"] == "configured" and r["opt_kkt"] <= gtol
    assert r["opt_total_cost"] < r["dsp_cost"] + r["ssp_cost"]
    summary, _ = read_results(out / "points" / r["id"] / "optimized")
    block = summary["transition_optimization"]["cyclic"]
    assert block["success"] and block["total_cost"] == r["opt_total_cost"]
    assert sum(p["augmented_cost"] for p in summary["phases"]) == pytest.approx(r["opt_total_cost"], rel=1e-12)
    assert sum(p["energy_J"] for p in summary["phases"]) == pytest.approx(r["opt_step_energy_J"], rel=1e-12)
    assert [p["name"] for p in summary["phases"]] == ["cyclic_dsp", "cyclic_ssp"]
    assert [p["name"] for p in block["parameters"]] == ["toe_off.hip_y_m", "toe_off.rear_foot_rate_rad_s"]
    q = block["parameters"][0]
    optimum = load(out / "points" / r["id"] / "optimized_gait.toml")
    assert [optimum.toe_off.hip_y_m, optimum.toe_off.rear_foot_rate_rad_s] == [p["value"] for p in block["parameters"]]
    # where a neighbour's search starts (its values clipped to this point's ranges); the hand-over
    # itself is the planner's (test above)
    from bip_opt.gait.optimize import CYCLIC_SECTIONS, start_config

    cfg = load(cfg_path, overrides={"gait": {"speed_m_s": 0.76}})
    assert start_config(cfg, CYCLIC_SECTIONS, {q["name"]: q["value"]}).toe_off.hip_y_m == q["value"]
    lo, hi = cfg.toe_off_bounds.hip_y_m
    assert start_config(cfg, CYCLIC_SECTIONS, {q["name"]: hi + 1.0}).toe_off.hip_y_m == hi
    before = (out / "sweep.csv").read_bytes()
    code, stdout, err = in_process(capsys, *args)
    assert code == 0 and "0 solved in this run" in stdout and "1 already done" in stdout, stdout + err
    assert (out / "sweep.csv").read_bytes() == before
    code, _, err = in_process(capsys, *[a for a in args if a != "--optimize-transitions"])
    one_line_error(code, err, "another configuration", "optimize_transitions")


#: two free values (toe_off.hip_y_m, toe_off.rear_foot_rate_rad_s), the others fixed by
#: low = high at explicit values, the short mesh and the coarse defect of SHORT, no checks at
#: the optima
OPT_MAP_CONFIG = """
[solver]
nodes = 21
tol = 1.0e-2

[optimize]
central_differences = 0
perturbations = 0

[toe_off]
hip_x_m = -0.36
hip_vx_m_s = 0.75

[heel_touch]
hip_x_m = 0.015
hip_vx_m_s = 0.75

[toe_off_bounds]
hip_x_m = [-0.36, -0.36]
hip_vx_m_s = [0.75, 0.75]
hip_vy_m_s = [0.0, 0.0]
trunk_angle_deg = [90.0, 90.0]
trunk_rate_rad_s = [0.0, 0.0]
rear_heel_lift_deg = [30.0, 30.0]

[heel_touch_bounds]
hip_x_m = [0.015, 0.015]
hip_y_m = [0.84, 0.84]
hip_vx_m_s = [0.75, 0.75]
hip_vy_m_s = [0.0, 0.0]
trunk_angle_deg = [90.0, 90.0]
trunk_rate_rad_s = [0.0, 0.0]
front_toe_up_deg = [5.0, 5.0]
"""


def _cpu_seconds(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def test_a_worker_killed_mid_point_loses_only_that_point(tmp_path, short_config):
    """SIGKILL to one of the two local workers while it solves: the scheduler runs its point
    again, the sweep ends with exit 0, and every row equals that of the same sweep run without
    the kill (solved from scratch: the same bits), the killed point's included."""
    args = ["sweep", "--config", short_config, "--speed", "0.7,0.75", "--step-length", "0.5", "--workers", "2",
            "--no-continuation", "--quiet"]
    out = tmp_path / "killed"
    proc = subprocess.Popen(CLI + [str(a) for a in args] + ["--out", str(out)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=sigint_as_in_a_terminal)
    victim = None
    try:
        def busy_worker():
            nonlocal victim
            workers = [pid for pid, _ in descendants(proc.pid) if "spawn_main" in _cmdline(pid)]
            busy = [pid for pid in workers if _cpu_seconds(pid) > 3.0]  # solving, past its start-up
            victim = busy[0] if len(workers) == 2 and busy else None
            return victim is not None

        wait_for(busy_worker, 120, "a worker solving its point", proc=proc)
        assert not solved_rows(out / "sweep.csv")  # killed before any point finished
        os.kill(victim, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "2 converged" in stdout
    ref = run(*args, "--out", tmp_path / "reference")
    assert ref.returncode == 0, ref.stderr
    killed = {r["id"]: r for r in read_csv(out / "sweep.csv")}
    clean = {r["id"]: r for r in read_csv(tmp_path / "reference" / "sweep.csv")}
    varying = {"worker", "finished_utc", "solve_seconds", "dsp_solve_seconds", "ssp_solve_seconds"}
    assert set(killed) == set(clean)
    for pid in clean:
        assert {k: v for k, v in killed[pid].items() if k not in varying} == \
            {k: v for k, v in clean[pid].items() if k not in varying}, pid
    for pid in killed:  # nothing half-written: each point directory whole, with its own file list
        summary, phases = read_results(out / "points" / pid)
        assert [p["name"] for p in phases] == ["cyclic_dsp", "cyclic_ssp"]
        assert summary["sweep_point"]["row"]["step_energy_J"] == killed[pid]["step_energy_J"]
    assert not [p for p in (out / "points").iterdir() if p.name.startswith(".")]  # no staging left


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace")
    except FileNotFoundError:
        return ""


def test_cheapest_step_length_and_its_power_law_on_an_exact_parabola():
    """maps.optimal_step_lengths and power_law_fit against a known answer: with a cost of
    transport exactly quadratic in L about L*(V) = 0.6 V^0.5, the parabola through the cheapest
    grid point and its neighbours has its vertex at L*(V), and the fit returns a = 0.6 and
    beta = 0.5; a speed whose cheapest point lies on the grid's edge is marked and left out of
    the fit; the optimized view takes the opt_ columns and the search's status."""
    from bip_opt.viz.maps import optimal_step_lengths, optimized_rows, power_law_fit

    Vs, Ls = (0.5, 0.6, 0.7, 0.8, 3.0), (0.30, 0.40, 0.45, 0.50, 0.55, 0.65)
    rows = []
    for V in Vs:
        for L in Ls:
            rows.append({"speed_m_s": V, "step_length_m": L, "status": "converged",
                         "cost_of_transport": 0.3 + 2.0 * (L - 0.6 * V ** 0.5) ** 2})
    pts = optimal_step_lengths(rows)
    inner = [p for p in pts if not p["edge"]]
    assert [p["V"] for p in inner] == [0.5, 0.6, 0.7, 0.8]
    for p in inner:
        assert p["L"] == pytest.approx(0.6 * p["V"] ** 0.5, rel=1e-9)
        assert p["cost_of_transport"] == pytest.approx(0.3, abs=1e-9)
    assert [p["edge"] for p in pts if p["V"] == 3.0] == [True]  # L* = 1.04 m lies beyond the grid
    a, beta = power_law_fit(pts)
    assert (a, beta) == (pytest.approx(0.6, rel=1e-9), pytest.approx(0.5, rel=1e-9))
    assert power_law_fit(pts[:1]) is None
    view = optimized_rows([{"speed_m_s": 0.7, "step_length_m": 0.5, "status": "not converged",
                            "opt_status": "converged", "opt_cost_of_transport": 0.4, "opt_step_energy_J": 200.0,
                            "opt_steady_power_W": 300.0, "cost_of_transport": 0.9},
                           {"speed_m_s": 0.7, "step_length_m": 0.6, "status": "infeasible", "opt_status": ""}])
    assert view[0]["status"] == "converged" and view[0]["cost_of_transport"] == 0.4
    assert view[1]["status"] == "infeasible"
