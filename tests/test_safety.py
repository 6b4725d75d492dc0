"""What a run may touch, what it refuses before spending the user's time (docs/runs.md).

Each case is one a careless user meets: a foreign file in a directory that looks like a
results directory, a device or a FIFO given as an output path, a mesh or an input file
larger than the machine holds, more workers than cores, a path that cannot be swapped
in, settings that no gait can meet.  Every refusal is one line naming the key or path,
before any solving, and leaves everything as it was.
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess

import pytest

from fake_results import make_fake_results
from helpers import wait_for
from test_runs import one_line_error, run, running, snapshot, timed

from bip_opt.errors import BipOptError, ConfigError
from bip_opt.io import (MANIFEST, StagedDirectory, atomic_write, check_file_target, foreign_entries,
                        write_manifest, write_summary)


# --- directories it does not own -------------------------------------------------------------
def test_a_summary_json_does_not_make_a_folder_ours(tmp_path):
    """The issue's case: `summary.json` and a thesis in a folder; the run is refused before
    solving, naming the thesis, and both files are as they were."""
    u = tmp_path / "u"
    u.mkdir()
    (u / "summary.json").write_text('{"t": 1}')
    (u / "thesis.tex").write_text("x\n")
    before = snapshot(tmp_path)
    out, dt = timed("step", "cyclic", "--out", u)
    one_line_error(out, u, "was not written by bip-opt", MANIFEST)
    assert dt < 10.0 and snapshot(tmp_path) == before


def test_a_foreign_file_added_to_a_results_directory_is_named_and_kept(tmp_path):
    res = make_fake_results(tmp_path / "res", n=10)
    assert foreign_entries(res, "results directory") == []
    (res / "notes.txt").write_text("mine\n")
    (res / "drafts").mkdir()
    (res / "drafts" / "a.tex").write_text("mine too\n")
    assert foreign_entries(res, "results directory") == ["drafts/", "notes.txt"]
    before = snapshot(tmp_path)
    with pytest.raises(BipOptError, match=r"holds files that bip-opt did not write \(drafts/, notes.txt\)"):
        with StagedDirectory(res) as stage:
            stage.commit()
    assert snapshot(tmp_path) == before


def test_a_listed_name_that_changed_kind_is_foreign(tmp_path):
    """A name on the list that is now a symbolic link (or a folder where a file was) is not ours."""
    res = make_fake_results(tmp_path / "res", n=10)
    outside = tmp_path / "precious.txt"
    outside.write_text("keep\n")
    (res / "cyclic_ssp.npz").unlink()
    (res / "cyclic_ssp.npz").symlink_to(outside)
    assert foreign_entries(res, "results directory") == ["cyclic_ssp.npz"]


def test_a_sub_folder_with_its_own_list_answers_for_itself(tmp_path):
    """`bip-opt plot DIR` redraws DIR/plots with other files than the run's list names: the
    plots' own list makes them ours, and a foreign file among them is still found."""
    from bip_opt.viz import plot_results

    res = make_fake_results(tmp_path / "res", n=10)
    plot_results(res, formats=("png",), gif=False)
    assert (res / "plots" / MANIFEST).is_file()
    assert foreign_entries(res, "results directory") == []
    (res / "plots" / "mine.png").write_bytes(b"x")
    assert foreign_entries(res, "results directory") == ["plots/mine.png"]


def test_a_file_put_into_the_directory_during_the_run_is_kept(tmp_path):
    """The list is checked again at the commit: a file written into DIR while the run
    solved stops the swap; DIR stays as it was and the new results are kept beside it."""
    res = make_fake_results(tmp_path / "res", n=10)
    with pytest.raises(BipOptError, match=r"holds files that bip-opt did not write \(notes.txt\).*results are in"):
        with StagedDirectory(res) as stage:
            write_summary(stage.path / "summary.json", {"run_id": stage.run_id})
            (res / "notes.txt").write_text("written meanwhile\n")
            stage.commit()
    assert (res / "notes.txt").read_text() == "written meanwhile\n" and (res / "cyclic_ssp.npz").is_file()
    kept = tmp_path / f"res.new-{stage.run_id}"
    assert (kept / "summary.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res", kept.name]  # no staging, old copy or lock


def test_a_results_directory_inside_another_is_not_ours(tmp_path):
    """A folder with a list of its own counts only where the enclosing list names it, or
    for plots (drawn again from the results): a run written inside another is foreign."""
    runs = make_fake_results(tmp_path / "runs", n=10)
    make_fake_results(runs / "cyclic", n=10)
    assert foreign_entries(runs, "results directory") == ["cyclic/"]
    before = snapshot(tmp_path)
    with pytest.raises(BipOptError, match=r"\(cyclic/\)"):
        StagedDirectory(runs).__enter__()
    assert snapshot(tmp_path) == before


def test_a_page_the_run_wrote_into_its_plots_is_ours(tmp_path):
    """--html DIR/plots/page.html: the page is on the results' list, not on the plots'."""
    with StagedDirectory(tmp_path / "res") as stage:
        with StagedDirectory(stage.path / "plots", what="plot directory") as plots:
            (plots.path / "torques.png").write_bytes(b"png")
            plots.commit()
        (stage.path / "plots" / "page.html").write_text("<html/>")
        stage.commit()
    assert foreign_entries(tmp_path / "res", "results directory") == []
    assert foreign_entries(tmp_path / "res" / "plots", "plot directory") == ["page.html"]


def test_the_leftovers_of_a_killed_plot_run_are_ours_unless_it_runs(tmp_path):
    from bip_opt.io import DirectoryLock

    res = make_fake_results(tmp_path / "res", n=10)
    (res / ".plots.staging-dead").mkdir()
    (res / ".plots.lock").write_text("{}")
    (res / "plots").mkdir()
    write_manifest(res / "plots", "plot directory", "x")
    assert foreign_entries(res, "results directory") == []
    lock = DirectoryLock(res / "plots", "plot directory", "live")
    lock.acquire()  # a plot run that is writing now
    try:
        assert foreign_entries(res, "results directory") == [".plots.lock"]
    finally:
        lock.release()


def test_a_directory_of_another_kind_is_not_replaced(tmp_path):
    plots = tmp_path / "plots"
    with StagedDirectory(plots, what="plot directory") as stage:
        (stage.path / "torques.png").write_bytes(b"png")
        stage.commit()
    with pytest.raises(BipOptError, match="is a bip-opt plot directory, not a results directory"):
        with StagedDirectory(plots):
            pass
    assert sorted(p.name for p in plots.iterdir()) == [MANIFEST, "torques.png"]


def test_a_commit_lists_every_file_and_folder(tmp_path):
    with StagedDirectory(tmp_path / "res") as stage:
        write_summary(stage.path / "summary.json", {"run_id": stage.run_id})
        (stage.path / "plots").mkdir()
        (stage.path / "plots" / "a.png").write_bytes(b"png")
        stage.commit()
    import json

    info = json.loads((tmp_path / "res" / MANIFEST).read_text())
    assert info["run_id"] == stage.run_id and info["what"] == "results directory"
    assert info["files"] == ["plots/a.png", "summary.json"] and info["directories"] == ["plots"]


# --- special files as output paths ------------------------------------------------------------
@pytest.fixture
def fifo(tmp_path):
    f = tmp_path / "pipe"
    os.mkfifo(f)
    return f


def test_a_fifo_is_never_written_over(tmp_path, fifo):
    """A FIFO stands in for a device (/dev/full): renaming a file over it would replace it."""
    for call in (lambda: atomic_write(fifo, lambda fh: fh.write(b"x")),
                 lambda: check_file_target(fifo, "--html")):
        with pytest.raises(BipOptError, match="is a FIFO"):
            call()
        assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]  # no temporary file left


@pytest.mark.parametrize("case", ["view --static-html", "walk --html", "plot --out", "step --out"])
def test_a_special_file_given_as_an_output_path_is_refused_and_left(tmp_path, fifo, case):
    d = make_fake_results(tmp_path / "res", n=10)
    args = {
        "view --static-html": ["view", d, "--static-html", fifo],
        "walk --html": ["walk", "--out", tmp_path / "new", "--html", fifo],
        "plot --out": ["plot", d, "--out", fifo],
        "step --out": ["step", "--out", fifo],
    }[case]
    before = snapshot(tmp_path)
    out, dt = timed(*args, timeout=60)
    one_line_error(out, fifo, "FIFO")
    assert dt < 10.0
    assert snapshot(tmp_path) == before and stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_a_symbolic_link_to_a_file_is_followed_and_stays(tmp_path):
    real = tmp_path / "real.html"
    real.write_text("old")
    link = tmp_path / "page.html"
    link.symlink_to(real)
    atomic_write(link, lambda fh: fh.write(b"new"))
    assert link.is_symlink() and real.read_text() == "new"


def test_the_check_of_a_file_path_leaves_no_folder(tmp_path):
    target = tmp_path / "a" / "b" / "page.html"
    assert check_file_target(target, "--html") == target
    assert list(tmp_path.iterdir()) == []


def test_an_interrupted_run_with_html_in_new_folders_leaves_none(tmp_path):
    html = tmp_path / "a" / "b" / "walk.html"
    out = tmp_path / "res"
    with running("step", "--out", out, "--html", html, "--jobs", "1") as p:
        wait_for(lambda: any(n.name.startswith(".res.staging-") for n in tmp_path.iterdir()), 60, "the staging",
                 proc=p)
        os.kill(p.pid, signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    assert list(tmp_path.iterdir()) == []


# --- the results directory cannot be swapped in: refused before solving ----------------------
def test_a_looping_out_is_refused_before_solving(tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(tmp_path / "loop")
    out, dt = timed("step", "--out", loop)
    one_line_error(out, loop, "Too many levels of symbolic links")
    assert dt < 10.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loop"]


def _chattr(flag, path):
    return shutil.which("chattr") and subprocess.run(["chattr", flag, str(path)], capture_output=True).returncode == 0


def test_an_immutable_empty_out_is_refused_before_solving(tmp_path):
    d = tmp_path / "frozen"
    d.mkdir()
    if not _chattr("+i", d):
        pytest.skip("chattr +i is not available on this file system")
    try:
        out, dt = timed("step", "--out", d)
    finally:
        _chattr("-i", d)
    one_line_error(out, d, "could not be swapped in", "Operation not permitted")
    assert dt < 10.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frozen"]


def test_a_target_that_cannot_be_renamed_is_refused_on_entry(tmp_path, monkeypatch):
    """The same check on any file system: the commit's rename is tried on entry."""
    res = make_fake_results(tmp_path / "res", n=10)
    real_rename = os.rename

    def rename(a, b):
        if str(a) == str(res):
            raise PermissionError(1, "Operation not permitted")
        return real_rename(a, b)

    monkeypatch.setattr(os, "rename", rename)
    before = snapshot(tmp_path)
    with pytest.raises(BipOptError, match="could not be swapped in"):
        StagedDirectory(res).__enter__()
    assert snapshot(tmp_path) == before


# --- limits -----------------------------------------------------------------------------------
def test_a_mesh_larger_than_the_memory_is_refused_in_a_second(tmp_path):
    from bip_opt.resources import largest_mesh, solve_bytes, total_memory

    cfg = tmp_path / "huge.toml"
    cfg.write_text("[solver]\nnodes = 100000\nmax_nodes = 200000\n")
    out, dt = timed("step", "--config", cfg, "--out", tmp_path / "res")
    line = one_line_error(out, "solver.max_nodes", "solver.nodes = 100000", "largest mesh that fits", "GiB of the machine")
    assert dt < 5.0, dt
    assert not (tmp_path / "res").exists()
    # what the message says: the limit and the need follow from the model and the machine's memory
    limit = largest_mesh(total_memory(), 1)
    assert f"the largest mesh that fits is {limit} nodes" in line
    assert solve_bytes(limit) < total_memory() < solve_bytes(200000)
    print(line)


def test_the_mesh_limit_model(tmp_path):
    from bip_opt.resources import BASE_BYTES, USABLE_SHARE, check_mesh_fits, largest_mesh, solve_bytes

    memory = 8 << 30
    m = largest_mesh(memory, 1)
    assert solve_bytes(m) <= USABLE_SHARE * memory < solve_bytes(m + 1)
    assert 10_000 < m < 20_000  # 8 GiB: some 15,000 nodes at 450 kB each (benchmarks/results/memory.json)
    assert largest_mesh(memory, 2) < m  # two solves at once share it
    check_mesh_fits(m, 41, 1, memory)  # the largest that fits passes
    with pytest.raises(ConfigError, match="solver.max_nodes"):
        check_mesh_fits(m + 1, 41, 1, memory)
    with pytest.raises(ConfigError, match="solver.nodes"):  # the first double-support mesh alone
        check_mesh_fits(m, m, 1, memory)
    assert largest_mesh(BASE_BYTES // 2, 1) == 0


@pytest.mark.parametrize("path", ["/dev/zero", "fifo", "big"])
def test_an_input_file_that_is_not_a_small_regular_file_is_refused_at_once(tmp_path, path):
    if path == "fifo":
        path = tmp_path / "cfg.fifo"
        os.mkfifo(path)  # reading it would block for ever
    elif path == "big":
        path = tmp_path / "big.toml"
        with open(path, "wb") as fh:
            fh.truncate(5 << 20)  # sparse: 5 MiB of NUL bytes
    for args in (["walk", "--config", path], ["sweep", "--config", path], ["sweep", "--sweep", path],
                 ["model", "--urdf", path]):
        out, dt = timed(*args, "--out", tmp_path / "res", timeout=30) if args[0] != "model" else timed(*args)
        reason = "larger than 4194304 bytes" if str(path).endswith("big.toml") else "expected a regular file"
        one_line_error(out, path, reason)
        assert dt < 5.0
    assert not (tmp_path / "res").exists()


def test_more_workers_than_cores_warn_and_are_capped(tmp_path, monkeypatch):
    from bip_opt import resources
    from bip_opt.resources import cap_processes, solve_bytes, usable_cores

    monkeypatch.setattr(resources, "available_memory", lambda: 64 << 30)  # the cores decide
    said = []
    assert cap_processes(64, "--workers", 3000, said.append) == usable_cores()
    assert len(said) == 1 and "--workers = 64" in said[0] and f"{usable_cores()} usable cores" in said[0]
    said.clear()
    assert cap_processes(1, "--workers", 3000, said.append) == 1 and said == []
    # the memory decides: room for two solves at max_nodes = 3000
    monkeypatch.setattr(resources, "usable_cores", lambda: 16)
    monkeypatch.setattr(resources, "available_memory", lambda: int(2.2 * solve_bytes(3000) / 0.8))
    assert cap_processes(8, "--workers", 3000, said.append, default=True) == 2
    assert "the default --workers = 8 (one per core)" in said[0] and "of memory available" in said[0]
    monkeypatch.undo()
    # the command: an infeasible point needs no cluster, the warning comes before
    out = run("sweep", "--workers", "64", "--speed", "5", "--step-length", "0.05", "--out", tmp_path / "s",
              "--quiet")
    assert out.returncode == 0, out.stderr
    assert "--workers = 64 is more than the machine holds (" in out.stderr


def test_a_malformed_scheduler_address_is_refused_at_once(tmp_path):
    for address in ("not-a-url", "tcp://host", "http://x:1", "tcp://h:99999"):
        out, dt = timed("sweep", "--scheduler", address, "--out", tmp_path / "s", timeout=30)
        one_line_error(out, "--scheduler", address, "not a Dask scheduler address")
        assert dt < 5.0
    assert list(tmp_path.iterdir()) == []


# --- settings no gait can meet, named by the key that was set ---------------------------------
@pytest.mark.parametrize("toml,needles", [
    ("[gait]\nmin_normal_force_N = 1e6\n", ["gait.min_normal_force_N", "whatever the posture"]),
    ("[gait]\nmin_normal_force_N = 510.0\n", ["gait.min_normal_force_N", "cyclic_dsp", "vertical momentum"]),
    ("[gait]\nfriction_coefficient = 0.05\n", ["gait.friction_coefficient", "start_ssp", "at least 0.15"]),
    ("[gait]\nspeed_m_s = 5.0\nstep_length_m = 0.05\n", ["gait.speed_m_s", "gait.step_length_m = 0.05", "T_DS",
                                                          "0.0025 s"]),
    ("[gait]\ndsp_fraction = 0.999\n", ["gait.dsp_fraction", 'heel_touch.hip_x_m = "auto"', "swing leg"]),
    ("[gait]\nheel_rocker_s = 0.5\n", ["gait.heel_rocker_s", "T_DS"]),
])
def test_settings_no_gait_can_meet_are_refused_naming_the_key_set(tmp_path, toml, needles):
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    out, dt = timed("walk", "--config", cfg, "--out", tmp_path / "res")
    line = one_line_error(out, *needles)
    assert dt < 5.0, dt
    assert not (tmp_path / "res").exists()
    print(line)


def test_a_file_from_print_config_names_the_key_changed_in_it(tmp_path):
    """--print-config writes every key: only the one changed counts as set."""
    full = run("walk", "--print-config").stdout
    assert "\nheel_rocker_s = 0.05 " in full
    cfg = tmp_path / "full.toml"
    cfg.write_text(full.replace("\nheel_rocker_s = 0.05 ", "\nheel_rocker_s = 0.2 "))
    one_line_error(run("walk", "--config", cfg, "--out", tmp_path / "res"), "'gait.heel_rocker_s' = 0.2", "T_DS")
    cfg.write_text(full.replace("\ndsp_fraction = 0.25 ", "\ndsp_fraction = 0.999 "))
    one_line_error(run("walk", "--config", cfg, "--out", tmp_path / "res"), "'gait.dsp_fraction' = 0.999")


def test_the_momentum_bounds_against_the_phase_end_states(bip):
    """The bounds of check_contact_momentum are the momentum balance: at the bound itself the
    margin passes, just above it is refused (cyclic single support)."""
    from bip_opt.gait.config import load_config
    from bip_opt.gait.sequence import cyclic_step_specs
    from bip_opt.gait.transitions import check_contact_momentum, com_velocity, loaded_point_seconds

    cfg = load_config()
    specs = cyclic_step_specs(bip, cfg)
    m, g = bip.total_mass, bip.gravity
    bound = min(m * (g * s.duration + (com_velocity(bip, s.end) - com_velocity(bip, s.start))[1])
                / loaded_point_seconds(s)[0] for s in specs)
    assert 300.0 < bound < m * g / 2  # shared by 2 or 3 points, below half the weight
    check_contact_momentum(bip, load_config(overrides={"gait": {"min_normal_force_N": 1.0009 * bound}}), specs)
    with pytest.raises(ConfigError, match="vertical momentum"):
        check_contact_momentum(bip, load_config(overrides={"gait": {"min_normal_force_N": 1.0011 * bound}}), specs)


# --- messages ---------------------------------------------------------------------------------
def test_an_empty_urdf_gives_one_line_and_no_parser_output(tmp_path):
    empty = tmp_path / "empty.urdf"
    empty.write_text("")
    one_line_error(run("model", "--urdf", empty), empty, "the file is empty")
    nolinks = tmp_path / "nolinks.urdf"
    nolinks.write_text("<robot name='x'></robot>")
    one_line_error(run("model", "--urdf", nolinks), nolinks, "does not contain a valid URDF model")
    other = tmp_path / "other.urdf"
    other.write_text("<html/>")
    one_line_error(run("model", "--urdf", other), other, "root element is <html>")


def test_the_optimization_line_counts_the_presolve():
    from bip_opt.cli import optimization_line

    block = {"success": True, "initial_total_cost": 100.0, "total_cost": 37.0, "iterations": 0, "evaluations": 9,
             "max_scaled_projected_gradient": 1e-3, "gtol": 1e-2, "presolve": {"iterations": 7}}
    line = optimization_line("cyclic", block)
    assert "in 7 presolve iterations (fixed meshes) + 0 iterations with the error control" in line
    block["presolve"] = None
    assert "in 0 iterations," in optimization_line("cyclic", block)
