"""Shared small systems for the tests."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import Atmosphere, Layer, paper_atmosphere
from stgpao.geometry import Telescope


@pytest.fixture
def atm() -> Atmosphere:
    return paper_atmosphere()


@pytest.fixture
def tiny_telescope() -> Telescope:
    """4×4 lenslets over 0.8 m, no obstruction (0.2 m pitch, like the paper)."""
    return Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4)


@pytest.fixture
def two_layer_atm() -> Atmosphere:
    """Two layers with non-integer grid shifts per frame (keeps the state-space prior invertible)."""
    return Atmosphere(
        r0=0.15,
        L0=20.0,
        layers=(Layer(cn2=0.7, speed=8.3, direction=31.0), Layer(cn2=0.3, speed=17.0, direction=200.0)),
        dt=2e-3,
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
