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
