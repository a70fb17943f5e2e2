"""The phase of simulated telemetry: translating von Kármán screens at a system's nodes.

Each layer is one exact periodic screen (:class:`~stgpao.telemetry.screens.PeriodicScreen`)
translated with the layer's wind (:func:`~stgpao.telemetry.screens.layer_translation`),
optionally with the power beyond the screens' band as a remainder (:data:`REMAINDERS`).
Used by both telemetry engines: the linear sensor of :mod:`stgpao.telemetry.simulate`
and the physical one of :mod:`stgpao.telemetry.physical`.

Units: phase in rad at the atmosphere's wavelength, positions in m, times in s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..checks import check_choice, check_positive
from ..system import AOSystem
from .screens import (
    N_FEATURES,
    FrozenRemainder,
    NodeRemainder,
    PeriodicScreen,
    layer_translation,
    screen_memory_bytes,
    screen_size,
)

__all__ = ["simulate_phase", "truth_section", "screen_band", "node_remainder", "memory_limit", "REMAINDERS"]

#: What the phase carries of the power beyond the screens' band (:func:`simulate_phase`).
REMAINDERS = ("frozen", "white", "none")
_POINTS_PER_CALL = 10_000_000  # non-uniform FFT targets per call (memory ~ 60 B per point)


def truth_section(system: AOSystem) -> dict[str, Any]:
    """The ``[atmosphere]`` config section (explicit layers, preset ``"none"``) of a system's atmosphere."""
    atm = system.atmosphere.to_dict()
    return {"preset": "none", **atm}


def memory_limit(max_memory_gb: float | None) -> tuple[int, str]:
    """(bytes, words for a message) of a simulation's memory limit: ``max_memory_gb`` GiB, at most what is available.

    ``None``: the memory available (:func:`stgpao.resources.available_memory`, cgroup limits included).
    """
    from ..resources import available_memory

    avail = available_memory()
    if max_memory_gb is None:
        return avail, "the memory available"
    given = check_positive("max_memory_gb", max_memory_gb) * 2**30
    if given <= avail:
        return int(given), f"max_memory_gb = {max_memory_gb:g}"
    return avail, f"max_memory_gb = {max_memory_gb:g}, but only {avail / 2**30:.3g} GiB is available"


def simulate_phase(
    system: AOSystem,
    times: NDArray[np.float64],
    rngs: list[np.random.Generator],
    oversample: float = 2.0,
    margin: float = 2.0,
    eps: float = 1e-8,
    max_memory_gb: float | None = None,
    progress: bool = True,
    points: NDArray[np.float64] | None = None,
    spacing: float | None = None,
    remainder: str = "none",
    remainder_rngs: list[np.random.Generator] | None = None,
    n_features: int = N_FEATURES,
) -> NDArray[np.float64]:
    """Phase (rad) at the system's nodes at ``times`` (s), shape ``(len(times), n_nodes)``.

    One independent :class:`~stgpao.telemetry.screens.PeriodicScreen` per
    layer (``rngs[l]`` draws it), translated by
    :func:`~stgpao.telemetry.screens.layer_translation` and evaluated exactly.
    Screen pixel ``spacing / oversample`` (``spacing`` defaults to the node
    spacing ``h``); torus margin ``margin · L0``.  ``points`` (m, ``(n, 2)``)
    replaces the nodes (e.g. a physical simulation's pupil pixels).  Refuses
    (``ValueError``) when a layer would need more than ``max_memory_gb`` (GiB)
    or the memory available (:func:`stgpao.resources.available_memory`,
    cgroup limits included); ``None``: the memory available.

    ``remainder``, the power beyond the screens' band (one of :data:`REMAINDERS`):

    * ``"none"`` (default here): screens only;
    * ``"frozen"``: each layer also gets a
      :class:`~stgpao.telemetry.screens.FrozenRemainder` of ``n_features``
      features (``remainder_rngs[l]`` draws it), translated with the layer's
      screen and evaluated at the same points and times: frozen flow with the
      continuous von Kármán covariance at every separation and lag;
    * ``"white"`` (nodes only): each time gets an independent
      :class:`~stgpao.telemetry.screens.NodeRemainder` draw
      (``remainder_rngs[0]``): exact within a time, white between times.
    """
    from tqdm.auto import tqdm

    check_positive("oversample", oversample)
    check_positive("margin", margin)
    check_choice("remainder", remainder, REMAINDERS)
    grid = system.wfs().grid
    xy = grid.xy if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 2)
    atm = system.atmosphere
    pixel = (grid.h if spacing is None else check_positive("spacing", spacing)) / oversample
    times = np.asarray(times, dtype=np.float64)
    if len(rngs) < len(atm.layers):
        raise ValueError(f"rngs must hold one generator per layer ({len(atm.layers)}), got {len(rngs)}")
    n_rem = {"none": 0, "frozen": len(atm.layers), "white": 1}[remainder]
    if len(remainder_rngs or []) < n_rem:
        raise ValueError(
            f"remainder={remainder!r} needs remainder_rngs with {n_rem} generator(s), got {len(remainder_rngs or [])}"
        )
    if remainder == "white" and points is not None:
        raise ValueError("the white remainder is drawn on the node lattice: remainder='white' needs points=None")
    chunk = max(1, _POINTS_PER_CALL // xy.shape[0])
    # the frozen remainder's working memory (its features themselves are a few kB)
    rem_bytes = FrozenRemainder.blocks(xy.shape[0], times.size, n_features)[2] if remainder == "frozen" else 0
    limit, limit_words = memory_limit(max_memory_gb)
    plan = []
    for l, (layer, L0, w) in enumerate(zip(atm.layers, atm.outer_scales, atm.weights)):
        s = layer_translation(layer, times)
        # the box swept by the points, at least the pupil square (one torus for nodes and pupil pixels)
        half = system.telescope.diameter / 2
        lo, hi = np.minimum(xy.min(0), -half), np.maximum(xy.max(0), half)
        size = screen_size(lo + s.min(0), hi + s.max(0), L0, margin)
        # the screen, the phase array and one call's points (coordinates, angles, complex values)
        need = screen_memory_bytes(size, pixel) + 8 * times.size * xy.shape[0] + 64 * chunk * xy.shape[0] + rem_bytes
        if need > limit:
            raise ValueError(
                f"layer {l}'s screen needs about {need / 2**30:.1f} GiB ({size[0]:.0f} m x {size[1]:.0f} m at "
                f"{pixel * 1e3:.1f} mm pixels: pupil travel {float(np.ptp(s, axis=0).max()):.0f} m plus {margin:g} L0 margins), "
                f"more than the limit of {limit / 2**30:.3g} GiB ({limit_words}); use fewer frames, a smaller "
                "oversample, or a larger max_memory_gb (simulate --max-memory-gb) where the memory is there"
            )
        plan.append((s, size, L0, w))
    phase = np.zeros((times.size, xy.shape[0]))
    n_calls = sum(math.ceil(times.size / chunk) for _ in plan)
    with tqdm(total=n_calls, desc="screens", unit="call", disable=not progress, leave=False) as bar:
        for l, ((s, size, L0, w), rng) in enumerate(zip(plan, rngs)):
            screen = PeriodicScreen(atm.r0, float(L0), float(w), (float(size[0]), float(size[1])), pixel, rng, eps)
            for a in range(0, times.size, chunk):
                b = min(a + chunk, times.size)
                phase[a:b] += screen(xy[None, :, :] + s[a:b, None, :])
                bar.update(1)
            del screen
            if remainder == "frozen":
                rest = FrozenRemainder(atm.r0, float(L0), float(w), screen_band(pixel), remainder_rngs[l], n_features)
                rest.add(xy, s, phase)
    if remainder == "white":
        node_remainder(system, oversample, remainder_rngs[0]).draw(grid.node_index, phase)
    return phase


def screen_band(pixel: float) -> float:
    """The screens' band edge ``1/(2p)`` (cycles/m) at screen pixel ``p`` (m)."""
    return 0.5 / pixel


def node_remainder(system: AOSystem, oversample: float, rng: np.random.Generator) -> NodeRemainder:
    """The :class:`~stgpao.telemetry.screens.NodeRemainder` of screens at pixel ``h / oversample`` on the system's nodes."""
    grid, atm = system.wfs().grid, system.atmosphere
    return NodeRemainder(atm.r0, atm.outer_scales, atm.weights, grid.h, 0.5 * oversample / grid.h, grid.n_side, rng)
