import numpy as np
import pytest

from fracjoint.derive import load_model, packaged_model_path


@pytest.fixture(scope="session")
def paper_model():
    return load_model()


@pytest.fixture(scope="session")
def three_link_model():
    return load_model(packaged_model_path("three_link"))


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)
