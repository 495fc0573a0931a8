import os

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


@pytest.fixture(scope="session", autouse=True)
def build_cache(tmp_path_factory):
    """Builds go to a private cache: tests never use or touch a user's builds."""
    root = tmp_path_factory.mktemp("build-cache")
    old = os.environ.get("FRACJOINT_CACHE")
    os.environ["FRACJOINT_CACHE"] = str(root)
    yield root
    if old is None:
        os.environ.pop("FRACJOINT_CACHE", None)
    else:
        os.environ["FRACJOINT_CACHE"] = old
