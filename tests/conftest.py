import numpy as np
import pytest

from bip_opt.model import BipModel


@pytest.fixture(scope="session")
def bip():
    return BipModel()


@pytest.fixture
def rng():
    return np.random.default_rng(20041011)
