"""AOT telemetry files (aotpy), the layout dispatch, and the controller file an RTC loads."""

from __future__ import annotations

import math

import numpy as np
import pytest

aotpy = pytest.importorskip("aotpy")
pytest.importorskip("astropy")

from stgpao.cli import main  # noqa: E402
from stgpao.config import validate_config  # noqa: E402
from stgpao.controller_file import (  # noqa: E402
    ControllerUnits,
    apply_controller,
    controller_from_predictor,
    read_controller,
    stack_windows,
    write_controller,
)
from stgpao.telemetry import (  # noqa: E402
    AotReadOptions,
    read_telemetry,
    simulate_telemetry,
    system_from_telemetry,
    write_telemetry,
)
from stgpao.telemetry.aot import aot_wind_direction, command_scale, slope_scale, stgpao_wind_direction  # noqa: E402

QUICK = {"telescope": {"n_lenslets": 8, "diameter": 1.6}, "model": {"n_angles": 16}}


@pytest.fixture(scope="module")
def closed(tmp_path_factory):
    cfg = validate_config(QUICK)
    tel = simulate_telemetry(cfg, 200, loop="closed", progress=False, seed=3)
    tel.slopes[11] = np.nan
    return tel


# ------------------------------------------------------------------ units and conventions
def test_arcsec_and_pixels_to_rad_per_m_by_hand():
    lam = 500e-9
    # 1 arcsec of tilt = 4.8481e-6 rad of wavefront slope: 2π × 4.8481e-6 / 500e-9 = 60.9235 rad/m
    assert slope_scale("arcsec", lam) == pytest.approx(60.9235, rel=1e-5)
    # 0.5 arcsec per pixel: one pixel is half of that
    assert slope_scale("pix", lam, pixel_scale=0.5 * math.pi / 648000) == pytest.approx(30.4617, rel=1e-5)
    assert slope_scale("mas", lam) == pytest.approx(0.0609235, rel=1e-5)
    # a phase gradient at 1.65 µm is 3.3 times that at 500 nm; at the same wavelength, exactly 1
    assert slope_scale("rad/m", lam, phase_wavelength=1.65e-6) == pytest.approx(3.3)
    assert slope_scale("rad/m", lam, phase_wavelength=lam) == 1.0


def test_commands_are_metres_of_surface():
    # 1 nm of DM surface is 2 nm of path: 4π × 1e-9 / 500e-9 = 0.02513 rad of phase
    assert 1e-9 * command_scale("m", 500e-9) == pytest.approx(0.0251327, rel=1e-5)
    assert 1e-9 * command_scale(None, 500e-9, "wavefront") == pytest.approx(0.0125664, rel=1e-5)
    with pytest.raises(ValueError, match="command unit"):
        command_scale("V", 500e-9)


def test_wind_direction_convention():
    # stgpao θ = 0 (+x, East): AOT 90° (East); θ = 90 (+y, North): AOT 0°; the map is its own inverse
    assert aot_wind_direction(0.0) == 90.0
    assert aot_wind_direction(90.0) == 0.0
    assert aot_wind_direction(180.0) == 270.0
    assert stgpao_wind_direction(aot_wind_direction(37.0)) == pytest.approx(37.0)


@pytest.mark.parametrize(
    "unit,kw,match",
    [
        (None, {}, "no unit"),
        ("furlong", {}, "unknown measurement unit"),
        ("pix", {}, "pixel_scale"),
        ("rad/m", {}, "wavelength"),
    ],
)
def test_bad_units_refused(unit, kw, match):
    with pytest.raises(ValueError, match=match):
        slope_scale(unit, 500e-9, **kw)


# ------------------------------------------------------------------ round trips
def test_round_trip_hdf5_aot_hdf5(tmp_path, closed):
    h5, fits_path, back_h5 = tmp_path / "a.h5", tmp_path / "a.fits", tmp_path / "b.h5"
    write_telemetry(h5, closed)
    assert main(["convert", str(h5), str(fits_path)]) == 0
    assert main(["convert", str(fits_path), str(back_h5)]) == 0
    back = read_telemetry(back_h5)
    assert np.array_equal(back.slopes, closed.slopes, equal_nan=True)  # bit for bit, dropout kept
    assert back.config == closed.config and back.dt == closed.dt
    assert back.loop == "closed" and back.delay_frames == closed.delay_frames
    # commands: metres of surface in AOT, one multiplication and one division: the last bit of float64
    np.testing.assert_allclose(back.dm_commands, closed.dm_commands, rtol=4.5e-16, atol=0)
    assert back.truth == closed.truth and np.array_equal(back.truth_dm, closed.truth_dm)
    assert back.metadata["format"] == "AOT" and back.metadata["written_by_stgpao"]
    # the file's atmospheric parameters are metadata (AOT's wind direction converted back to stgpao's)
    atm = back.metadata["atmosphere"][0]
    dirs = [lay["direction"] % 360 for lay in closed.truth["atmosphere"]["layers"]]
    np.testing.assert_allclose(atm["layers_wind_direction_deg_stgpao"][0], dirs, atol=1e-9)
    assert atm["r0_m"] == [closed.truth["atmosphere"]["r0"]]


def test_aot_file_is_standard_and_commands_are_as_sent(tmp_path, closed):
    """What another AOT reader sees: commands as sent, d frames before the exposure they are in force at."""
    p = write_telemetry(tmp_path / "a.fits", closed)
    sys = aotpy.AOSystem.read_from_file(p)
    loop = sys.loops[0]
    assert loop.delay == 2.0 and loop.framerate == pytest.approx(1 / closed.dt)
    meas_fn = np.asarray(sys.wavefront_sensors[0].measurements.time.frame_numbers)
    sent_fn = np.asarray(loop.commands.time.frame_numbers)
    assert np.array_equal(meas_fn - sent_fn, np.full(closed.n_frames, 2))
    k = command_scale("m", 500e-9)
    np.testing.assert_allclose(loop.commands.data * k, closed.dm_commands, rtol=1e-15, atol=1e-300)
    mask = sys.wavefront_sensors[0].subaperture_mask.data
    li = system_from_telemetry(closed).telescope.lenslet_index
    assert np.array_equal(mask[li[:, 0], li[:, 1]], np.arange(li.shape[0]))  # rows y, columns x; map-index order
    # the truth's wind directions in AOT's convention
    atm = sys.atmosphere_params[0]
    want = [aot_wind_direction(lay["direction"]) for lay in closed.truth["atmosphere"]["layers"]]
    np.testing.assert_allclose(atm.layers_wind_direction.data[0], want)


def _aot_file(
    tmp_path,
    *,
    unit="arcsec",
    m_order=None,
    n_frames=50,
    pixel_scale=None,
    two_sensors=False,
    frame_numbers=None,
    im_shape=None,
    coords=True,
    closed=True,
    ref=False,
    no_mask=False,
    no_diameter=False,
):
    """An AOT file built with aotpy's own objects: an 8x8 map of 3.2 m, a 9x9 Fried DM."""
    rng = np.random.default_rng(0)
    s = 8
    yy, xx = np.mgrid[0:s, 0:s]
    r = np.hypot(xx - 3.5, yy - 3.5)
    valid = (r <= 4.0) & (r >= 1.0)
    mask = np.full((s, s), -1)
    M = int(valid.sum())
    order = np.arange(M) if m_order is None else m_order
    mask[valid] = order  # any order: here row-major unless permuted
    tel = aotpy.MainTelescope("UT", enclosing_diameter=None if no_diameter else 3.2, obstruction_diameter=0.0)
    src = aotpy.NaturalGuideStar("star")
    det = aotpy.Detector("det", pixel_scale=pixel_scale)
    fn = list(range(n_frames)) if frame_numbers is None else frame_numbers
    time = aotpy.Time("frames", frame_numbers=fn)
    meas = rng.standard_normal((len(fn), 2, M)) * 0.1
    sensors = []
    for name in ["ho", "lo"] if two_sensors else ["ho"]:
        sensors.append(
            aotpy.ShackHartmann(
                uid=name,
                source=src,
                n_valid_subapertures=M,
                detector=det,
                wavelength=1.65e-6,
                measurements=aotpy.Image(f"{name} gradients", meas, unit=unit, time=time),
                ref_measurements=aotpy.Image(f"{name} ref", np.full((2, M), 0.05), unit=unit) if ref else None,
                subaperture_mask=None if no_mask else aotpy.Image(f"{name} mask", mask),
            )
        )
    ax = (np.arange(s + 1) - s / 2) * 0.4
    xy = [(x, y) for y in ax for x in ax]
    dm = aotpy.DeformableMirror(
        "dm",
        telescope=tel,
        n_valid_actuators=len(xy),
        actuator_coordinates=[aotpy.Coordinates(x, y) for x, y in xy] if coords else [],
    )
    loops = []
    for w in sensors:
        im = aotpy.Image(f"{w.uid} im", rng.standard_normal(im_shape or (M, 2, len(xy))), unit=f"{unit}/m" if unit else None)
        loops.append(
            aotpy.ControlLoop(
                uid=f"{w.uid} loop",
                commanded_corrector=dm,
                input_sensor=w,
                closed=closed,
                framerate=500.0,
                delay=1.5,
                time=time,
                commands=aotpy.Image(f"{w.uid} cmd", rng.standard_normal((len(fn), len(xy))) * 1e-8, unit="m"),
                interaction_matrix=im if coords or im_shape else None,
            )
        )
    system = aotpy.AOSystem(
        ao_mode="SCAO", main_telescope=tel, sources=[src], wavefront_sensors=sensors, wavefront_correctors=[dm], loops=loops
    )
    p = tmp_path / "made.fits"
    system.write_to_file(p, overwrite=True)
    return p, mask, meas, loops[0]


def test_file_made_with_aotpy_is_read(tmp_path):
    p, mask, meas, loop = _aot_file(tmp_path, ref=True, frame_numbers=[0, 1, 2, 3, 5, 6, 7, 8, 9, 10])
    tel = read_telemetry(p)
    M = int((mask >= 0).sum())
    k = slope_scale("arcsec", 500e-9)
    # row 4 is a gap (frame number 4 missing): a dropout; rows after it shift by one
    assert tel.n_frames == 11 and tel.dropouts[4]
    np.testing.assert_allclose(tel.slopes[9, :M], (meas[8, 0] - 0.05) * k)
    np.testing.assert_allclose(tel.slopes[9, M:], (meas[8, 1] - 0.05) * k)
    # commands in force: delay 1.5 frames, a zero-order hold: half of the command sent 1 frame and 2 frames before
    c = loop.commands.data * command_scale("m", 500e-9)
    np.testing.assert_allclose(tel.dm_commands[3], 0.5 * c[2] + 0.5 * c[1])
    assert tel.dropouts[0] and tel.dropouts[1]  # no command in force known before the recording
    assert tel.dropouts[5] and tel.dropouts[6] and not tel.dropouts[7]  # their command pairs span the gap
    # interaction matrix (s_v, 2, a_v) -> (2M, a_v) rad/m per rad, with stgpao's sign (-response)
    im = loop.interaction_matrix.data
    D = tel.interaction_matrix
    assert D.shape == (2 * M, 81)
    np.testing.assert_allclose(D[M + 3], -im[3, 1] * k / command_scale("m", 500e-9))
    assert tel.config["telescope"]["diameter"] == 3.2 and tel.config["telescope"]["n_lenslets"] == 8
    assert tel.metadata["conventions"]["slope_unit"] == "arcsec"
    assert any("pitch" in a for a in tel.metadata["assumed"])


def test_permuted_order_permutes_the_slopes(tmp_path):
    M = 48
    perm = np.random.default_rng(1).permutation(M)
    p, mask, meas, _ = _aot_file(tmp_path, m_order=perm)
    tel = read_telemetry(p)
    assert np.array_equal(np.asarray(tel.config["wfs"]["subapertures"]), mask)
    # slope k is still the subaperture whose map value is k
    np.testing.assert_allclose(tel.slopes[3, :M], meas[3, 0] * slope_scale("arcsec", 500e-9))


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"unit": ""}, "no unit"),
        ({"unit": "volts"}, "unknown measurement unit"),
        ({"unit": "pix"}, "pixel_scale"),
        ({"two_sensors": True}, r"2 Shack-Hartmann sensors \['ho', 'lo'\].*--wfs"),
        ({"im_shape": (48, 2, 80)}, "interaction matrix has shape"),
        ({"coords": False}, "neither actuator coordinates nor an interaction matrix"),
        ({"frame_numbers": [0, 1, 1, 2] + list(range(3, 49))}, "must increase"),
        ({"no_mask": True}, "has no subaperture mask"),
        ({"no_diameter": True}, "no pupil diameter"),
    ],
)
def test_bad_aot_files_refused(tmp_path, kw, match, capsys):
    p, *_ = _aot_file(tmp_path, **kw)
    with pytest.raises(ValueError, match=match):
        read_telemetry(p)
    target = tmp_path / "out.h5"
    assert main(["convert", str(p), str(target)]) == 2  # one line, exit 2, nothing written
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not target.exists() and not list(tmp_path.glob(".out.h5*"))


def test_bad_masks_refused(tmp_path):
    p, mask, meas, _ = _aot_file(tmp_path)
    sys = aotpy.AOSystem.read_from_file(p)
    for bad, match in (
        (np.where(mask == 5, 6, mask), "repeats"),
        (np.where(mask == 5, 99, mask), "out of range"),
        (np.where(mask == 47, -1, mask), "47 valid subapertures but the measurements 48"),
    ):
        sys.wavefront_sensors[0].subaperture_mask = aotpy.Image("ho mask", bad)
        q = tmp_path / "bad.fits"
        sys.write_to_file(q, overwrite=True)
        with pytest.raises(ValueError, match=match):
            read_telemetry(q)


def test_cli_one_line_exit_2_nothing_written(tmp_path, capsys):
    p, *_ = _aot_file(tmp_path, two_sensors=True)
    out = tmp_path / "fit"
    assert main(["fit", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--wfs" in err[0]
    assert not out.exists()
    target = tmp_path / "x.h5"
    assert main(["convert", str(p), str(target)]) == 2 and not target.exists()
    assert main(["convert", str(p), str(target), "--wfs", "lo"]) == 0
    tel = read_telemetry(target)
    assert tel.metadata["sensor"] == "lo"
    assert read_telemetry(p, options=AotReadOptions(wfs="ho")).metadata["sensor"] == "ho"


def test_slope_unit_given_when_the_file_has_none(tmp_path):
    p, mask, meas, _ = _aot_file(tmp_path, unit="")
    tel = read_telemetry(p, options=AotReadOptions(slope_unit="arcsec", wfs="ho"))
    M = int((mask >= 0).sum())
    np.testing.assert_allclose(tel.slopes[7, M:], meas[7, 1] * slope_scale("arcsec", 500e-9))


@pytest.mark.slow
def test_simulate_format_aot(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[telescope]\nn_lenslets = 8\ndiameter = 1.6\n")
    out = tmp_path / "sim.fits"
    assert main(["simulate", str(cfg), "--frames", "30", "--out", str(out), "--no-progress"]) == 0
    tel = read_telemetry(out)
    assert tel.n_frames == 30 and tel.truth is not None


# ------------------------------------------------------------------ the controller file
def test_exported_reconstructor_applied_by_numpy_equals_predict(tmp_path, closed):
    from stgpao.telemetry import pseudo_open_loop_slopes

    system = system_from_telemetry(closed, atmosphere=closed.truth["atmosphere"])
    pr = system.predictor("ff", lags=(0, 1, 3), delay=2.0)
    ctrl = controller_from_predictor(pr, dtype=np.float64)
    path = write_controller(tmp_path / "R.fits", ctrl)
    back = read_controller(path)
    assert back.lags == (0, 1, 3) and back.delay == 2.0 and back.dt == closed.dt
    slopes = pseudo_open_loop_slopes(closed, system)
    k, cmds = apply_controller(back, slopes)
    assert 11 + 3 not in k and 11 not in k  # windows holding the dropout are left out
    # c(k+d) = Σ_l R_l s(k − lag_l), by hand for one frame
    R = back.R
    n = closed.n_slopes
    j = int(k[20])
    by_hand = sum(R[:, i * n : (i + 1) * n] @ slopes[j - lag] for i, lag in enumerate((0, 1, 3)))
    np.testing.assert_allclose(cmds[20], by_hand, rtol=1e-12, atol=1e-12)
    kk, windows = stack_windows(slopes, (0, 1, 3))
    np.testing.assert_allclose(cmds, pr.predict(windows), rtol=1e-10, atol=1e-12)
    # the model interaction matrix: the slopes' response to a command, -A H
    from stgpao.telemetry import interaction_matrix

    np.testing.assert_allclose(back.model_interaction_matrix, -interaction_matrix(system))


def test_controller_in_system_units(tmp_path, closed):
    system = system_from_telemetry(closed, atmosphere=closed.truth["atmosphere"])
    pr = system.predictor("ff", lags=(0,), delay=1.0)
    u = ControllerUnits("pix", 30.0, "m", command_scale("m", 500e-9))
    ctrl = controller_from_predictor(pr, u, dtype=np.float64)
    # one pixel of slope is 30 rad/m; one m of command 2.5e7 rad: R in m per pixel
    np.testing.assert_allclose(ctrl.R, pr.reconstructor_dm() * 30.0 / u.command_factor)
    from astropy.io import fits

    p = write_controller(tmp_path / "R.fits", ctrl)
    h = fits.getheader(p)
    assert h["BUNIT"] == "m / (pix)" and h["CMDTYPE"] == "absolute" and h["LAGS"] == "0"
    assert "x block then y block" in h["SLPORDER"] and "pseudo-open-loop" in h["SLPTYPE"]
    assert fits.getheader(p, "SUBAPERTURE MAP")["MAPORIEN"].startswith("rows y")


def test_a_window_of_frames_reads_the_same_rows(tmp_path, closed):
    p = write_telemetry(tmp_path / "a.fits", closed)
    full = read_telemetry(p)
    part = read_telemetry(p, options=AotReadOptions(frames=slice(50, 120)))
    assert part.n_frames == 70 and part.metadata["frames_read"] == [50, 120]
    assert np.array_equal(part.slopes, full.slopes[50:120], equal_nan=True)
    assert np.array_equal(part.dm_commands, full.dm_commands[50:120])
    assert np.array_equal(part.truth_dm, full.truth_dm[50:120])


def test_gaps_from_timestamps(tmp_path):
    p, mask, meas, loop = _aot_file(tmp_path, closed=False)
    sys = aotpy.AOSystem.read_from_file(p)
    ts = 1.7e9 + np.arange(50) * 0.002
    ts[30:] += 0.004  # two frames missing after frame 29
    w = sys.wavefront_sensors[0]
    w.measurements.time = aotpy.Time("stamps", timestamps=ts.tolist())
    sys.loops[0].time = w.measurements.time
    sys.loops[0].commands = None
    q = tmp_path / "ts.fits"
    sys.write_to_file(q, overwrite=True)
    tel = read_telemetry(q)
    assert tel.n_frames == 52 and tel.loop == "open"
    assert np.flatnonzero(tel.dropouts).tolist() == [30, 31]
    np.testing.assert_allclose(tel.slopes[32, :48], meas[30, 0] * slope_scale("arcsec", 500e-9))


def test_cli_export_in_the_files_units(tmp_path, closed):
    from astropy.io import fits

    cfg = tmp_path / "c.toml"
    cfg.write_text("[telescope]\nn_lenslets = 8\ndiameter = 1.6\n[model]\nlags = [0, 1]\ndelay = 2\n")
    tel_path = write_telemetry(tmp_path / "tel.fits", closed)
    out = tmp_path / "R.fits"
    assert main(["export", str(cfg), "--telemetry", str(tel_path), "--out", str(out)]) == 0
    h = fits.getheader(out)
    assert h["BUNIT"] == "m / (rad/m)" and h["NLAGS"] == 2 and h["DELAY"] == 2.0
    ctrl = read_controller(out)
    assert ctrl.R.shape == (closed.dm_commands.shape[1], 2 * closed.n_slopes) and ctrl.R.dtype == np.float32
    assert main(["export", str(cfg), "--out", str(out)]) == 2  # exists: refused without --overwrite


def test_one_frame_controller_as_an_aot_control_loop(tmp_path, closed):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[telescope]\nn_lenslets = 8\ndiameter = 1.6\n[model]\nlags = [0, 1]\ndelay = 2\n")
    out = tmp_path / "sgp.fits"
    assert main(["export", str(cfg), "--prior", "sgp", "--format", "aot", "--out", str(out)]) == 0
    sys = aotpy.AOSystem.read_from_file(out)
    loop = sys.loops[0]
    cm = loop.control_matrix.data  # (a_v, 2, s_v): the latest frame's x block, then its y block
    n_act, M = cm.shape[0], cm.shape[2]
    system = system_from_telemetry(closed)
    R = system.reconstructor("sgp", delay=2.0).reconstructor_dm()
    np.testing.assert_allclose(cm.reshape(n_act, 2 * M), R, rtol=1e-6, atol=1e-6 * np.abs(R).max())
    assert loop.delay == 2.0 and loop.framerate == pytest.approx(1 / closed.dt)
    # a predictor over two frames does not fit AOT's control matrix: refused, nothing written
    out2 = tmp_path / "ff.fits"
    assert main(["export", str(cfg), "--format", "aot", "--out", str(out2)]) == 2 and not out2.exists()
