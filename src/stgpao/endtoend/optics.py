"""The physical AO system on one HCIPy pupil grid: SH sensor, DM and science camera.

Geometry follows stgpao exactly (:mod:`stgpao.geometry`): the pupil grid
spans the ``D × D`` lenslet array, ``pixels_per_lenslet`` pixels per lenslet,
pixel centres at ``−D/2 + (m + ½) δ``; the micro-lens array has its lenslet
``(i, j)`` centred at ``(−D/2 + (j + ½) d, −D/2 + (i + ½) d)``.  (HCIPy's
``SquareShackHartmannWavefrontSensorOptics`` centres a lenslet on the optical
axis, which for an even lenslet count is offset by half a lenslet from the
Fried geometry, so the array is built from ``MicroLensArray`` directly.)

Sensor: each lenslet focuses onto its own ``pixels_per_lenslet²`` detector
pixels (HCIPy Fresnel propagation over the focal length; the detector pixel
equals the pupil pixel ``δ``).  The f-number is set so the diffraction scale
``λ F#`` equals ``spot_sampling · δ`` at the WFS wavelength (2: Nyquist).
Centroids come from HCIPy's ``ShackHartmannWavefrontSensorEstimator`` over
stgpao's valid lenslets, in stgpao's order.  With ``detector_binning = b > 1``
the detector pixel is ``b × b`` pupil pixels (the image is binned before a
centre-of-gravity centroid over each lenslet's ``(n/b)²`` pixels), so the
detector design (pixels per lenslet, pixel scale ``b/spot_sampling`` λ/d,
field ``pixels_per_lenslet/spot_sampling`` λ/d) is chosen apart from the
pupil sampling.  With 12 pupil pixels per lenslet the S = 4 nodes of stgpao
lie on pixel centres (node ``k`` on pixel ``3k + 1``): the phase at the nodes
is then sampled exactly.  A centroid offset ``Δ`` (m on the
detector) is the tilt angle ``Δ / f``; the *raw* slope in stgpao units (rad/m
of phase at the atmosphere's wavelength ``λ0``) is ``(Δ / f) · 2π / λ0``.
The calibrated slope divides it by the sensor gain measured in
:mod:`.calibration`.

Reference slopes: like any SH, the sensor is operated against the centroids
it gives on a flat wavefront (:attr:`PhysicalAO.reference_slopes`), and its
measured slopes are the centroids less those (:meth:`PhysicalAO.slopes`).
They are zero on a fully lit lenslet but not on a partly lit one: the light
its lit neighbour spreads onto its pixels has no counterpart from the dark
side, a static offset toward the pupil inside of 0.29 of the turbulent
slope RMS on average over the 52 partly lit lenslets of the paper's system.

DM: HCIPy ``DeformableMirror`` with Gaussian influence functions of coupling
``κ`` at one pitch, at stgpao's used actuators (lenslet corners).  A stgpao
coefficient ``c`` (rad of phase at ``λ0`` per unit influence) is a surface
``c λ0 / (4π)`` (reflection doubles the optical path).

Phase arrays in this module are flat HCIPy fields over the pupil grid in rad
at ``λ0`` (achromatic optical path), converted to each wavelength on use.
"""

from __future__ import annotations

import math
import warnings
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..system import AOSystem
from . import require_hcipy

__all__ = ["PhysicalAO"]


class PhysicalAO:
    """HCIPy model of an stgpao :class:`~stgpao.system.AOSystem`.

    Parameters
    ----------
    system : AOSystem
        The stgpao system (telescope, DM coupling, atmosphere wavelength).
    pixels_per_lenslet : int
        Pupil (and detector) pixels per lenslet side; 8 by default.
    wfs_wavelength : float
        WFS wavelength in metres (0.79 µm).
    science_wavelength : float
        Science wavelength in metres (1.65 µm, H band).
    spot_sampling : float
        ``λ_wfs F# / δ``: pupil pixels per diffraction unit (2 = Nyquist when unbinned).
    detector_binning : int
        Pupil pixels per detector pixel side (divides ``pixels_per_lenslet``).
    psf_sampling, psf_radius : float
        Science focal grid: pixels per ``λ/D`` and radius in ``λ/D``.
    """

    def __init__(
        self,
        system: AOSystem,
        pixels_per_lenslet: int = 8,
        wfs_wavelength: float = 0.79e-6,
        science_wavelength: float = 1.65e-6,
        spot_sampling: float = 2.0,
        psf_sampling: float = 4.0,
        psf_radius: float = 12.0,
        detector_binning: int = 1,
    ) -> None:
        hp = require_hcipy()
        self.detector_binning = int(detector_binning)
        if self.detector_binning < 1 or int(pixels_per_lenslet) % self.detector_binning:
            raise ValueError(
                f"detector_binning must be an integer >= 1 dividing pixels_per_lenslet={pixels_per_lenslet}, "
                f"got {detector_binning!r}"
            )
        self.system = system
        tel = system.telescope
        self.D, self.N, self.d = tel.diameter, tel.n_lenslets, tel.pitch
        self.pixels_per_lenslet = int(pixels_per_lenslet)
        self.n_pixels = self.N * self.pixels_per_lenslet
        self.delta = self.D / self.n_pixels
        self.wavelength0 = system.atmosphere.wavelength
        self.wfs_wavelength = float(wfs_wavelength)
        self.science_wavelength = float(science_wavelength)
        self.spot_sampling = float(spot_sampling)

        self.grid = hp.make_pupil_grid(self.n_pixels, self.D)
        aperture = hp.make_obstructed_circular_aperture(self.D, tel.obstruction)
        self.aperture = hp.evaluate_supersampled(aperture, self.grid, 4)
        self.pupil = np.asarray(self.aperture) > 0.5  # pixels used for pupil statistics

        # Shack–Hartmann optics aligned with stgpao's lenslets.
        self.f_number = self.spot_sampling * self.delta / self.wfs_wavelength
        self.focal_length = self.f_number * self.d
        centres = -self.D / 2 + (np.arange(self.N) + 0.5) * self.d
        mla_grid = hp.CartesianGrid(hp.SeparatedCoords((centres, centres)))
        mla = hp.MicroLensArray(self.grid, mla_grid, self.focal_length)
        self.wfs_optics = hp.ShackHartmannWavefrontSensorOptics(self.grid, mla)
        li = tel.lenslet_index
        valid = np.zeros(self.N * self.N, dtype=bool)
        valid[li[:, 0] * self.N + li[:, 1]] = True  # SeparatedCoords: x varies fastest
        self.estimator = hp.ShackHartmannWavefrontSensorEstimator(self.wfs_optics.mla_grid, self.wfs_optics.mla_index, valid)
        # HCIPy lists the valid lenslets row-major; stgpao's order is the telescope's (a subaperture map's)
        key = li[:, 0] * self.N + li[:, 1]
        self._estimator_order = np.argsort(np.argsort(key))  # HCIPy position of stgpao's lenslet k
        est_xy = np.asarray(self.estimator.estimation_grid.points)[self._estimator_order]
        want = np.stack([centres[li[:, 1]], centres[li[:, 0]]], axis=1)
        if not np.allclose(est_xy, want):
            raise RuntimeError("internal error: HCIPy lenslet order differs from stgpao's")
        self.detector = hp.NoisyDetector(self.grid, include_photon_noise=False)

        # Deformable mirror at stgpao's used actuators.
        dm = system.dm
        if abs(dm.pitch - self.d) > 1e-9 * self.d:
            raise ValueError(f"the physical model's DM has the lenslet pitch {self.d:g} m; this DM's pitch is {dm.pitch:g} m")
        ifs = hp.make_gaussian_influence_functions(self.grid, self.N + 1, self.d, crosstalk=dm.coupling, cutoff=dm.cutoff)
        used = dm.actuator_index[:, 0] * (self.N + 1) + dm.actuator_index[:, 1]
        tm = ifs.transformation_matrix
        tm = tm.tocsc()[:, used] if sp.issparse(tm) else np.asarray(tm)[:, used]
        self.dm = hp.DeformableMirror(hp.ModeBasis(tm, self.grid))

        # Science camera.
        self.focal_grid = hp.make_focal_grid(psf_sampling, psf_radius, spatial_resolution=self.science_wavelength / self.D)
        self.science_propagator = hp.FraunhoferPropagator(self.grid, self.focal_grid)
        self._hp = hp
        ref = self.science_propagator(self.wavefront(np.zeros(self.grid.size), self.science_wavelength))
        self.psf_reference_peak = float(np.max(ref.power))
        self.psf_reference = np.asarray(ref.power) / self.psf_reference_peak

    # ------------------------------------------------------------------ units
    @property
    def raw_slope_per_metre(self) -> float:
        """Factor from centroid offset (m on the detector) to raw slope (rad/m at λ0)."""
        return 2 * math.pi / (self.focal_length * self.wavelength0)

    def tilt_in_lambda_over_d(self, slope: NDArray | float) -> NDArray[np.float64]:
        """Slope (rad/m at λ0) → lenslet tilt in units of ``λ_wfs / d``."""
        return np.asarray(slope) * self.wavelength0 / (2 * math.pi) / (self.wfs_wavelength / self.d)

    # ------------------------------------------------------------ wavefronts
    def wavefront(self, phase: NDArray, wavelength: float, power: float = 1.0):
        """HCIPy ``Wavefront`` through the pupil with ``phase`` (rad at λ0) at ``wavelength`` (m)."""
        ph = np.asarray(phase, dtype=np.float64) * (self.wavelength0 / wavelength)
        wf = self._hp.Wavefront(self.aperture * np.exp(1j * ph), wavelength)
        wf.total_power = power
        return wf

    def set_dm(self, coefs: NDArray | None) -> None:
        """Set the DM to stgpao coefficients ``coefs`` (rad at λ0), or flatten it with ``None``."""
        if coefs is None:
            self.dm.flatten()
        else:
            self.dm.actuators = np.asarray(coefs, dtype=np.float64) * self.wavelength0 / (4 * math.pi)

    def dm_phase(self, coefs: NDArray) -> NDArray[np.float64]:
        """Phase (rad at λ0) the DM adds in reflection for coefficients ``coefs``."""
        self.set_dm(coefs)
        return np.asarray(self.dm.surface) * (4 * math.pi / self.wavelength0)

    def sh_image(self, phase: NDArray, power: float = 1.0, dt: float = 1.0) -> NDArray[np.float64]:
        """Expected SH detector image (photons per pixel) for pupil ``phase`` (rad at λ0).

        ``power`` is the photon rate entering the pupil per unit ``dt``; the
        image holds ``power · dt`` photons less what falls outside the detector.
        """
        wf = self.wavefront(phase, self.wfs_wavelength, power)
        self.detector.integrate(self.wfs_optics(wf), dt)
        return np.asarray(self.detector.read_out(), dtype=np.float64)

    def raw_slopes(self, image: NDArray) -> NDArray[np.float64]:
        """Centroids of ``image`` → raw slopes ``[s_x (M), s_y (M)]`` (rad/m at λ0, gain 1 assumed).

        A lenslet that received no photon gives a zero slope.
        """
        if self.detector_binning > 1:
            return self._binned_centroids(image)
        field = self._hp.Field(np.asarray(image, dtype=np.float64), self.grid)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # scipy.ndimage.measurements in HCIPy
            warnings.simplefilter("ignore", RuntimeWarning)  # 0/0 in an empty lenslet
            c = np.asarray(self.estimator.estimate([field]), dtype=np.float64)
        s = c[:, self._estimator_order].reshape(-1) * self.raw_slope_per_metre
        s[~np.isfinite(s)] = 0.0
        return s

    @cached_property
    def reference_slopes(self) -> NDArray[np.float64]:
        """Raw slopes of a flat wavefront (2M,), rad/m at λ0: the SH's reference centroids (noise-free)."""
        return self.raw_slopes(self.sh_image(np.zeros(self.grid.size)))

    def slopes(self, image: NDArray) -> NDArray[np.float64]:
        """Measured slopes of ``image``: raw centroids less :attr:`reference_slopes` (rad/m at λ0, gain 1 assumed)."""
        return self.raw_slopes(image) - self.reference_slopes

    def _binned_centroids(self, image: NDArray) -> NDArray[np.float64]:
        """Centre-of-gravity slopes over ``b × b`` binned detector pixels, stgpao's lenslet order."""
        N, n, b = self.N, self.pixels_per_lenslet, self.detector_binning
        nb = n // b
        img = np.asarray(image, dtype=np.float64).reshape(N, nb, b, N, nb, b).sum(axis=(2, 5))  # [i, py, j, px]
        li = self.system.telescope.lenslet_index
        blocks = img[li[:, 0], :, li[:, 1], :]  # (M, nb, nb) indexed [py, px]
        c = (np.arange(nb) + 0.5) * b * self.delta - self.d / 2  # binned pixel centres from the lenslet centre (m)
        tot = blocks.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            cx = np.einsum("mij,j->m", blocks, c) / tot
            cy = np.einsum("mij,i->m", blocks, c) / tot
        s = np.concatenate([cx, cy]) * self.raw_slope_per_metre
        s[~np.isfinite(s)] = 0.0
        return s

    def psf(self, phase: NDArray) -> NDArray[np.float64]:
        """Science PSF (flat over ``focal_grid``) for residual ``phase`` (rad at λ0), peak of the perfect PSF = 1."""
        wf = self.wavefront(phase, self.science_wavelength)
        return np.asarray(self.science_propagator(wf).power) / self.psf_reference_peak

    # --------------------------------------------------------------- sampling
    @cached_property
    def node_sampler(self) -> sp.csr_matrix:
        """Sparse bilinear interpolation (n_nodes × n_pixels) from the pupil grid to stgpao's S-grid nodes.

        Uses the system's discretization ``S`` (``system.wfs().grid.xy``).
        """
        xy = self.system.wfs().grid.xy
        return self.sampler(xy)

    def sampler(self, xy: NDArray[np.float64]) -> sp.csr_matrix:
        """Sparse bilinear interpolation matrix (n_points × n_pixels) at points ``xy`` (m)."""
        n = self.n_pixels
        fx = (xy[:, 0] + self.D / 2) / self.delta - 0.5
        fy = (xy[:, 1] + self.D / 2) / self.delta - 0.5
        ix = np.clip(np.floor(fx).astype(int), 0, n - 2)
        iy = np.clip(np.floor(fy).astype(int), 0, n - 2)
        ax, ay = fx - ix, fy - iy
        rows, cols, vals = [], [], []
        for dy, wy in ((0, 1 - ay), (1, ay)):
            for dx, wx in ((0, 1 - ax), (1, ax)):
                rows.append(np.arange(len(xy)))
                cols.append((iy + dy) * n + (ix + dx))  # HCIPy flat order: x fastest
                vals.append(wy * wx)
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(len(xy), n * n))

    def sample_nodes(self, phase: NDArray) -> NDArray[np.float64]:
        """Phase (rad) on the pupil grid, shape ``(..., n_pixels²)`` → stgpao nodes ``(..., n_nodes)``."""
        phase = np.asarray(phase)
        flat = phase.reshape(-1, phase.shape[-1])
        out = (self.node_sampler @ flat.T.astype(np.float64)).T
        return out.reshape(phase.shape[:-1] + (self.node_sampler.shape[0],))

    def pupil_rms(self, phase: NDArray) -> NDArray[np.float64]:
        """Piston-removed RMS over the pupil pixels of phase(s) ``(..., n_pixels²)`` (same unit)."""
        p = np.asarray(phase)[..., self.pupil]
        p = p - p.mean(axis=-1, keepdims=True)
        return np.sqrt(np.mean(p**2, axis=-1))

    def image(self, flat: NDArray) -> NDArray:
        """Flat pupil-grid field → ``(n_pixels, n_pixels)`` image indexed ``[iy, ix]``."""
        return np.asarray(flat).reshape(self.n_pixels, self.n_pixels)

    def to_dict(self) -> dict:
        return {
            "pixels_per_lenslet": self.pixels_per_lenslet,
            "n_pixels": self.n_pixels,
            "pixel_m": self.delta,
            "wfs_wavelength": self.wfs_wavelength,
            "science_wavelength": self.science_wavelength,
            "spot_sampling": self.spot_sampling,
            "detector_binning": self.detector_binning,
            "detector_pixels_per_lenslet": self.pixels_per_lenslet // self.detector_binning,
            "detector_pixel_lambda_over_d": self.detector_binning / self.spot_sampling,
            "field_lambda_over_d": self.pixels_per_lenslet / self.spot_sampling,
            "f_number": self.f_number,
            "focal_length_m": self.focal_length,
            "detector_pixel_arcsec": self.delta / self.focal_length * 206264.806,
            "lenslet_fov_arcsec": self.d / self.focal_length * 206264.806,
            "lambda_over_d_arcsec": self.wfs_wavelength / self.d * 206264.806,
        }
