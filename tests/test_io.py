"""Result files and all-or-nothing directories (bip_opt.io), in-process."""

from __future__ import annotations

import os

import pytest

from bip_opt.errors import BipOptError
from bip_opt.io import MANIFEST, StagedDirectory, read_results, write_manifest, write_summary

from fake_results import make_fake_results


def listing(d):
    return sorted(p.name for p in d.iterdir())


def test_commit_replaces_the_old_directory_as_a_whole(tmp_path):
    old = make_fake_results(tmp_path / "res", n=10)
    (old / "plots").mkdir()  # stale plots of the old run go with it
    (old / "plots" / "torques.png").write_bytes(b"png")
    write_manifest(old, "results directory", "old-run")
    with StagedDirectory(old) as stage:
        assert stage.path.parent == tmp_path and stage.path.name.startswith(".res.staging-")
        write_summary(stage.path / "summary.json", {"run_id": stage.run_id, "sequence": []})
        assert listing(old) == [MANIFEST, "cyclic_dsp.npz", "cyclic_ssp.npz", "plots", "summary.json"]
        stage.commit()
    assert listing(old) == [MANIFEST, "summary.json"]
    assert read_results(old)[0]["run_id"] == stage.run_id
    assert listing(tmp_path) == ["res"]  # no staging, old copy or lock left


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_leaving_without_commit_keeps_the_old_directory(tmp_path, exc):
    old = make_fake_results(tmp_path / "res", n=10)
    before = {p.name: p.read_bytes() for p in old.iterdir()}
    with pytest.raises(exc):
        with StagedDirectory(old) as stage:
            (stage.path / "summary.json").write_text("{}")
            raise exc
    assert {p.name: p.read_bytes() for p in old.iterdir()} == before
    assert listing(tmp_path) == ["res"]


def test_parents_made_for_a_run_that_fails_are_removed(tmp_path):
    with pytest.raises(RuntimeError):
        with StagedDirectory(tmp_path / "a" / "b" / "res"):
            raise RuntimeError
    assert listing(tmp_path) == []


def test_a_second_writer_is_refused_naming_the_first(tmp_path):
    target = tmp_path / "res"
    with StagedDirectory(target) as first:
        with pytest.raises(BipOptError) as err:
            with StagedDirectory(target):
                pass
        msg = str(err.value)
        assert str(target) in msg and f"pid {os.getpid()}" in msg and first.run_id in msg
        assert first.path.is_dir()  # the refused one did not disturb the first
    assert listing(tmp_path) == []


def test_leftovers_of_a_killed_run_do_not_block_and_are_cleaned(tmp_path):
    old = make_fake_results(tmp_path / "res", n=10)
    # a run killed by SIGKILL: its lock file (no longer locked: the kernel released it) and staging
    (tmp_path / ".res.lock").write_text('{"pid": 999999999, "run_id": "dead"}\n')
    (tmp_path / ".res.staging-dead").mkdir()
    (tmp_path / ".res.staging-dead" / "start_ssp.npz").write_bytes(b"half")
    with StagedDirectory(old) as stage:
        assert listing(tmp_path) == [".res.lock", stage.path.name, "res"]
    assert listing(tmp_path) == ["res"]
    assert "summary.json" in listing(old)


def test_a_run_killed_between_the_two_renames_is_repaired(tmp_path):
    """Killed after moving the old directory away and before moving the new one in: the
    old one, the last complete directory, is put back by the next run."""
    make_fake_results(tmp_path / "res", n=10)
    os.rename(tmp_path / "res", tmp_path / ".res.old-dead")
    with StagedDirectory(tmp_path / "res"):
        pass
    assert listing(tmp_path) == ["res"]
    read_results(tmp_path / "res")


def test_a_folder_that_is_not_ours_is_never_replaced(tmp_path):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "thesis.tex").write_text("years of work\n")
    with pytest.raises(BipOptError, match="not written by bip-opt"):
        with StagedDirectory(d) as stage:
            stage.commit()
    assert listing(d) == ["thesis.tex"]
    assert listing(tmp_path) == ["mine"]
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(BipOptError, match="not a directory"):
        StagedDirectory(f).__enter__()


def test_a_symbolic_link_is_followed_and_kept(tmp_path):
    real = make_fake_results(tmp_path / "run5", n=10)
    link = tmp_path / "latest"
    link.symlink_to(real)
    with StagedDirectory(link) as stage:
        write_summary(stage.path / "summary.json", {"run_id": stage.run_id, "sequence": []})
        stage.commit()
    assert link.is_symlink() and read_results(link)[0]["run_id"] == stage.run_id


def test_a_ctrl_c_inside_foreign_code_is_delivered_when_it_returns():
    """interrupts_after: a SIGINT received inside the block (where a C library would swallow
    the KeyboardInterrupt, as CasADi does inside IPOPT) is not raised there, but right after."""
    import signal

    from bip_opt.io import interrupts_after

    reached = []
    # Python's own handler, as in a terminal (a shell's background job inherits SIGINT ignored)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            with interrupts_after():
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(1000):  # the handler has run by now: it only recorded the signal
                    pass
                reached.append("the end of the block")
        assert reached == ["the end of the block"]
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    finally:
        signal.signal(signal.SIGINT, before)
