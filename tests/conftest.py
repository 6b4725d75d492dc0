import numpy as np
import pytest

from bip_opt.model import BipModel


@pytest.fixture(scope="session")
def bip():
    return BipModel()


@pytest.fixture(scope="session")
def walk(tmp_path_factory, bip):
    """The default walk, solved once for the session (about 30 s on two cores):
    (configuration, summary, results directory).  tests/test_walk.py checks it;
    tests/test_sim.py simulates it."""
    from bip_opt.gait.config import load_config
    from bip_opt.gait.sequence import run, walk_specs

    out = tmp_path_factory.mktemp("walk")
    cfg = load_config()
    summary = run(walk_specs(bip, cfg), bip, cfg, out, workers=2)
    return cfg, summary, out


@pytest.fixture
def rng():
    return np.random.default_rng(20041011)


def assert_refused_before_any_solve(capsys, tmp_path, text: str, key: str, needle: str, step=(),
                                    command: str = "step", args=(), monkeypatch=None) -> None:
    """``bip-opt step [step] --config`` (or ``command``) a file of ``text`` exits 2 with one
    line naming ``key`` and ``needle``, and writes no results directory; with
    ``monkeypatch``, a phase solve on the way fails the test (the refusal comes first)."""
    from bip_opt import cli

    if monkeypatch is not None:
        import bip_opt.gait.sequence as sequence

        def solved(*a, **k):
            raise AssertionError("a phase was solved before the refusal")

        monkeypatch.setattr(sequence, "solve_phase", solved)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    code = cli.main([command, *step, "--config", str(path), "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and needle in lines[0], err
    assert not out.exists()
