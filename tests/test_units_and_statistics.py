"""Units of the results (rad → nm at the r0 wavelength) and the map statistics of result records."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stgpao.atmosphere import paper_atmosphere, rad2_to_nm2, rad_to_nm
from stgpao.experiments.statistics import map_statistics


def test_one_radian_is_a_wavelength_over_two_pi():
    # at λ = 2π nm one radian of phase is one nanometre of optical path, one rad² one nm²
    lam = 2 * math.pi * 1e-9
    assert float(rad_to_nm(1.0, lam)) == pytest.approx(1.0, rel=1e-15)
    assert float(rad2_to_nm2(3.0, lam)) == pytest.approx(3.0, rel=1e-15)
    # the paper's 500 nm: 1 rad = 79.577 nm; a variance converts as the square of the RMS
    atm = paper_atmosphere()
    assert float(atm.to_nm(1.0)) == pytest.approx(500 / (2 * math.pi), rel=1e-12)
    v = np.array([0.04, 0.5])
    np.testing.assert_allclose(atm.to_nm2(v), atm.to_nm(np.sqrt(v)) ** 2, rtol=1e-14)


def test_map_statistics_of_a_known_map():
    v = np.arange(101.0).reshape(1, 101)[:, ::-1]  # 100 … 0: the order and the shape do not matter
    s = map_statistics(v)
    assert s == {"min": 0.0, "max": 100.0, "median": 50.0, "p05": 5.0, "p95": 95.0}
    assert set(map_statistics(v, percentiles=())) == {"min", "max", "median"}
    assert map_statistics(v, percentiles=(1,))["p01"] == 1.0


@pytest.mark.parametrize("bad", [(101,), (-1,), (5.5,), (True,)])
def test_map_statistics_refuses_bad_percentiles(bad):
    with pytest.raises(ValueError, match="percentiles"):
        map_statistics(np.ones(4), percentiles=bad)
