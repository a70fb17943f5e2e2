"""Telescope pupil, Shack–Hartmann lenslet grid and the phase grids of every discretization.

Coordinates are metres in the pupil plane, origin at the pupil centre; images
are indexed ``[iy, ix]`` with ``y`` growing with the row index.  Lenslet
``(i, j)`` covers ``x ∈ [−D/2 + j d, −D/2 + (j+1) d]``, ``y`` likewise with
``i``, where ``d = D / N`` is the lenslet pitch.

Discretizations ``S`` (paper sec. 5.3, docs/method.md):

* ``1`` – Fried geometry: phase at the ``(N+1)²`` lenslet corners (node
  spacing ``h = d``).
* ``"2+1"`` – extended Fried: corners plus the points between them,
  ``(2N+1)²`` nodes, ``h = d/2``.
* integer ``S >= 2`` (the paper uses 4, 6, 8) – ``S × S`` pixels per lenslet,
  phase at pixel centres, ``(N S)²`` nodes, ``h = d/S``.

Every lenslet then touches an ``F × F`` block of nodes starting at node
``stride · (i, j)`` (``F = 2, 3, S`` and ``stride = 1, 2, S``), which is what
makes the covariances stationary tables (docs/method.md, "Stationarity").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Union

import numpy as np
from numpy.typing import NDArray

from .checks import check_finite, check_int, check_positive

__all__ = ["Discretization", "parse_discretization", "Telescope", "PhaseGrid", "paper_telescope"]

Discretization = Union[int, str]
KNOWN_DISCRETIZATIONS = (1, "2+1", 4, 6, 8)


def parse_discretization(S: object) -> Discretization:
    """Normalise a discretization ``S``.

    Accepts ``1`` (Fried), ``"2+1"`` (extended Fried) and integers ``S >= 2``
    (``S × S`` pixels per lenslet; the paper uses 4, 6 and 8).  Strings of
    integers (``"4"``) are accepted too.  Anything else raises ``ValueError``.
    """
    if isinstance(S, str):
        s = S.strip().replace(" ", "")
        if s in ("2+1", "2plus1", "extended"):
            return "2+1"
        if s.isdigit():
            S = int(s)
        else:
            raise ValueError(f"S (WFS discretization) must be 1, '2+1' or an integer >= 2, got {S!r}")
    if isinstance(S, bool) or not isinstance(S, (int, np.integer)) or S < 1:
        raise ValueError(f"S (WFS discretization) must be 1, '2+1' or an integer >= 2, got {S!r}")
    return int(S)


@dataclass(frozen=True)
class Telescope:
    """Circular telescope pupil with a central obstruction and an N×N lenslet array.

    Parameters
    ----------
    diameter : float
        Pupil diameter ``D`` in metres.
    obstruction : float
        Central obstruction as a fraction of ``D`` (0 <= obstruction < 1).
    n_lenslets : int
        Lenslets across the pupil, ``N``.
    illumination_threshold : float
        A lenslet is valid when at least this fraction of its area is in the
        pupil (0 < threshold <= 1).
    """

    diameter: float = 3.2
    obstruction: float = 0.14
    n_lenslets: int = 16
    illumination_threshold: float = 0.5

    def __post_init__(self) -> None:
        # store plain numbers: a numeric string or a numpy scalar is converted or refused here, not later
        object.__setattr__(self, "diameter", check_positive("diameter", self.diameter))
        obstruction = check_finite("obstruction", self.obstruction)
        if not (0 <= obstruction < 1):
            raise ValueError(f"obstruction must be in [0, 1), got {self.obstruction!r}")
        object.__setattr__(self, "obstruction", obstruction)
        object.__setattr__(self, "n_lenslets", check_int("n_lenslets", self.n_lenslets, 1))
        t = check_finite("illumination_threshold", self.illumination_threshold)
        if not (0 < t <= 1):
            raise ValueError(f"illumination_threshold must be in (0, 1], got {self.illumination_threshold!r}")
        object.__setattr__(self, "illumination_threshold", t)

    @property
    def pitch(self) -> float:
        """Lenslet pitch ``d = D / N`` in metres (also the DM actuator pitch)."""
        return self.diameter / self.n_lenslets

    def in_pupil(self, x: NDArray, y: NDArray) -> NDArray[np.bool_]:
        """True where ``(x, y)`` (metres) lies in the annular pupil."""
        r = np.hypot(x, y)
        R = self.diameter / 2
        return (r <= R) & (r >= self.obstruction * R)

    @cached_property
    def illuminated_fraction(self) -> NDArray[np.float64]:
        """Fraction of each lenslet's area inside the pupil, shape (N, N), from 32×32 sub-samples."""
        N, d, n = self.n_lenslets, self.pitch, 32
        sub = (np.arange(n) + 0.5) / n * d
        corner = -self.diameter / 2 + np.arange(N) * d
        cx = corner[:, None, None] + sub[None, None, :]  # (N, 1, n): x of the sub-samples, lenslet column j
        out = np.empty((N, N))
        for i in range(N):  # one lenslet row at a time: memory O(N n²), not O(N² n²)
            cy = corner[i] + sub[:, None]  # (n, 1)
            out[i] = self.in_pupil(cx, cy[None]).mean(axis=(1, 2))
        return out

    @cached_property
    def valid_lenslets(self) -> NDArray[np.bool_]:
        """Mask (N, N) of valid subapertures (illuminated fraction >= threshold)."""
        return self.illuminated_fraction >= self.illumination_threshold - 1e-12

    @cached_property
    def lenslet_index(self) -> NDArray[np.int64]:
        """(M, 2) array of (i, j) = (row, column) of valid lenslets, row-major order.

        Raises ``ValueError`` when no lenslet is valid (e.g. an obstruction
        near 1, or a threshold no lenslet reaches).
        """
        iy, ix = np.nonzero(self.valid_lenslets)
        if iy.size == 0:
            raise ValueError(
                f"no valid lenslet: with obstruction={self.obstruction:g}, n_lenslets={self.n_lenslets} and "
                f"illumination_threshold={self.illumination_threshold:g} no lenslet is lit enough "
                f"(largest lit fraction {float(self.illuminated_fraction.max()):.3g}); "
                "lower the obstruction or the illumination_threshold"
            )
        return np.stack([iy, ix], axis=1)

    @property
    def n_valid(self) -> int:
        """Number of valid subapertures ``M``."""
        return int(self.lenslet_index.shape[0])

    def to_dict(self) -> dict:
        return {
            "diameter": self.diameter,
            "obstruction": self.obstruction,
            "n_lenslets": self.n_lenslets,
            "illumination_threshold": self.illumination_threshold,
        }


def paper_telescope() -> Telescope:
    """The paper's telescope: 3.2 m, 14 % central obstruction, 16×16 lenslets."""
    return Telescope(diameter=3.2, obstruction=0.14, n_lenslets=16)


class PhaseGrid:
    """The phase nodes of one discretization ``S`` over a telescope's valid lenslets.

    Attributes
    ----------
    S : int or "2+1"
    h : float
        Node spacing in metres.
    stride : int
        Node offset between neighbouring lenslets.
    footprint : int
        Nodes per lenslet side ``F``.
    n_side : int
        Nodes across the full square grid.
    node_offset : float
        Node ``k`` lies at ``−D/2 + (k + node_offset) h`` (0 on the Fried grids,
        1/2 on the pixel grids, whose nodes are pixel centres).
    node_index : ndarray (n_nodes, 2)
        (iy, ix) of the nodes in use (those of valid lenslets), row-major.
    """

    def __init__(self, telescope: Telescope, S: Discretization) -> None:
        self.telescope = telescope
        self.S = parse_discretization(S)
        N, d = telescope.n_lenslets, telescope.pitch
        if self.S == 1:
            self.kind, self.stride, self.footprint, self.h, self.node_offset = "fried", 1, 2, d, 0.0
        elif self.S == "2+1":
            self.kind, self.stride, self.footprint, self.h, self.node_offset = "extended_fried", 2, 3, d / 2, 0.0
        else:
            S_ = int(self.S)
            self.kind, self.stride, self.footprint, self.h, self.node_offset = "pixel", S_, S_, d / S_, 0.5
        self.n_side = self.stride * (N - 1) + self.footprint
        mask = np.zeros((self.n_side, self.n_side), dtype=bool)
        F, s = self.footprint, self.stride
        for i, j in telescope.lenslet_index:
            mask[s * i : s * i + F, s * j : s * j + F] = True
        self.mask = mask
        iy, ix = np.nonzero(mask)
        self.node_index = np.stack([iy, ix], axis=1)

    @property
    def n_nodes(self) -> int:
        """Number of phase nodes in use."""
        return int(self.node_index.shape[0])

    @property
    def coordinates_1d(self) -> NDArray[np.float64]:
        """Node coordinate along one axis (metres), length ``n_side``."""
        return -self.telescope.diameter / 2 + (np.arange(self.n_side) + self.node_offset) * self.h

    @property
    def xy(self) -> NDArray[np.float64]:
        """(n_nodes, 2) node positions (x, y) in metres."""
        c = self.coordinates_1d
        return np.stack([c[self.node_index[:, 1]], c[self.node_index[:, 0]]], axis=1)

    def lenslet_origins(self) -> NDArray[np.int64]:
        """(M, 2) node index (iy, ix) of each valid lenslet's first footprint node."""
        return self.stride * self.telescope.lenslet_index

    def to_image(self, values: NDArray) -> NDArray[np.float64]:
        """Vector over the nodes in use → ``(n_side, n_side)`` image, NaN elsewhere."""
        values = np.asarray(values)
        if values.shape[-1] != self.n_nodes:
            raise ValueError(f"values must have {self.n_nodes} entries on the last axis, got {values.shape}")
        img = np.full(values.shape[:-1] + (self.n_side, self.n_side), np.nan)
        img[..., self.node_index[:, 0], self.node_index[:, 1]] = values
        return img

    def to_vector(self, image: NDArray) -> NDArray[np.float64]:
        """``(n_side, n_side)`` image → vector over the nodes in use."""
        image = np.asarray(image)
        if image.shape[-2:] != (self.n_side, self.n_side):
            raise ValueError(f"image must be {self.n_side}×{self.n_side}, got {image.shape}")
        return image[..., self.node_index[:, 0], self.node_index[:, 1]]

    def extent(self) -> tuple[float, float, float, float]:
        """Matplotlib ``extent`` (left, right, bottom, top) of the images, metres."""
        c = self.coordinates_1d
        return (c[0] - self.h / 2, c[-1] + self.h / 2, c[0] - self.h / 2, c[-1] + self.h / 2)
