"""Covariance matrices from stationarity tables (docs/method.md, "Stationarity").

Turbulence is stationary, the node grids are regular and every lenslet has
the same stencil, so

* the kernel is evaluated once per time lag on the node-displacement lattice
  ``K_τ[v] = k(h v, τ)``;
* the slope–slope covariance depends only on the lenslet displacement:
  ``T_αβ(Δ, τ) = Σ_u X_αβ[u] K_τ[stride Δ + u]`` with ``X_αβ`` the
  cross-correlation of the two stencils, and ``C_WW`` is gathered from it;
* the node–slope covariance depends only on the node–lenslet offset:
  ``U_α(v, τ) = Σ_q a_α[q] K_τ[v − q]``;
* node–node products with the (masked) DM influence functions are FFT
  convolutions of ``K_τ``.

Nothing is built point by point.  Exposure averaging (see :mod:`stgpao.wfs`)
averages the tables over sub-step lag differences.

Edge lenslets (``model="lit"``, :attr:`ShackHartmann.edge_lenslets`) have
their own stencils ``a_e`` (rows ``A_E`` of the operator), so their slopes
are not stationary.  The tables above stay those of the stationary stencil
``ā`` (evaluated at every lenslet, interior or not, on the infinite node
lattice), and only the edge rows and columns are replaced:

* edge × any slope: ``Cov(a_eᵀφ(t+τ), ā_j φ(t)) = Σ_n a_e[n] U_β(n − o_j, τ)``,
  a gather from the node–slope table over the few nodes the edge stencils
  touch;
* edge × edge: ``A_E K_τ[Z, Z] A_Eᵀ`` over those nodes ``Z``;
* node × edge slope: ``C_τ A_Eᵀ`` (a gather for the node-size frame, FFT
  products with the node covariance for projections).
"""

from __future__ import annotations

from functools import cached_property
from typing import Callable

import numpy as np
import scipy.fft as sfft
import scipy.sparse as sp
from numpy.typing import NDArray

from .checks import check_nonnegative
from .kernels import Kernel
from .wfs import ShackHartmann

__all__ = ["CovarianceTables"]


def _key(t: float) -> float:
    return round(float(t), 12)


class CovarianceTables:
    """Cached kernel and covariance tables for one sensor model and one kernel.

    Parameters
    ----------
    wfs : ShackHartmann
        Sensor model (telescope, discretization, exposure averaging).
    kernel : Kernel
        Spatiotemporal prior.
    """

    def __init__(self, wfs: ShackHartmann, kernel: Kernel) -> None:
        if not isinstance(kernel, Kernel):
            raise ValueError(f"kernel must be a stgpao Kernel, got {type(kernel).__name__}")
        self.wfs = wfs
        self.kernel = kernel
        g = wfs.grid
        self.grid = g
        self.footprint = int(wfs.stencil_x.shape[0])  # stencil side F' (F, or S + 2 for the lit pixel stencil)
        self.shift = int(wfs.stencil_shift)  # stencil node p sits at lenslet origin − shift + p
        self.half = g.n_side + max(g.footprint, self.footprint)  # lattice half extent (nodes)
        self._k: dict[float, NDArray[np.float64]] = {}
        self._ss: dict[float, dict[str, NDArray[np.float64]]] = {}
        self._st: dict[float, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        self._ee: dict[float, NDArray[np.float64]] = {}
        self._es: dict[float, NDArray[np.float64]] = {}
        self._stencil_xcorr = self._stencil_cross_correlations()
        self.edge = wfs.edge_slopes  # slope indices within a frame with their own stencil

    # ------------------------------------------------------------------ lattices
    def kernel_table(self, tau: float) -> NDArray[np.float64]:
        """``K_τ − k(0, 0)`` on the node lattice, ``(2E+1, 2E+1)`` indexed ``[E + dy, E + dx]``.

        The kernel less its point variance (:meth:`stgpao.kernels.Kernel.relative`):
        every quantity built from these tables is piston-free (slopes, the
        piston-projected phase, DM space), hence unchanged by a constant, and
        leaving ``c(0) ∝ (L0/r0)^(5/3)`` out avoids the cancellation that made
        the DM-space prior indefinite for ``L0 ≳ 1e5 m``; ``L0 = inf``
        (Kolmogorov) is then finite too.  Evaluated by the kernel itself
        (:meth:`stgpao.kernels.Kernel.lattice_table`), which uses its fast
        method where it has one.
        """
        if self.kernel.static:
            tau = 0.0
        k = _key(tau)
        if k not in self._k:
            if k < 0 and _key(-tau) in self._k:
                self._k[k] = self._k[_key(-tau)][::-1, ::-1]
            else:
                self._k[k] = self.kernel.lattice_table(self.grid.h, self.half, float(tau), relative=True)
        return self._k[k]

    def _stencil_cross_correlations(self) -> dict[str, NDArray[np.float64]]:
        F = self.footprint
        st = {"x": self.wfs.stencil_x, "y": self.wfs.stencil_y}
        out = {}
        for a in "xy":
            for b in "xy":
                X = np.zeros((2 * F - 1, 2 * F - 1))
                pa = np.argwhere(st[a] != 0)
                pb = np.argwhere(st[b] != 0)
                for p in pa:
                    for q in pb:
                        u = p - q + (F - 1)
                        X[u[0], u[1]] += st[a][p[0], p[1]] * st[b][q[0], q[1]]
                out[a + b] = X
        return out

    def _exposure_pairs(self) -> list[tuple[float, float]]:
        e = self.wfs.exposure_offsets
        w = 1.0 / len(e)
        pairs: dict[float, float] = {}
        for a in e:
            for b in e:
                pairs[_key(a - b)] = pairs.get(_key(a - b), 0.0) + w * w
        return list(pairs.items())

    # ------------------------------------------------------------- slope tables
    def _raw_slope_slope(self, tau: float) -> dict[str, NDArray[np.float64]]:
        K = self.kernel_table(tau)
        N, s, E, F = self.wfs.telescope.n_lenslets, self.grid.stride, self.half, self.footprint
        out = {}
        for ab, X in self._stencil_xcorr.items():
            T = np.zeros((2 * N - 1, 2 * N - 1))
            for uy, ux in np.argwhere(X != 0):
                oy, ox = E + uy - (F - 1) - s * (N - 1), E + ux - (F - 1) - s * (N - 1)
                T += X[uy, ux] * K[oy : oy + s * (2 * N - 2) + 1 : s, ox : ox + s * (2 * N - 2) + 1 : s]
            out[ab] = T
        return out

    def slope_slope(self, tau: float) -> dict[str, NDArray[np.float64]]:
        """Slope–slope tables ``T_αβ`` for frames ``t1 − t2 = tau`` (s), keys ``"xx", "xy", "yx", "yy"``.

        Arrays ``(2N−1, 2N−1)`` indexed ``[N−1 + Δi, N−1 + Δj]``, in rad²/m².
        """
        k = _key(tau)
        if k not in self._ss:
            acc: dict[str, NDArray[np.float64]] = {}
            for de, w in self._exposure_pairs():
                raw = self._raw_slope_slope(tau + de)
                for ab, T in raw.items():
                    acc[ab] = acc.get(ab, 0.0) + w * T
            self._ss[k] = acc
        return self._ss[k]

    def slope_target(self, tau: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Node–slope tables ``(U_x, U_y)`` for ``t_node − t_frame = tau`` (s).

        Indexed ``[off + vy, off + vx]`` with ``v = node − lenslet origin`` and
        ``off = stride (N−1)``, in rad²/m.
        """
        k = _key(tau)
        if k not in self._st:
            N, s, E = self.wfs.telescope.n_lenslets, self.grid.stride, self.half
            n_side, off = self.grid.n_side, s * (N - 1)
            width = n_side + off
            e = self.wfs.exposure_offsets
            res = []
            for stencil in (self.wfs.stencil_x, self.wfs.stencil_y):
                U = np.zeros((width, width))
                for de in e:
                    K = self.kernel_table(tau - de)
                    for qy, qx in np.argwhere(stencil != 0):
                        oy, ox = E - off - qy + self.shift, E - off - qx + self.shift
                        U += stencil[qy, qx] * K[oy : oy + width, ox : ox + width]
                res.append(U / len(e))
            self._st[k] = (res[0], res[1])
        return self._st[k]

    # ----------------------------------------------------------- gather indices
    @cached_property
    def _lenslet_pair_index(self) -> NDArray[np.intp]:
        li = self.wfs.telescope.lenslet_index
        N = self.wfs.telescope.n_lenslets
        d = li[:, None, :] - li[None, :, :] + (N - 1)
        return (d[..., 0] * (2 * N - 1) + d[..., 1]).astype(np.intp)

    @cached_property
    def _node_lenslet_index(self) -> NDArray[np.int32]:
        g = self.grid
        off = g.stride * (self.wfs.telescope.n_lenslets - 1)
        width = g.n_side + off
        o = g.lenslet_origins()
        vy = g.node_index[:, 0:1] - o[None, :, 0] + off
        vx = g.node_index[:, 1:2] - o[None, :, 1] + off
        return (vy * width + vx).astype(np.int32)

    # ------------------------------------------------------------- assemblies
    def _noise_per_slope(self, noise_variance: "float | NDArray[np.float64]") -> NDArray[np.float64]:
        nv = np.asarray(noise_variance, dtype=float)
        if nv.ndim == 0:
            return check_nonnegative("noise_variance", float(nv)) * self.wfs.noise_weights
        return self.wfs.slope_noise_variance(nv)

    def _fill_frame_block(self, out: NDArray[np.floating], ta: float, tb: float) -> None:
        """Write ``Cov(w(ta), w(tb))`` (``2M × 2M``, no noise) into ``out`` (cast to its dtype)."""
        M = self.wfs.n_lenslets
        idx = self._lenslet_pair_index
        E = self.edge
        T = self.slope_slope(ta - tb)
        for i, al in enumerate("xy"):
            for j, be in enumerate("xy"):
                out[i * M : (i + 1) * M, j * M : (j + 1) * M] = T[al + be].ravel()[idx]
        if E.size:
            out[E, :] = self.edge_slope_covariance(ta - tb)
            out[:, E] = self.edge_slope_covariance(tb - ta).T
            out[np.ix_(E, E)] = self.edge_edge_covariance(ta - tb)

    def data_covariance(
        self,
        times: NDArray[np.float64],
        noise_variance: "float | NDArray[np.float64]",
        lower_only: bool = True,
        dtype: "type | np.dtype" = np.float64,
    ) -> NDArray[np.floating]:
        """``C_WW + C_n`` for frames at ``times`` (s), shape ``(2pM, 2pM)``.

        ``noise_variance`` is the mean slope-noise variance ``σ²`` (float,
        rad²/m², spread over the slopes by the sensor's ``noise`` model:
        :attr:`ShackHartmann.noise_weights`), or one variance per slope of a
        frame (``2M``), the same in every frame.  With ``lower_only`` only the
        diagonal and lower blocks are filled (all a Cholesky factorisation
        reads); the blocks above stay zero.  ``dtype`` (float64 or float32)
        is the array's: the float32 matrix is written block by block from the
        float64 tables, with no float64 copy of its size.
        """
        times = np.asarray(times, dtype=float)
        dtype = np.dtype(dtype)
        if dtype not in (np.float64, np.float32):
            raise ValueError(f"dtype must be float64 or float32, got {dtype}")
        M = self.wfs.n_lenslets
        n = 2 * M * len(times)
        nv = self._noise_per_slope(noise_variance)
        C = np.zeros((n, n), dtype=dtype)
        for a, ta in enumerate(times):
            for b, tb in enumerate(times):
                if lower_only and b > a:
                    continue
                self._fill_frame_block(C[2 * M * a : 2 * M * (a + 1), 2 * M * b : 2 * M * (b + 1)], ta, tb)
        C[np.diag_indices(n)] += np.tile(nv, len(times)).astype(dtype)
        return C

    def data_covariance_operator(
        self, times: NDArray[np.float64], noise_variance: "float | NDArray[np.float64]", chunk: int = 64
    ) -> "Callable[[NDArray[np.float64]], NDArray[np.float64]]":
        """``X ↦ (C_WW + C_n) X`` in float64, without storing the matrix.

        The operator is the symmetric matrix whose lower triangle
        :meth:`data_covariance` fills (its upper blocks are the transposes of
        the lower ones).  Without edge lenslets every block
        ``T_αβ(d_i − d_j)`` is a convolution over the lenslet lattice: the
        columns are placed on the ``N × N`` lenslet grid and multiplied by the
        tables' spectra (FFTs of size ``≥ 2N − 1``; one ``2p × 2p`` complex
        product per frequency), ``O(p² N² log N)`` per column instead of the
        ``(2pM)²`` of a dense product.  With edge lenslets (``model="lit"``)
        the frame blocks are rebuilt in float64 one at a time (``2M × 2M``)
        and applied densely.  ``X`` is ``(2pM, k)``; ``chunk`` columns are
        transformed at once.
        """
        times = np.asarray(times, dtype=float)
        p, M = len(times), self.wfs.n_lenslets
        n = 2 * M * p
        noise = np.tile(self._noise_per_slope(noise_variance), p)
        if self.edge.size:
            return self._dense_data_operator(times, noise)
        N = self.wfs.telescope.n_lenslets
        L = sfft.next_fast_len(2 * N - 1, real=True)
        nb = 2 * p  # row/column blocks (frame, direction)
        S = np.empty((L, L // 2 + 1, nb, nb), dtype=complex)
        for a, ta in enumerate(times):
            for b, tb in enumerate(times):
                if b > a:
                    continue
                T = self.slope_slope(ta - tb)
                for i, al in enumerate("xy"):
                    for j, be in enumerate("xy"):
                        r, c = 2 * a + i, 2 * b + j
                        if r < c:  # within a frame block, above its diagonal: (x, y) is filled below from (y, x)
                            continue
                        K = np.zeros((L, L))
                        K[: 2 * N - 1, : 2 * N - 1] = T[al + be]
                        K = np.roll(K, (-(N - 1), -(N - 1)), axis=(0, 1))  # K[Δ mod L] = T[N − 1 + Δ]
                        F = sfft.rfft2(K)
                        S[:, :, r, c] = F
                        if r != c:  # C[c-block, r-block](Δ) = T(−Δ): conjugate spectrum of the real table
                            S[:, :, c, r] = np.conj(F)
        S = S.reshape(-1, nb, nb)
        li = self.wfs.telescope.lenslet_index
        iy, ix = li[:, 0], li[:, 1]

        def matmul(X: NDArray[np.float64]) -> NDArray[np.float64]:
            X = np.asarray(X, dtype=np.float64)
            vec = X.ndim == 1
            X2 = X[:, None] if vec else X
            if X2.shape[0] != n:
                raise ValueError(f"X must have {n} rows (2pM), got {X2.shape[0]}")
            k = X2.shape[1]
            Y = np.empty((n, k))
            for c0 in range(0, k, chunk):
                c1 = min(c0 + chunk, k)
                img = np.zeros((L, L, nb, c1 - c0))
                img[iy, ix] = X2[:, c0:c1].reshape(nb, M, c1 - c0).transpose(1, 0, 2)
                F = sfft.rfft2(img, axes=(0, 1), workers=-1).reshape(-1, nb, c1 - c0)
                del img
                G = np.matmul(S, F)
                del F
                conv = sfft.irfft2(G.reshape(L, L // 2 + 1, nb, c1 - c0), s=(L, L), axes=(0, 1), workers=-1)
                del G
                Y[:, c0:c1] = conv[iy, ix].transpose(1, 0, 2).reshape(n, c1 - c0)
                del conv
            Y += noise[:, None] * X2
            return Y[:, 0] if vec else Y

        return matmul

    def _dense_data_operator(
        self, times: NDArray[np.float64], noise: NDArray[np.float64]
    ) -> "Callable[[NDArray[np.float64]], NDArray[np.float64]]":
        """``X ↦ (C_WW + C_n) X`` from float64 frame blocks rebuilt one at a time (edge lenslets)."""
        M2 = 2 * self.wfs.n_lenslets
        n = M2 * len(times)

        def matmul(X: NDArray[np.float64]) -> NDArray[np.float64]:
            X = np.asarray(X, dtype=np.float64)
            vec = X.ndim == 1
            X2 = X[:, None] if vec else X
            if X2.shape[0] != n:
                raise ValueError(f"X must have {n} rows (2pM), got {X2.shape[0]}")
            Y = noise[:, None] * X2
            blk = np.empty((M2, M2))
            for a, ta in enumerate(times):
                ra = slice(a * M2, (a + 1) * M2)
                for b, tb in enumerate(times):
                    if b > a:
                        continue
                    rb = slice(b * M2, (b + 1) * M2)
                    self._fill_frame_block(blk, ta, tb)
                    if a == b:  # the symmetric completion of the lower triangle the factorization reads
                        low = np.tril(blk)
                        Y[ra] += low @ X2[ra] + np.tril(blk, -1).T @ X2[ra]
                        del low
                    else:
                        Y[ra] += blk @ X2[rb]
                        Y[rb] += blk.T @ X2[ra]
            return Y[:, 0] if vec else Y

        return matmul

    # ------------------------------------------------------------ edge lenslets
    @cached_property
    def _edge_support(self) -> tuple[NDArray[np.intp], sp.csr_matrix]:
        """Nodes ``Z`` the edge stencils touch, and ``A_E[:, Z]``."""
        A_E = self.wfs.edge_operator
        Z = np.unique(A_E.indices).astype(np.intp)
        return Z, A_E[:, Z].tocsr()

    def edge_slope_covariance(self, tau: float) -> NDArray[np.float64]:
        """``Cov(A_E φ(t + τ), ā φ(t))``: edge slopes against the stationary stencil at every lenslet, ``(n_E, 2M)``."""
        k = _key(tau)
        if k not in self._es:
            Z, AZ = self._edge_support
            idx = self._node_lenslet_index[Z]
            e = self.wfs.exposure_offsets
            acc = 0.0
            for de in e:  # the edge side's exposure average (slope_target averages the other side)
                Ux, Uy = self.slope_target(tau + de)
                acc = acc + np.concatenate([AZ @ Ux.ravel()[idx], AZ @ Uy.ravel()[idx]], axis=1)
            self._es[k] = acc / len(e)
        return self._es[k]

    @cached_property
    def _edge_pair_index(self) -> NDArray[np.intp]:
        Z, _ = self._edge_support
        ni = self.grid.node_index[Z]
        E, w = self.half, 2 * self.half + 1
        dy = ni[:, 0:1] - ni[None, :, 0] + E
        dx = ni[:, 1:2] - ni[None, :, 1] + E
        return (dy * w + dx).astype(np.intp)

    def edge_edge_covariance(self, tau: float) -> NDArray[np.float64]:
        """``Cov(A_E φ(t + τ), A_E φ(t)) = A_E K_τ[Z, Z] A_Eᵀ``, ``(n_E, n_E)`` in rad²/m²."""
        k = _key(tau)
        if k not in self._ee:
            if _key(-tau) in self._ee:
                return self._ee[_key(-tau)].T
            _, AZ = self._edge_support
            acc = 0.0
            for de, w in self._exposure_pairs():
                KZ = self.kernel_table(tau + de).ravel()[self._edge_pair_index]
                acc = acc + w * np.asarray(AZ @ (AZ @ KZ.T).T)
                del KZ
            self._ee[k] = acc
        return self._ee[k]

    def cross_covariance_frame(self, tau: float) -> NDArray[np.float64]:
        """``Cov(φ(nodes, t*), w(t_a))`` with ``tau = t* − t_a``: ``(n_nodes, 2M)`` in rad²/m."""
        Ux, Uy = self.slope_target(tau)
        idx = self._node_lenslet_index
        X = np.concatenate([Ux.ravel()[idx], Uy.ravel()[idx]], axis=1)
        if self.edge.size:
            Z, AZ = self._edge_support
            g, E, w = self.grid, self.half, 2 * self.half + 1
            a, b = g.node_index, g.node_index[Z]
            e = self.wfs.exposure_offsets
            Ks = [self.kernel_table(tau - de).ravel() for de in e]
            for c0 in range(0, g.n_nodes, 2048):
                ai = a[c0 : c0 + 2048]
                ij = (ai[:, 0:1] - b[None, :, 0] + E) * w + (ai[:, 1:2] - b[None, :, 1] + E)
                X[c0 : c0 + 2048, self.edge] = sum((AZ @ K[ij].T).T for K in Ks) / len(e)
        return X

    def edge_node_products(self, taus: "list[float] | NDArray[np.float64]", reduce=None) -> list[NDArray[np.float64]]:
        """``reduce(C_τ A_Eᵀ)`` for each ``τ``: node covariances with the edge slopes (FFT products, shared column FFTs).

        ``C_τ A_Eᵀ`` (n_nodes × n_E) is ``Cov(φ(nodes, t + τ), A_E φ(t))``, with
        the slopes averaged over the exposure.
        """
        e = self.wfs.exposure_offsets
        lags = [float(t) - de for t in taus for de in e]
        P = self.node_products_many(lags, self.wfs.edge_operator.T.tocsc(), reduce=reduce)
        n = len(e)
        return [sum(P[i * n : (i + 1) * n]) / n for i in range(len(taus))]

    def cross_covariance_products(
        self,
        taus: "list[float] | NDArray[np.float64]",
        columns: NDArray[np.float64] | sp.spmatrix,
        chunk: int = 128,
        edge_columns: bool = True,
    ) -> list[NDArray[np.float64]]:
        """``columnsᵀ @ cross_covariance_frame(τ)`` for several ``τ``, shape ``(k, 2M)`` each.

        With ``edge_columns=False`` the edge slopes' columns are left as the
        stationary stencil's (a caller that fills them itself, e.g. by
        :meth:`edge_node_products`).  The node-size ``C_*W`` is never formed.  Writing a node as
        ``stride · z + r`` (coarse cell ``z``, phase ``r``) and a lenslet
        origin as ``stride · j``, ``Σ_i V[i, c] U_α(y_i − o_j)`` is a sum over
        the ``stride²`` phases of coarse-lattice cross-correlations, done by
        FFTs of size about ``2N``; the column transforms are shared by all
        lags and both slope directions.
        """
        g = self.grid
        s, N = g.stride, self.wfs.telescope.n_lenslets
        off = s * (N - 1)
        nz = -(-g.n_side // s)
        L = sfft.next_fast_len(nz + N - 1, real=True)
        shape = (L, L)
        # node → (phase, coarse cell)
        ny, nx = g.node_index[:, 0], g.node_index[:, 1]
        phase = (ny % s) * s + (nx % s)
        zy, zx = ny // s, nx // s
        # coarse tables W_r(m) = U(s m + r), m + (N−1) ∈ [0, nz + N − 1), zero outside U
        m = np.arange(nz + N - 1) - (N - 1)
        spectra = []
        for tau in taus:
            for U in self.slope_target(float(tau)):
                width = U.shape[0]
                W = np.zeros((s * s, L, L))
                for ry in range(s):
                    vy = off + s * m + ry
                    oky = (vy >= 0) & (vy < width)
                    for rx in range(s):
                        vx = off + s * m + rx
                        okx = (vx >= 0) & (vx < width)
                        W[ry * s + rx][np.ix_(np.nonzero(oky)[0], np.nonzero(okx)[0])] = U[np.ix_(vy[oky], vx[okx])]
                spectra.append(sfft.rfft2(W, axes=(-2, -1), workers=-1))
        k2 = len(spectra)
        # conj(F W) as (f, s², k2): the product below is conj(Σ_r conj(F V) F W), the correlation's spectrum
        FWc = np.ascontiguousarray(np.conj(np.stack(spectra, axis=0).reshape(k2, s * s, -1).transpose(2, 1, 0)))
        del spectra
        li = self.wfs.telescope.lenslet_index
        sel = (N - 1 - li[:, 0]) * L + (N - 1 - li[:, 1])
        M = li.shape[0]
        ncol = columns.shape[1]
        is_sparse = sp.issparse(columns)
        cols = columns.tocsc() if is_sparse else np.asarray(columns)
        out = np.empty((k2, ncol, M))
        nf = L * (L // 2 + 1)
        for c0 in range(0, ncol, chunk):
            c1 = min(c0 + chunk, ncol)
            c = c1 - c0
            block = cols[:, c0:c1].toarray() if is_sparse else cols[:, c0:c1]
            # images laid out (y, x, column, phase): the FFT runs over the leading axes, so the
            # per-frequency products below read and write contiguous (column, phase) blocks
            img = np.zeros((L, L, c, s * s))
            img[zy, zx, :, phase] = block
            FV = sfft.rfft2(img, axes=(0, 1), workers=-1).reshape(nf, c, s * s)
            del img
            G = np.matmul(FV, FWc)  # (f, c, k2)
            del FV
            np.conj(G, out=G)
            corr = sfft.irfft2(G.reshape(L, L // 2 + 1, c, k2), s=shape, axes=(0, 1), workers=-1)
            del G
            out[:, c0:c1, :] = corr.reshape(L * L, c, k2)[sel].transpose(2, 1, 0)
            del corr
        res = [np.concatenate([out[2 * i], out[2 * i + 1]], axis=1) for i in range(len(taus))]
        if edge_columns and self.edge.size:
            Vt = cols.T.tocsr() if is_sparse else cols.T
            for r, P in zip(res, self.edge_node_products(list(taus), reduce=lambda Y: Vt @ Y)):
                r[:, self.edge] = P
        return res

    def slope_variance(self) -> float:
        """Mean slope variance ``mean(diag(A C Aᵀ))`` over the valid slopes at zero lag, rad²/m² (gain included)."""
        T = self.slope_slope(0.0)
        N, M = self.wfs.telescope.n_lenslets, self.wfs.n_lenslets
        diag = np.concatenate([np.full(M, T["xx"][N - 1, N - 1]), np.full(M, T["yy"][N - 1, N - 1])])
        if self.edge.size:
            diag[self.edge] = np.diag(self.edge_edge_covariance(0.0))
        return float(diag.mean())

    # --------------------------------------------------- node–node via FFT
    def _fft_shape(self) -> tuple[int, int]:
        # Node displacements span ±(n_side − 1), so a circular convolution of
        # length >= 2 n_side − 1 equals the linear one on the grid.
        m = sfft.next_fast_len(2 * self.grid.n_side - 1, real=True)
        return (m, m)

    def _kernel_spectrum(self, tau: float) -> NDArray[np.complex128]:
        """FFT of ``K_τ`` cropped to displacements ``±(n_side − 1)`` (zero-padded)."""
        K = self.kernel_table(tau)
        E, w = self.half, self.grid.n_side - 1
        return sfft.rfft2(K[E - w : E + w + 1, E - w : E + w + 1], s=self._fft_shape(), workers=-1)

    def node_products(self, tau: float, columns: NDArray[np.float64] | sp.spmatrix, chunk: int = 64) -> NDArray[np.float64]:
        """``C_τ @ columns`` with ``C_τ[i, j] = k(y_i − y_j, tau) − k(0, 0)`` over the grid nodes.

        The kernel less its point variance, as in :meth:`kernel_table`: a
        constant that every piston-free product removes.  ``columns`` is
        ``(n_nodes, k)`` (dense or sparse); returns ``(n_nodes, k)``.
        Computed as FFT convolutions of the lattice table with the column images.
        """
        return self.node_products_many([tau], columns, chunk=chunk)[0]

    def node_products_many(
        self,
        taus: "list[float] | NDArray[np.float64]",
        columns: NDArray[np.float64] | sp.spmatrix,
        reduce=None,
        chunk: int = 64,
    ) -> list[NDArray[np.float64]]:
        """``reduce(C_τ @ columns)`` for several lags, sharing the FFTs of the columns.

        Parameters
        ----------
        taus : sequence of float
            Lags (s) of the node covariances ``C_τ``.
        columns : ndarray or sparse matrix, ``(n_nodes, k)``
        reduce : callable, optional
            Linear map applied to each ``(n_nodes, c)`` column block of
            ``C_τ @ columns`` (e.g. a sparse sensor operator ``Y ↦ A Y``);
            must return ``(r, c)``.  Default: identity.
        chunk : int
            Columns transformed at once (bounds the FFT work memory).

        Returns
        -------
        list of ndarray
            One ``(r, k)`` array per lag.
        """
        g = self.grid
        w = g.n_side - 1
        shape = self._fft_shape()
        spectra = [self._kernel_spectrum(float(t)) for t in taus]
        ncol = columns.shape[1]
        iy, ix = g.node_index[:, 0], g.node_index[:, 1]
        is_sparse = sp.issparse(columns)
        cols = columns.tocsc() if is_sparse else np.asarray(columns)
        outs: list[NDArray[np.float64] | None] = [None] * len(spectra)
        n_side, m = g.n_side, shape[0]
        img = np.zeros((min(chunk, max(ncol, 1)), n_side, n_side))
        for c0 in range(0, ncol, chunk):
            c1 = min(c0 + chunk, ncol)
            block = cols[:, c0:c1].toarray() if is_sparse else cols[:, c0:c1]
            im = img[: c1 - c0]
            im[:, iy, ix] = block.T
            # 2-D FFT of the zero-padded image, skipping the all-zero rows in the first pass
            F = sfft.fft(sfft.rfft(im, n=m, axis=-1, workers=-1), n=m, axis=-2, workers=-1)
            for k, FK in enumerate(spectra):
                # inverse, keeping only the rows and columns that hold grid nodes
                rows = sfft.ifft(F * FK, axis=-2, workers=-1)[:, w : w + n_side]
                conv = sfft.irfft(rows, n=m, axis=-1, workers=-1)
                del rows
                Y = conv[:, iy, w + ix].T
                if reduce is not None:
                    Y = reduce(Y)
                if outs[k] is None:
                    outs[k] = np.empty((Y.shape[0], ncol))
                outs[k][:, c0:c1] = Y  # type: ignore[index]
                del conv
        if ncol == 0:
            return [np.empty((g.n_nodes if reduce is None else 0, 0)) for _ in spectra]
        return outs  # type: ignore[return-value]

    def node_diagonal_stats(self, tau: float) -> tuple[float, NDArray[np.float64], NDArray[np.float64], float]:
        """Statistics for the piston-free diagonal of ``C_τ``.

        Returns ``(k(0, τ), row means, column means, grand mean)`` of the node
        covariance ``C_τ`` over the grid nodes; the diagonal of ``Π C_τ Π`` is
        ``k(0,τ) − rows − cols + grand``.
        """
        n = self.grid.n_nodes
        ones = np.ones((n, 1))
        rows = self.node_products(tau, ones)[:, 0] / n
        cols = self.node_products(-tau, ones)[:, 0] / n
        K = self.kernel_table(tau)
        return float(K[self.half, self.half]), rows, cols, float(rows.mean())
