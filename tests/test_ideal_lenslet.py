"""The ideal-lenslet check: the lit model against a sensor that averages the gradient on a 3× finer grid.

A small aperture (4 × 4 lenslets) keeps it quick; docs/VALIDATION.md has the
paper's 16 × 16 system, where at S/N 100 the ratios depart from 1 (the phase
below the node spacing that the S = 4 nodes cannot carry).
"""

from __future__ import annotations

import pytest

from stgpao.atmosphere import paper_atmosphere
from stgpao.experiments.ideal_lenslet import ideal_lenslet_ratios
from stgpao.geometry import Telescope
from stgpao.system import AOSystem


@pytest.mark.slow
def test_lit_model_is_right_about_an_ideal_lenslet_and_the_stencil_is_pessimistic():
    system = AOSystem(telescope=Telescope(0.8, 0.0, 4), atmosphere=paper_atmosphere(), S=4)
    r = ideal_lenslet_ratios(system, q=3, history=3)["ratio"]
    for snr in ("100", "4"):
        for prior in ("sgp", "waff", "ff"):
            assert 0.95 <= r["lit"][snr][prior] <= 1.05, (snr, prior, r["lit"][snr][prior])
            # the 4-point stencil aliases more than a lenslet average: it predicts more error than there is
            assert r["stencil"][snr][prior] < 0.9


def test_ideal_lenslet_check_refuses_vertex_grids_and_even_refinements():
    system = AOSystem(telescope=Telescope(0.8, 0.0, 4), atmosphere=paper_atmosphere(), S=1)
    with pytest.raises(ValueError, match="pixel grid"):
        ideal_lenslet_ratios(system)
    with pytest.raises(ValueError, match="odd"):
        ideal_lenslet_ratios(AOSystem(telescope=Telescope(0.8, 0.0, 4), atmosphere=paper_atmosphere(), S=4), q=2)
