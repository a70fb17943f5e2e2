"""Empirical space–time slope cross-covariance tables from telemetry.

The mirror image of :meth:`stgpao.covariance.CovarianceTables.slope_slope`:
for frame lag ``τ`` (frames) and lenslet displacement ``Δ = (Δi, Δj)``
(rows, columns),

    E_αβ(Δ, τ) = Σ s_α(u + Δ, t + τ) s_β(u, t) / n(Δ, τ),

summed over valid lenslets ``u`` and frames ``t`` where both slopes exist
(``α, β ∈ {x, y}``), ``n`` the number of such pairs.  Each frame's ``s_x``
and ``s_y`` are embedded on the N×N lenslet grid (zeros at invalid lenslets
and at dropout frames), all frames are Fourier transformed at once over the
lenslet grid (zero-padded to at least ``2N − 1`` so that nothing wraps), and
for each lag the spectrum products ``conj(F_β(t)) F_α(t + τ)`` are summed
over ``t``.  The pair counts are the same correlation of the masks, which
factorises into (valid frame pairs) × (valid lenslet pairs).

The sums are kept per time block (pairs are assigned to the block of their
earlier frame ``t``), so leave-one-block-out tables for a jackknife cost no
further transforms.  The slopes are taken as zero-mean (turbulence and noise
are); no mean is removed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
from numpy.typing import NDArray

from ..geometry import Telescope

__all__ = ["PAIRS", "EmpiricalTables", "empirical_tables", "embed_slopes"]

#: Order of the four slope pairs ``αβ`` on the table axis.
PAIRS = ("xx", "xy", "yx", "yy")


def embed_slopes(
    slopes: NDArray[np.float64], telescope: Telescope, use: NDArray[np.bool_] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Slope frames ``(T, 2M)`` as maps ``(T, N, N)`` of ``s_x`` and ``s_y``, and the valid-frame mask.

    Invalid lenslets, lenslets left out by ``use`` ((M,) bool over the valid
    lenslets) and dropout frames (any NaN in the row) hold zeros.
    """
    slopes = np.asarray(slopes, dtype=np.float64)
    M, N = telescope.n_valid, telescope.n_lenslets
    if slopes.ndim != 2 or slopes.shape[1] != 2 * M:
        raise ValueError(f"slopes must be (T, {2 * M}) for this telescope ({M} valid lenslets), got shape {slopes.shape}")
    ok = ~np.isnan(slopes).any(axis=1)
    li = telescope.lenslet_index
    if use is not None:
        use = np.asarray(use, dtype=bool)
        if use.shape != (M,):
            raise ValueError(f"use must be a boolean mask over the {M} valid lenslets, got shape {use.shape}")
        li = li[use]
        slopes = np.concatenate([slopes[:, :M][:, use], slopes[:, M:][:, use]], axis=1)
        M = int(use.sum())
    T = slopes.shape[0]
    X = np.zeros((T, N, N))
    Y = np.zeros((T, N, N))
    rows = np.nonzero(ok)[0][:, None]
    X[rows, li[None, :, 0], li[None, :, 1]] = slopes[ok, :M]
    Y[rows, li[None, :, 0], li[None, :, 1]] = slopes[ok, M:]
    return X, Y, ok


@dataclass
class EmpiricalTables:
    """Block sums of slope products and pair counts by lenslet displacement and frame lag.

    Attributes
    ----------
    lags : ndarray of int, (L,)
        Frame lags ``τ >= 0``.
    dt : float
        Frame period (s).
    n_lenslets : int
        ``N``; tables are ``(2N−1, 2N−1)`` indexed ``[N−1 + Δi, N−1 + Δj]``.
    sums : ndarray (B, L, 4, 2N−1, 2N−1)
        Per block, ``Σ s_α(u + Δ, t + τ) s_β(u, t)`` for ``αβ`` in :data:`PAIRS` (rad²/m²).
    frame_pairs : ndarray (B, L)
        Per block, the number of valid frame pairs ``(t, t + τ)``.
    lenslet_pairs : ndarray (2N−1, 2N−1)
        The number of valid lenslet pairs ``(u, u + Δ)``.
    frames_used, dropouts : int
        Valid frames and dropout frames of the input.
    """

    lags: NDArray[np.int64]
    dt: float
    n_lenslets: int
    sums: NDArray[np.float64]
    frame_pairs: NDArray[np.float64]
    lenslet_pairs: NDArray[np.float64]
    frames_used: int
    dropouts: int

    @property
    def n_blocks(self) -> int:
        return int(self.sums.shape[0])

    def counts(self, blocks: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
        """Pairs ``n(Δ, τ)`` over the selected blocks, ``(L, 2N−1, 2N−1)``."""
        fp = self.frame_pairs if blocks is None else self.frame_pairs[blocks]
        return fp.sum(axis=0)[:, None, None] * self.lenslet_pairs[None]

    def tables(self, blocks: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
        """Covariance tables ``(L, 4, 2N−1, 2N−1)`` (rad²/m²) over the selected blocks (default all).

        Displacements without pairs hold 0.
        """
        s = self.sums if blocks is None else self.sums[blocks]
        n = self.counts(blocks)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = s.sum(axis=0) / n[:, None]
        return np.where(n[:, None] > 0, out, 0.0)

    def leave_out(self, b: int) -> NDArray[np.float64]:
        """Tables without block ``b`` (for the jackknife)."""
        sel = np.ones(self.n_blocks, dtype=bool)
        sel[b] = False
        return self.tables(sel)


def empirical_tables(
    slopes: NDArray[np.float64],
    telescope: Telescope,
    lags: "list[int] | NDArray[np.int64]",
    dt: float,
    blocks: int = 1,
    use: NDArray[np.bool_] | None = None,
) -> EmpiricalTables:
    """Empirical slope cross-covariance tables at frame ``lags``, summed per time block.

    Parameters
    ----------
    slopes : ndarray (T, 2M)
        Slopes (rad/m), frames ``[s_x, s_y]`` in valid-lenslet order; rows with NaN are dropouts.
    telescope : Telescope
        Gives the lenslet grid and the valid lenslets.
    lags : sequence of int
        Frame lags ``τ >= 0``; every lag must be shorter than the number of frames.
    dt : float
        Frame period (s), recorded.
    blocks : int
        Number of contiguous time blocks the sums are kept for (>= 1).
    use : ndarray of bool (M,), optional
        The valid lenslets to include (default all), e.g. only those with the
        sensor's stationary stencil.
    """
    X, Y, ok = embed_slopes(slopes, telescope, use)
    T, N = X.shape[0], telescope.n_lenslets
    lags = np.asarray(lags, dtype=np.int64)
    if lags.ndim != 1 or lags.size == 0 or np.any(lags < 0):
        raise ValueError(f"lags must be a non-empty list of frame lags >= 0, got {lags!r}")
    if int(lags.max()) >= T:
        raise ValueError(f"the longest lag ({int(lags.max())} frames) needs more than {T} frames of telemetry")
    blocks = int(blocks)
    if blocks < 1 or blocks > T:
        raise ValueError(f"blocks must be between 1 and the number of frames ({T}), got {blocks}")
    if not ok.any():
        raise ValueError("the telemetry holds no valid frame (every frame is a dropout)")
    Lf = sfft.next_fast_len(2 * N - 1, real=True)
    FX = sfft.rfft2(X, s=(Lf, Lf), axes=(-2, -1), workers=-1)
    FY = sfft.rfft2(Y, s=(Lf, Lf), axes=(-2, -1), workers=-1)
    del X, Y
    F = {"x": FX, "y": FY}
    edges = np.linspace(0, T, blocks + 1).round().astype(np.int64)
    idx = np.arange(-(N - 1), N) % Lf
    sums = np.zeros((blocks, lags.size, 4, 2 * N - 1, 2 * N - 1))
    frame_pairs = np.zeros((blocks, lags.size))
    okf = ok.astype(np.float64)
    for k, tau in enumerate(lags):
        tau = int(tau)
        n_t = T - tau
        starts = np.minimum(edges[:-1], n_t)
        ends = np.minimum(edges[1:], n_t)
        pair_ok = okf[:n_t] * okf[tau:]
        for b in range(blocks):
            frame_pairs[b, k] = pair_ok[starts[b] : ends[b]].sum()
        for p, ab in enumerate(PAIRS):
            a, bb = ab[0], ab[1]
            prod = np.conj(F[bb][:n_t]) * F[a][tau:]
            cols = [prod[starts[b] : ends[b]].sum(axis=0) for b in range(blocks)]
            corr = sfft.irfft2(np.stack(cols), s=(Lf, Lf), axes=(-2, -1), workers=-1)
            sums[:, k, p] = corr[:, idx[:, None], idx[None, :]]
    v = np.zeros((N, N))
    li = telescope.lenslet_index if use is None else telescope.lenslet_index[np.asarray(use, dtype=bool)]
    v[li[:, 0], li[:, 1]] = 1.0
    Fv = sfft.rfft2(v, s=(Lf, Lf))
    lp = sfft.irfft2(np.conj(Fv) * Fv, s=(Lf, Lf))[idx[:, None], idx[None, :]]
    return EmpiricalTables(
        lags=lags,
        dt=float(dt),
        n_lenslets=N,
        sums=sums,
        frame_pairs=frame_pairs,
        lenslet_pairs=np.round(lp),
        frames_used=int(ok.sum()),
        dropouts=int((~ok).sum()),
    )
