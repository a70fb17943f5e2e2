"""Exact translating screens and simulated telemetry (open and closed loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stgpao.atmosphere import Layer, structure_function, von_karman_covariance
from stgpao.config import validate_config
from stgpao.telemetry import pseudo_open_loop_slopes, simulate_telemetry, system_from_telemetry
from stgpao.telemetry.screens import FrozenRemainder, NodeRemainder, PeriodicScreen, layer_translation, remainder_variance
from stgpao.telemetry.simulate import node_remainder, screen_band, simulate_phase
from stgpao.wfs import slope_stencils
from stgpao.geometry import PhaseGrid, Telescope

H = 0.05  # node spacing of the paper's S = 4 grid (0.2 m lenslets), m
R0 = 0.15


def test_translation_is_the_integral_of_the_velocity():
    lay = Layer(cn2=1.0, speed=12.0, direction=30.0)
    t = np.linspace(0, 0.5, 11)
    np.testing.assert_allclose(layer_translation(lay, t), t[:, None] * lay.velocity[None, :], atol=1e-14)
    turning = Layer(cn2=1.0, speed=12.0, direction=30.0, direction_rate=90.0)  # a quarter turn per second
    tt = np.linspace(0, 2.0, 2001)
    s = layer_translation(turning, tt)
    v = np.gradient(s, tt, axis=0)[1:-1]
    th = np.radians(30.0 + 90.0 * tt[1:-1])
    np.testing.assert_allclose(v, 12.0 * np.stack([np.cos(th), np.sin(th)], 1), atol=1e-4)
    np.testing.assert_allclose(s[0], 0.0, atol=1e-15)


def test_screens_plus_remainder_have_the_von_karman_covariance():
    """Band-limited screen + node-lattice remainder: their exact covariances against the continuous model.

    Structure function at 1..10 node separations in three directions and the
    S = 4 slope covariances at several lenslet displacements, at the paper's
    L0 = 20 m, r0 = 15 cm, h = 5 cm: within 2e-4 (D) and 1e-5 of the slope
    variance (what the slope-noise estimate at S/N 100, σ² = 1e-4 of it, needs).
    The screen alone misses the power beyond its band.
    """
    L0 = 20.0  # the paper's outer scale, a 3.2 m pupil plus the default 2 L0 margin
    scr = PeriodicScreen(R0, L0, 1.0, (3.2 + 2 * L0, 3.2 + 2 * L0), H / 2, np.random.default_rng(1))
    grid = PhaseGrid(Telescope(), 4)
    rest = NodeRemainder(R0, [L0], [1.0], H, scr.band, grid.n_side, np.random.default_rng(2))
    m = np.arange(0, 11)
    dirs = [(0, 1), (1, 1), (2, 1)]  # (my, mx) lattice directions
    radial = np.stack([np.stack([m * dx * H, m * dy * H], -1) for dy, dx in dirs])  # (3, 11, 2)
    ax, _ = slope_stencils(grid)
    iy, ix = np.nonzero(ax != 0)
    w = ax[iy, ix]
    lenslet_shifts = [(0, 0), (1, 0), (0, 2), (3, 1)]
    my = np.stack([(iy[:, None] - iy[None, :]) + 4 * ly for lx, ly in lenslet_shifts])
    mx = np.stack([(ix[:, None] - ix[None, :]) + 4 * lx for lx, ly in lenslet_shifts])
    pairs = np.stack([mx * H, my * H], -1)
    c = scr.covariance(np.concatenate([radial.reshape(-1, 2), pairs.reshape(-1, 2)]))  # one evaluation
    c_radial, c_pairs = c[: radial.size // 2].reshape(3, 11), c[radial.size // 2 :].reshape(pairs.shape[:-1])
    slope_var = w @ von_karman_covariance(np.hypot(pairs[0, ..., 0], pairs[0, ..., 1]), R0, L0) @ w
    for (dy, dx), cb in zip(dirs, c_radial):
        ct = cb + rest.covariance(m * dy, m * dx)
        r = m[1:] * H * math.hypot(dx, dy)
        assert ct[0] == pytest.approx(von_karman_covariance(0.0, R0, L0), rel=1e-4)
        np.testing.assert_allclose(2 * (ct[0] - ct[1:]), structure_function(r, R0, L0), rtol=2e-4)
    for k, (cb, pr) in enumerate(zip(c_pairs, pairs)):
        model = w @ von_karman_covariance(np.hypot(pr[..., 0], pr[..., 1]), R0, L0) @ w
        total = w @ (cb + rest.covariance(my[k], mx[k])) @ w
        assert abs(total - model) < 1e-5 * slope_var, (lenslet_shifts[k], total, model)
    assert w @ c_pairs[0] @ w < (1 - 1e-3) * slope_var  # the screen alone is short of it


def test_simulated_phase_statistics_match_the_frozen_flow_kernel_not_the_opposite_shift():
    """Empirical space-time structure function of simulated node phase vs FF-GP.

    ``D(δ, τ) = E[(φ(x + δ, t + τ) − φ(x, t))²] = 2 (k(0, 0) − k(δ, τ))`` with
    ``k(δ, τ) = c(|δ + τ v|)``, at separations 1..10 nodes and lags 0..3
    frames (0.4 node per frame, at 30°), over 80 seeded runs of a 0.8 m
    pupil with L0 = 1 m (statistical precision ~10 %), screens and the white
    node remainder (independent per frame).  The opposite convention,
    ``k(δ, −τ)``, is refused.
    """
    from stgpao.config import build_system

    dt, L0 = 2e-3, 1.0
    system = build_system(_small_system_cfg(dt=dt, L0=L0, layers=[{"cn2": 1.0, "speed": 10.0, "direction": 30.0}]))
    grid = system.wfs().grid
    kern = system.true_kernel
    offsets = [(0, 1), (1, 0), (-1, -1), (2, 3), (0, -4), (5, 5), (-3, 7), (10, 0), (0, 10)]  # (dy, dx) nodes
    lags = np.arange(4)
    n = grid.n_side
    est = np.zeros((len(offsets), len(lags)))
    runs = 80
    for seed in range(runs):
        rngs = [np.random.default_rng(seed), np.random.default_rng(10_000 + seed)]
        img = grid.to_image(
            simulate_phase(system, lags * dt, rngs[:1], remainder="white", remainder_rngs=rngs[1:], progress=False)
        )
        for i, (dy, dx) in enumerate(offsets):
            ys, xs = slice(max(0, -dy), n - max(0, dy)), slice(max(0, -dx), n - max(0, dx))
            ys2, xs2 = slice(max(0, dy), n + min(0, dy)), slice(max(0, dx), n + min(0, dx))
            for k in lags:
                est[i, k] += np.nanmean((img[k][ys2, xs2] - img[0][ys, xs]) ** 2) / runs
    c0 = kern(0.0, 0.0, 0.0)
    rest_var = node_remainder(system, 2.0, np.random.default_rng(0)).variance
    for i, (dy, dx) in enumerate(offsets):
        for k in lags:
            model = 2 * (c0 - kern(dx * grid.h, dy * grid.h, k * dt))
            opposite = 2 * (c0 - kern(dx * grid.h, dy * grid.h, -k * dt))
            # 80 small pupils give ~10 % statistical precision (the construction's accuracy is
            # checked exactly in test_screens_plus_remainder_have_the_von_karman_covariance).
            # Below one node at lag >= 1 the white remainder's missing frozen-flow correlation shows.
            r = math.hypot(dx * grid.h + k * dt * kern.velocities[0][0], dy * grid.h + k * dt * kern.velocities[0][1])
            if k > 0 and r < grid.h:
                assert 0.75 * model < est[i, k] < 1.25 * model + 2 * rest_var
                continue
            assert est[i, k] == pytest.approx(model, rel=0.25), (offsets[i], k, est[i, k], model)
            if abs(opposite - model) > 0.5 * model:
                assert abs(est[i, k] - model) < 0.5 * abs(opposite - model)
    # the lagged frame is the reference moved toward −v: at δ ≈ −τ v the increment nearly vanishes
    assert est[offsets.index((-1, -1)), 3] < 0.25 * est[offsets.index((-1, -1)), 0]


def _small_system_cfg(**atm):
    user = {
        "telescope": {"n_lenslets": 4, "diameter": 0.8, "obstruction": 0.0},
        "wfs": {"S": 4, "snr": 50.0},
        "atmosphere": {"preset": "none", "L0": 2.0, "layers": [{"cn2": 1.0, "speed": 10.0, "direction": 0.0}], **atm},
    }
    return validate_config(user)


def test_exact_transport_and_no_smoothing_at_sub_pixel_shifts():
    """A whole-node shift per frame reproduces the previous frame moved toward −v, to rounding;
    fractional shifts keep the small-scale power (interpolation would lose ~25 % at half a node)."""
    from stgpao.config import build_system

    dt = 2e-3
    cfg = _small_system_cfg(dt=dt, layers=[{"cn2": 1.0, "speed": H / dt, "direction": 0.0}])
    system = build_system(cfg)
    grid = system.wfs().grid
    rng = [np.random.default_rng(3)]
    img = grid.to_image(simulate_phase(system, np.arange(3) * dt, rng, progress=False))
    # φ(x, t + dt) = φ(x + h e_x, t): frame 1 at column j is frame 0 at column j + 1
    a, b = img[1][:, :-1], img[0][:, 1:]
    ok = np.isfinite(a) & np.isfinite(b)
    np.testing.assert_allclose(a[ok], b[ok], atol=1e-7 * np.nanstd(img))
    # the same screen seen at fractional node shifts: mean-square node increments unchanged
    times = np.array([0.0, 0.25, 0.5, 0.75]) * dt
    cfg2 = _small_system_cfg(dt=dt, L0=1.0, layers=[{"cn2": 1.0, "speed": H / dt, "direction": 37.0}])
    sys2 = build_system(cfg2)
    im = sys2.wfs().grid.to_image(simulate_phase(sys2, times, [np.random.default_rng(4)], progress=False))
    ms = np.array([np.nanmean(np.diff(f, axis=1) ** 2) + np.nanmean(np.diff(f, axis=0) ** 2) for f in im])
    np.testing.assert_allclose(ms / ms[0], 1.0, atol=0.1)


def test_open_loop_telemetry_records_the_truth():
    cfg = _small_system_cfg(
        layers=[
            {"cn2": 0.6, "speed": 10.0, "direction": 30.0},
            {"cn2": 0.4, "speed": 3.0, "direction": 200.0, "direction_rate": 5.0},
        ]
    )
    tel = simulate_telemetry(cfg, 40, seed=2, progress=False)
    system = system_from_telemetry(tel, tel.truth["atmosphere"])
    assert tel.slopes.shape == (40, system.wfs().n_slopes) and tel.loop == "open"
    assert tel.truth["noise_variance"] == pytest.approx(system.noise_variance)
    assert tel.truth["atmosphere"]["layers"][1]["direction_rate"] == 5.0
    assert tel.truth_dm.shape == (40, system.dm.n_actuators) and not tel.dropouts.any()
    again = simulate_telemetry(cfg, 40, seed=2, progress=False)
    np.testing.assert_array_equal(again.slopes, tel.slopes)  # seeded
    other = simulate_telemetry(cfg, 40, seed=3, progress=False)
    assert not np.allclose(other.slopes, tel.slopes)


def test_closed_loop_pseudo_open_loop_identity_and_stability():
    """Closed-loop POL slopes equal the open-loop slopes of the same atmosphere and noise draw;
    the integrator (gain 0.5, delay 2) is stable and reduces the residual."""
    cfg = _small_system_cfg(layers=[{"cn2": 1.0, "speed": 5.0, "direction": 30.0}])
    T = 300
    ol = simulate_telemetry(cfg, T, seed=5, progress=False)
    cl = simulate_telemetry(cfg, T, seed=5, loop="closed", gain=0.5, delay=2, progress=False)
    assert cl.loop == "closed" and cl.delay_frames == 2.0 and cl.dm_commands.shape == (T, ol.truth_dm.shape[1])
    np.testing.assert_allclose(cl.dm_commands[:2], 0.0)  # nothing in force before the first delayed update
    pol = pseudo_open_loop_slopes(cl, system_from_telemetry(cl))
    np.testing.assert_allclose(pol, ol.slopes, rtol=0, atol=1e-10 * np.abs(ol.slopes).max())
    np.testing.assert_array_equal(cl.truth_dm, ol.truth_dm)
    late = slice(T // 3, None)
    assert np.var(cl.slopes[late]) < 0.3 * np.var(ol.slopes[late])
    assert np.abs(cl.dm_commands).max() < 3 * np.abs(ol.truth_dm).max()  # bounded: follows the turbulence


def test_bad_simulation_input():
    cfg = _small_system_cfg()
    with pytest.raises(ValueError, match="frames"):
        simulate_telemetry(cfg, 0, progress=False)
    with pytest.raises(ValueError, match="engine"):
        simulate_telemetry(cfg, 5, engine="lab", progress=False)
    with pytest.raises(ValueError, match="loop"):
        simulate_telemetry(cfg, 5, loop="half", progress=False)
    with pytest.raises(ValueError, match="delay"):
        simulate_telemetry(cfg, 5, loop="closed", delay=0, progress=False)
    with pytest.raises(ValueError, match="max_memory_gb = 4"):
        simulate_telemetry(cfg, 10**6, progress=False, max_memory_gb=4.0)
    with pytest.raises(ValueError, match="validated configuration"):
        simulate_telemetry({"telescope": {}}, 5, progress=False)


@pytest.mark.parametrize("noise", ["uniform", "photon"])
def test_noise_has_the_configured_snr(noise):
    """Same seed, two S/N: the difference is the noise draw scaled by σ_a − σ_b per slope, so it
    measures σ² = mean model slope variance / S/N², spread by the sensor's noise weights."""
    from stgpao.config import build_system

    def cfg(snr):
        c = _small_system_cfg(layers=[{"cn2": 1.0, "speed": 5.0, "direction": 30.0}])
        c["telescope"]["obstruction"] = 0.3  # partly lit lenslets: photon weights differ from one
        c["wfs"].update(snr=snr, noise=noise)
        return c

    T = 400
    a, b = (simulate_telemetry(cfg(s), T, seed=9, progress=False) for s in (5.0, 50.0))
    system = build_system(cfg(5.0))
    wfs = system.wfs()
    sigma2 = system.tables("ff").slope_variance() / 5.0**2
    assert a.truth["noise_variance"] == pytest.approx(sigma2)
    per_slope = wfs.slope_noise_variance(sigma2)
    scale = np.sqrt(per_slope) * (1 - 5.0 / 50.0)  # σ_a − σ_b
    xi = (a.slopes - b.slopes) / scale
    assert np.var(xi) == pytest.approx(1.0, rel=0.06)
    assert abs(np.mean(xi)) < 0.05
    if noise == "photon":
        assert per_slope.max() > 1.2 * per_slope.min()


def test_default_telemetry_is_frozen_at_every_scale():
    """One lenslet pitch per frame toward −x: each frame's slopes are the previous frame's one
    lenslet over, with the frozen remainder (default) and without one; the white remainder breaks that."""
    dt, pitch = 2e-3, 0.2
    cfg = _small_system_cfg(dt=dt, layers=[{"cn2": 1.0, "speed": pitch / dt, "direction": 0.0}])
    cfg["wfs"]["snr"] = 1e6  # noise ~1e-6 of the slopes
    for remainder, bound in (("frozen", 1e-4), ("none", 1e-4), ("white", None)):
        kw = {} if remainder == "frozen" else {"remainder": remainder}
        tel = simulate_telemetry(cfg, 12, seed=4, progress=False, **kw)
        telescope = system_from_telemetry(tel).telescope
        li, N, M = telescope.lenslet_index, telescope.n_lenslets, tel.n_slopes // 2
        img = np.full((12, 2, N, N), np.nan)
        img[:, 0, li[:, 0], li[:, 1]] = tel.slopes[:, :M]
        img[:, 1, li[:, 0], li[:, 1]] = tel.slopes[:, M:]
        now, before = img[1:, :, :, :-1], img[:-1, :, :, 1:]  # ψ(x, t + dt) = ψ(x + v dt, t)
        ok = np.isfinite(now) & np.isfinite(before)
        err = np.abs(now - before)[ok].max() / np.nanstd(img)
        if bound is not None:
            assert ok.sum() > 100 and err < bound
        else:
            assert err > 1e-2


def test_frozen_remainder_variance_is_the_node_remainders():
    """``V = ∫ ρ P (1 − T T) d²f`` by quadrature equals the node remainder's variance (the same
    spectrum aliased onto the lattice and summed over the zone), at two bands, outer scales and weights."""
    grid = PhaseGrid(Telescope(), 4)
    for L0, band, w in ((20.0, 0.5 / (H / 2), 1.0), (1.0, 0.5 / (H / 3), 0.3)):
        V = remainder_variance(R0, L0, w, band)
        rest = NodeRemainder(R0, [L0], [w], H, band, grid.n_side, np.random.default_rng(0))
        assert V == pytest.approx(rest.variance, rel=1e-5)
        assert FrozenRemainder(R0, L0, w, band, np.random.default_rng(1), n_features=8).variance == V
    assert remainder_variance(R0, 20.0, 1.0, 20.0) == pytest.approx(0.01473, rel=1e-3)  # h = 5 cm, pixel h/2


def test_frozen_remainder_features_have_the_remainder_covariance():
    """Over many features, ``V mean_j cos(2π f_j·r)`` at lattice offsets ``|m|, |n| ≤ 3`` is the node
    remainder's covariance: within 4.5 Monte Carlo σ at each offset, and a χ² over all of them."""
    L0, band = 20.0, 0.5 / (H / 2)
    grid = PhaseGrid(Telescope(), 4)
    rest = NodeRemainder(R0, [L0], [1.0], H, band, grid.n_side, np.random.default_rng(0))
    feat = FrozenRemainder(R0, L0, 1.0, band, np.random.default_rng(5), n_features=200_000)
    m = np.arange(-3, 4)
    my, mx = (a.ravel() for a in np.meshgrid(m, m, indexing="ij"))
    r = np.stack([mx * H, my * H], -1)
    c = np.cos(2 * np.pi * (r @ feat.frequencies.T))  # (49, M)
    mc = feat.variance * c.mean(axis=1)
    sigma = feat.variance * c.std(axis=1) / math.sqrt(feat.n_features)
    exact = rest.covariance(my, mx)
    np.testing.assert_allclose(feat.covariance(r), mc, rtol=0, atol=1e-12)
    off = (my != 0) | (mx != 0)
    z = (mc[off] - exact[off]) / sigma[off]
    assert np.abs(z).max() < 4.5, z
    assert np.mean(z**2) < 2.0
    assert mc[~off] == pytest.approx(rest.variance, rel=1e-5)
    assert np.abs(exact[off]).max() > 50 * sigma[off].max()  # the covariances tested are resolved
    # the frequencies lie beyond the screens' flat band, and reach far beyond its edge
    f = np.abs(feat.frequencies)
    assert np.all(f.max(axis=1) > 0.75 * band) and np.hypot(f[:, 0], f[:, 1]).max() > 20 * band


def test_frozen_remainder_translates_with_its_layer():
    """``simulate_phase(remainder="frozen")`` adds, per layer, the same FrozenRemainder evaluated
    directly at ``x + s(t)``: for a turning layer, at times far down the run (large translations)."""
    from stgpao.config import build_system

    dt = 2e-3
    layers = [
        {"cn2": 0.7, "speed": 11.0, "direction": 30.0, "direction_rate": 40.0},
        {"cn2": 0.3, "speed": 20.0, "direction": 200.0},
    ]
    system = build_system(_small_system_cfg(dt=dt, L0=1.0, layers=layers))
    grid, atm = system.wfs().grid, system.atmosphere
    times = np.array([0.0, 0.7, 2.5])
    screens = [np.random.default_rng(1), np.random.default_rng(2)]
    kw = dict(progress=False, max_memory_gb=8.0)
    none = simulate_phase(system, times, [np.random.default_rng(1), np.random.default_rng(2)], **kw)
    frozen = simulate_phase(
        system, times, screens, remainder="frozen", remainder_rngs=[np.random.default_rng(11), np.random.default_rng(12)], **kw
    )
    direct = np.zeros_like(none)
    for l, (layer, seed) in enumerate(zip(atm.layers, (11, 12))):
        rest = FrozenRemainder(
            atm.r0, float(atm.outer_scales[l]), float(atm.weights[l]), screen_band(grid.h / 2), np.random.default_rng(seed)
        )
        direct += rest(grid.xy[None, :, :] + layer_translation(layer, times)[:, None, :])
    np.testing.assert_allclose(frozen - none, direct, rtol=0, atol=2e-6 * np.std(direct))
    assert np.std(direct) == pytest.approx(
        math.sqrt(
            sum(
                remainder_variance(atm.r0, float(L0), float(w), screen_band(grid.h / 2))
                for L0, w in zip(atm.outer_scales, atm.weights)
            )
        ),
        rel=0.2,
    )


def test_frozen_remainder_closes_the_screens_short_lag_structure_function():
    """``E[(φ(x, t + τ) − φ(x, t))²]`` at the nodes for a layer moving 0.3 node per frame, against the
    continuous model ``2 [c(0) − c(|v τ|)]``: the screens alone are ~35 % short at one frame (the
    power beyond their band), screens plus frozen remainder match within ~3 % (3 seeds x 300 frames)."""
    from stgpao.atmosphere import structure_function
    from stgpao.config import build_system

    dt, L0 = 2e-3, 1.0
    system = build_system(_small_system_cfg(dt=dt, L0=L0, layers=[{"cn2": 1.0, "speed": 0.3 * H / dt, "direction": 30.0}]))
    lags = np.array([1, 2, 4])
    model = structure_function(lags * 0.3 * H, system.atmosphere.r0, L0)
    est = {"none": np.zeros(3), "frozen": np.zeros(3)}
    seeds = range(3)
    for seed in seeds:
        for rem in est:
            ph = simulate_phase(
                system,
                np.arange(300) * dt,
                [np.random.default_rng(seed)],
                remainder=rem,
                remainder_rngs=[np.random.default_rng(100 + seed)],
                progress=False,
            )
            est[rem] += np.array([np.mean((ph[k:] - ph[:-k]) ** 2) for k in lags]) / len(seeds)
    np.testing.assert_allclose(est["frozen"] / model, 1.0, atol=0.08)
    assert est["none"][0] < 0.8 * model[0]
    assert abs(est["frozen"][0] / model[0] - 1) < 0.25 * abs(est["none"][0] / model[0] - 1)


def test_bad_remainder_is_refused():
    cfg = _small_system_cfg()
    for bad in (True, False, "Frozen", None):
        with pytest.raises(ValueError, match=r"remainder must be one of \['frozen', 'white', 'none'\]"):
            simulate_telemetry(cfg, 5, progress=False, remainder=bad)
    from stgpao.config import build_system

    system = build_system(cfg)
    with pytest.raises(ValueError, match="remainder"):
        simulate_phase(system, [0.0], [np.random.default_rng(0)], remainder="frozen", progress=False)  # no generators
    with pytest.raises(ValueError, match="points=None"):
        simulate_phase(
            system,
            [0.0],
            [np.random.default_rng(0)],
            remainder="white",
            remainder_rngs=[np.random.default_rng(1)],
            points=np.zeros((3, 2)),
            progress=False,
        )


def test_the_remainder_choice_leaves_screens_and_noise_unchanged():
    """``"none"``, ``"white"`` and ``"frozen"`` with one seed share the screens and the noise: the
    frozen file minus the screens-only file is exactly the slopes of the frozen remainder alone,
    drawn from its own generator (spawned from the remainder's seed)."""
    from stgpao.config import build_system

    cfg = _small_system_cfg(layers=[{"cn2": 1.0, "speed": 10.0, "direction": 30.0}])
    T, seed = 20, 3
    none = simulate_telemetry(cfg, T, seed=seed, progress=False, remainder="none")
    frozen = simulate_telemetry(cfg, T, seed=seed, progress=False)
    white = simulate_telemetry(cfg, T, seed=seed, progress=False, remainder="white")
    system = build_system(cfg)
    wfs, atm = system.wfs(), system.atmosphere
    child = np.random.SeedSequence(seed).spawn(len(atm.layers) + 2)[-1].spawn(len(atm.layers))[0]
    rest = FrozenRemainder(atm.r0, float(atm.outer_scales[0]), 1.0, screen_band(wfs.grid.h / 2), np.random.default_rng(child))
    s = layer_translation(atm.layers[0], np.arange(T) * atm.dt)
    expected = wfs.slopes(rest(wfs.grid.xy[None, :, :] + s[:, None, :]))
    d = frozen.slopes - none.slopes
    np.testing.assert_allclose(d, expected, rtol=0, atol=1e-5 * np.std(expected))
    assert np.std(expected) > 1e-3 * np.std(none.slopes)
    dw = white.slopes - none.slopes
    assert 1e-3 * np.std(none.slopes) < np.std(dw) < 0.2 * np.std(none.slopes)


def test_cli_simulate_takes_the_remainder():
    from stgpao.cli import build_parser

    base = ["simulate", "c.toml", "--frames", "3", "--out", "t.h5"]
    assert build_parser().parse_args(base).remainder == "frozen"
    assert build_parser().parse_args(base + ["--remainder", "none"]).remainder == "none"
    with pytest.raises(SystemExit):
        build_parser().parse_args(base + ["--remainder", "True"])


def test_remainder_features_sets_the_frozen_remainders_feature_count():
    """``remainder_features=M`` is the frozen remainder of ``M`` features (the file minus the screens-only
    file is that remainder's slopes), a different draw from the default's, and a count below 1 is refused."""
    from stgpao.config import build_system

    cfg = _small_system_cfg(layers=[{"cn2": 1.0, "speed": 10.0, "direction": 30.0}])
    T, seed, M = 12, 5, 64
    none = simulate_telemetry(cfg, T, seed=seed, progress=False, remainder="none")
    few = simulate_telemetry(cfg, T, seed=seed, progress=False, remainder_features=M)
    default = simulate_telemetry(cfg, T, seed=seed, progress=False)
    system = build_system(cfg)
    wfs, atm = system.wfs(), system.atmosphere
    child = np.random.SeedSequence(seed).spawn(len(atm.layers) + 2)[-1].spawn(len(atm.layers))[0]
    rest = FrozenRemainder(
        atm.r0, float(atm.outer_scales[0]), 1.0, screen_band(wfs.grid.h / 2), np.random.default_rng(child), n_features=M
    )
    assert rest.n_features == M
    s = layer_translation(atm.layers[0], np.arange(T) * atm.dt)
    expected = wfs.slopes(rest(wfs.grid.xy[None, :, :] + s[:, None, :]))
    np.testing.assert_allclose(few.slopes - none.slopes, expected, rtol=0, atol=1e-5 * np.std(expected))
    assert np.std(few.slopes - default.slopes) > 0.1 * np.std(expected)
    for bad in (0, -3, 2.5):
        with pytest.raises(ValueError, match="remainder_features"):
            simulate_telemetry(cfg, 5, progress=False, remainder_features=bad)
