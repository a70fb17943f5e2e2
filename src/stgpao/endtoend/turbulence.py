"""An stgpao :class:`~stgpao.atmosphere.Atmosphere` as HCIPy infinite frozen-flow layers.

Each stgpao layer becomes an ``InfiniteAtmosphericLayer`` on the pupil grid
with ``Cn² = ρ_l · Cn²_total`` (``Cn_squared_from_fried_parameter(r0, λ0)``),
the layer's outer scale and velocity vector ``v_l``.  HCIPy's layer gives
``φ(x, t) = φ0(x + v t)`` (the pattern moves toward −v), stgpao's frozen-flow
convention (docs/method.md), so the velocities are passed unchanged.

What HCIPy does that the stgpao prior does not model, and which the
validation therefore measures: the initial screen is an FFT screen on a grid
16× the pupil (no subharmonics below ``1/(16 D)``); new rows and columns are
extruded by the autoregressive stencil method of Assémat et al. (2006), whose
large-scale statistics are approximate; sub-pixel motion is an order-5 spline
shift of the pixel screen, which slightly low-passes the finest scales.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from ..atmosphere import Atmosphere
from . import require_hcipy

__all__ = ["make_atmosphere", "simulate_phase"]


def make_atmosphere(atmosphere: Atmosphere, grid, seed: np.random.SeedSequence | int):
    """HCIPy ``MultiLayerAtmosphere`` of infinite layers for ``atmosphere`` on ``grid``.

    Parameters
    ----------
    atmosphere : Atmosphere
        stgpao atmosphere (r0 at ``atmosphere.wavelength``, Cn² fractions, velocities).
    grid : hcipy.CartesianGrid
        Regular pupil grid (m).
    seed : SeedSequence or int
        Seeds one child sequence per layer (HCIPy's ``seed`` argument).
    """
    hp = require_hcipy()
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    cn2_total = hp.Cn_squared_from_fried_parameter(atmosphere.r0, atmosphere.wavelength)
    layers = [
        hp.InfiniteAtmosphericLayer(grid, cn2_total * w, L0=float(L0), velocity=np.asarray(v, dtype=float), seed=child)
        for w, L0, v, child in zip(
            atmosphere.weights, atmosphere.outer_scales, atmosphere.velocities, ss.spawn(len(atmosphere.layers))
        )
    ]
    return hp.MultiLayerAtmosphere(layers, scintillation=False)


def simulate_phase(hcipy_atmosphere, n_frames: int, dt: float, wavelength: float, progress: bool = True) -> NDArray[np.float32]:
    """Phase screens at ``t = k dt``, ``k = 0 … n_frames − 1``.

    Returns
    -------
    ndarray, float32, shape (n_frames, n_pixels²)
        Phase in rad at ``wavelength`` (m) on the atmosphere's grid (HCIPy flat order).
    """
    first = np.asarray(hcipy_atmosphere.phase_for(wavelength))
    out = np.empty((n_frames, first.size), dtype=np.float32)
    for k in tqdm(range(n_frames), desc="HCIPy turbulence", disable=not progress, leave=False):
        hcipy_atmosphere.evolve_until(k * dt)
        out[k] = np.asarray(hcipy_atmosphere.phase_for(wavelength))
    return out
