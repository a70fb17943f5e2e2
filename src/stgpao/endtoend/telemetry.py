"""Open-loop telemetry of the physical SH sensor with photon noise at a chosen S/N.

Noise follows the paper's definition (docs/method.md, "Noise"): white slope noise with
``σ² = mean slope variance / S/N²``, where the slope variance is measured on
the noise-free, gain-calibrated telemetry itself.  The noise is physical:
Poisson photon noise on the HCIPy SH image, drawn with a seeded
``numpy.random.Generator`` (HCIPy's ``NoisyDetector`` draws from NumPy's
global generator, so it integrates the exposure and the draw is done here).
The photon flux that gives ``σ²`` is found on a subset of frames (centroid
photon-noise variance scales as 1/flux; three fixed-point steps), then the
achieved noise variance and S/N are measured on the whole telemetry.

Photon noise is not what the stgpao model assumes in two ways: a partially
illuminated lenslet gets fewer photons, hence more noise (the model's noise
is equal on all slopes), and at S/N 4 a lenslet collects a few tens of
photons only.  Both are measured and reported (``noise_map``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from .optics import PhysicalAO

__all__ = ["Telemetry", "record_telemetry", "flux_for"]


@dataclass
class Telemetry:
    """Open-loop telemetry, frames at ``t = k Δt``.

    Attributes
    ----------
    phase_nodes : (T, n_nodes)
        True phase (rad at λ0) at the stgpao S-grid nodes (from the HCIPy screens:
        exact where the nodes are pixel centres, bilinear otherwise).
    clean : (T, 2M)
        Noise-free physical slopes, calibrated (centroids less the reference
        slopes, :meth:`PhysicalAO.slopes`, divided by the gain), rad/m.
    model : (T, 2M)
        Linear-model slopes ``A φ`` of the same phase (``model_wfs``, by default
        the system's sensor model), rad/m.
    noisy : dict S/N → (T, 2M)
        Calibrated physical slopes with photon noise.
    flux : dict S/N → float
        Photons per frame entering the pupil.
    noise_variance : dict S/N → float
        Measured ``mean((noisy − clean)²)`` (rad²/m²).
    noise_map : dict S/N → (2M,)
        Measured noise variance per slope.
    slope_variance : float
        Measured ``mean(clean²)`` (rad²/m²).
    gain : float
        Sensor gain the raw slopes were divided by.
    """

    phase_nodes: NDArray[np.float64]
    clean: NDArray[np.float64]
    model: NDArray[np.float64]
    noisy: dict[float, NDArray[np.float64]] = field(default_factory=dict)
    flux: dict[float, float] = field(default_factory=dict)
    noise_variance: dict[float, float] = field(default_factory=dict)
    noise_map: dict[float, NDArray[np.float64]] = field(default_factory=dict)
    slope_variance: float = 0.0
    gain: float = 1.0

    @property
    def n_frames(self) -> int:
        return int(self.clean.shape[0])

    def achieved_snr(self, snr: float) -> float:
        """``sqrt(slope variance / measured noise variance)`` for the telemetry at nominal ``snr``."""
        return float(np.sqrt(self.slope_variance / self.noise_variance[snr]))


def _noisy_slopes(psys: PhysicalAO, image: NDArray, flux: float, gain: float, rng: np.random.Generator) -> NDArray:
    return psys.slopes(rng.poisson(image * flux).astype(np.float64)) / gain


def flux_for(
    psys: PhysicalAO,
    images: list[NDArray],
    clean: NDArray,
    target: float,
    gain: float,
    rng: np.random.Generator,
    start: float = 1e5,
) -> float:
    """Photons per frame such that the mean centroid noise variance is ``target``.

    Centroid photon-noise variance scales as 1/flux; three fixed-point steps
    from ``start`` absorb the departure from that law at low photon counts.
    """
    flux = start
    for _ in range(3):
        err = np.array([_noisy_slopes(psys, im, flux, gain, rng) for im in images]) - clean
        var = float(np.mean(err**2))
        flux *= var / target
    return flux


def record_telemetry(
    psys: PhysicalAO,
    phase: NDArray[np.float32],
    snrs: tuple[float, ...],
    gain: float,
    rng: np.random.Generator,
    n_flux_frames: int = 40,
    progress: bool = True,
    model_wfs=None,
) -> Telemetry:
    """Record open-loop telemetry of ``phase`` (T, n_pixels², rad at λ0).

    Two passes over the frames: noise-free slopes first (they define the slope
    variance, hence ``σ²`` for each S/N), then photon-noise slopes at the flux
    that gives that ``σ²`` (the noise-free images of the first pass are kept
    in float32 for the second).
    """
    sysm = psys.system
    wfs = sysm.wfs() if model_wfs is None else model_wfs
    T = phase.shape[0]
    psys.set_dm(None)
    clean = np.empty((T, wfs.n_slopes))
    images: list[NDArray[np.float32]] = []
    for k in tqdm(range(T), desc="SH telemetry (noise-free)", disable=not progress, leave=False):
        im = psys.sh_image(phase[k])
        images.append(im.astype(np.float32))
        clean[k] = psys.slopes(im) / gain
    nodes = psys.sample_nodes(phase)
    tel = Telemetry(phase_nodes=nodes, clean=clean, model=wfs.slopes(nodes), gain=gain)
    tel.slope_variance = float(np.mean(clean**2))

    sub = np.unique(np.linspace(0, T - 1, min(n_flux_frames, T)).astype(int))
    sub_images = [images[k].astype(np.float64) for k in sub]
    for snr in snrs:
        tel.flux[snr] = flux_for(psys, sub_images, clean[sub], tel.slope_variance / snr**2, gain, rng)
    for snr in snrs:
        tel.noisy[snr] = np.empty_like(clean)
    for k in tqdm(range(T), desc="SH telemetry (photon noise)", disable=not progress, leave=False):
        image = images[k].astype(np.float64)
        for snr in snrs:
            tel.noisy[snr][k] = _noisy_slopes(psys, image, tel.flux[snr], gain, rng)
    for snr in snrs:
        err = tel.noisy[snr] - clean
        tel.noise_map[snr] = np.mean(err**2, axis=0)
        tel.noise_variance[snr] = float(np.mean(err**2))
    return tel
