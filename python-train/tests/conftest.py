"""Shared fixtures: one small simulated farm per test session (a few seconds)."""

from pathlib import Path

import pytest

from nqr_train.sim import config, farm


@pytest.fixture(scope="session")
def small_cfg():
    # Four growers with two captures each, every difficulty of the paper preset.
    return config.preset("paper", growers=4, seed=5, captures=2)


@pytest.fixture(scope="session")
def small_farm(tmp_path_factory, small_cfg) -> Path:
    out = tmp_path_factory.mktemp("farm")
    farm.generate(small_cfg, out, workers=2, progress=False)
    return out
