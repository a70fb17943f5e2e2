"""Telemetry files: round trips, validation of every bad input, pseudo-open-loop bookkeeping."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from stgpao.config import validate_config
from stgpao.telemetry import (
    Telemetry,
    interaction_matrix,
    pseudo_open_loop_slopes,
    read_telemetry,
    system_from_telemetry,
    write_telemetry,
)

SMALL = {"telescope": {"n_lenslets": 4, "diameter": 0.8, "obstruction": 0.0}, "wfs": {"S": 4, "snr": 50.0}}
NS = 24  # 2M: a 4x4 array on a circular pupil has 12 lenslets at least half lit


def small_config() -> dict:
    cfg = validate_config(SMALL)
    return {k: cfg[k] for k in ("telescope", "wfs", "dm")}


def small_tel(loop: str = "open", T: int = 6, seed: int = 0) -> Telemetry:
    rng = np.random.default_rng(seed)
    cfg = small_config()
    sysm = system_from_telemetry(Telemetry(np.zeros((1, NS)), 0.002, cfg))
    n_act = sysm.dm.n_actuators
    truth = {
        "atmosphere": {"preset": "none", "r0": 0.15, "L0": 20.0, "layers": [{"cn2": 1.0, "speed": 5.0, "direction": 30.0}]},
        "wfs": {"snr": 50.0},
        "noise_variance": 0.25,
    }
    kw = {}
    if loop == "closed":
        kw = {"dm_commands": rng.standard_normal((T, n_act)), "delay_frames": 2.0}
    return Telemetry(
        slopes=rng.standard_normal((T, NS)),
        dt=0.002,
        config=cfg,
        loop=loop,
        truth=truth,
        truth_dm=rng.standard_normal((T, n_act)),
        **kw,
    )


@pytest.mark.parametrize("loop", ["open", "closed"])
def test_round_trip(tmp_path, loop):
    tel = small_tel(loop)
    tel.slopes[2, 5] = np.nan  # a dropout
    path = write_telemetry(tmp_path / "tel.h5", tel)
    back = read_telemetry(path)
    assert back.loop == loop and back.dt == tel.dt and back.config == tel.config
    np.testing.assert_array_equal(back.slopes, tel.slopes)
    np.testing.assert_array_equal(back.truth_dm, tel.truth_dm)
    assert back.truth == tel.truth
    assert back.dropouts.tolist() == [False, False, True, False, False, False]
    assert back.n_frames == 6 and back.n_slopes == NS
    if loop == "closed":
        np.testing.assert_array_equal(back.dm_commands, tel.dm_commands)
        assert back.delay_frames == 2.0
    else:
        assert back.dm_commands is None
    with h5py.File(path) as f:  # the documented layout
        assert set(f.attrs) >= {"dt_s", "config", "loop", "stgpao_version"}
        assert json.loads(f.attrs["config"])["telescope"]["n_lenslets"] == 4
        assert f["truth"].attrs["noise_variance"] == 0.25 and "dm_coefficients" in f["truth"]
    assert not list(tmp_path.glob(".*"))  # no temporary file left beside it


def test_all_nan_file_is_readable(tmp_path):
    tel = small_tel()
    tel.slopes[:] = np.nan
    back = read_telemetry(write_telemetry(tmp_path / "nan.h5", tel))
    assert back.dropouts.all()


def _write_raw(path, slopes, attrs, datasets=None):
    with h5py.File(path, "w") as f:
        f.create_dataset("slopes", data=slopes)
        for k, v in attrs.items():
            f.attrs[k] = v
        for k, v in (datasets or {}).items():
            f.create_dataset(k, data=v)
    return path


def _good_attrs():
    return {"dt_s": 0.002, "config": json.dumps(small_config()), "loop": "open"}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"loop": "half"}, "loop"),
        ({"dt_s": -1.0}, "dt"),
        ({"config": "{not json"}, "config"),
        ({"config": json.dumps({"telescope": {"n_lenslets": 5}})}, "slopes"),  # 2M of 5x5 lenslets is not NS
        ({"config": json.dumps({"telescope": {"diametr": 1.0}})}, "diametr"),
        ({"config": json.dumps({"atmosphere": {}})}, "atmosphere"),
    ],
)
def test_bad_attributes(tmp_path, change, message):
    attrs = {**_good_attrs(), **change}
    path = _write_raw(tmp_path / "bad.h5", np.zeros((4, NS)), attrs)
    with pytest.raises(ValueError, match=message) as exc:
        read_telemetry(path)
    assert "bad.h5" in str(exc.value)


@pytest.mark.parametrize("missing", ["dt_s", "config", "loop"])
def test_missing_attribute(tmp_path, missing):
    attrs = _good_attrs()
    del attrs[missing]
    path = _write_raw(tmp_path / "m.h5", np.zeros((4, NS)), attrs)
    with pytest.raises(ValueError, match=f"missing root attribute '{missing}'"):
        read_telemetry(path)


def test_missing_slopes_and_not_hdf5(tmp_path):
    p = tmp_path / "noslopes.h5"
    with h5py.File(p, "w") as f:
        f.attrs.update(_good_attrs())
    with pytest.raises(ValueError, match="missing dataset 'slopes'"):
        read_telemetry(p)
    txt = tmp_path / "tel.h5"
    txt.write_text("slopes, but as text\n")
    with pytest.raises(ValueError, match="not an HDF5 file"):
        read_telemetry(txt)
    with pytest.raises(ValueError, match="does not exist"):
        read_telemetry(tmp_path / "absent.h5")


def test_closed_loop_needs_commands(tmp_path):
    attrs = {**_good_attrs(), "loop": "closed", "delay_frames": 2.0}
    with pytest.raises(ValueError, match="dm_commands"):
        read_telemetry(_write_raw(tmp_path / "c.h5", np.zeros((4, NS)), attrs))
    n_act = small_tel("closed").dm_commands.shape[1]
    with pytest.raises(ValueError, match="delay_frames"):
        read_telemetry(
            _write_raw(
                tmp_path / "d.h5", np.zeros((4, NS)), {**_good_attrs(), "loop": "closed"}, {"dm_commands": np.zeros((4, n_act))}
            )
        )


@pytest.mark.parametrize(
    "slopes, commands, message",
    [
        (np.zeros((4, NS - 1)), None, f"{NS - 1} slopes per frame"),
        (np.zeros(NS), None, "2-D"),
        (np.zeros((0, NS)), None, "at least one frame"),
        (np.zeros((4, NS)), "frames", "3 frames but slopes has 4"),
        (np.zeros((4, NS)), "actuators", "actuators per frame"),
    ],
)
def test_wrong_shapes_refused(tmp_path, slopes, commands, message):
    n_act = small_tel("closed").dm_commands.shape[1]
    ds = {}
    attrs = _good_attrs()
    if commands is not None:
        attrs |= {"loop": "closed", "delay_frames": 2.0}
        ds["dm_commands"] = np.zeros((3, n_act)) if commands == "frames" else np.zeros((4, n_act + 1))
    with pytest.raises(ValueError, match=message):
        read_telemetry(_write_raw(tmp_path / "s.h5", slopes, attrs, ds))


def test_system_from_telemetry():
    tel = small_tel()
    s = system_from_telemetry(tel)
    assert s.telescope.n_lenslets == 4 and s.wfs().n_slopes == tel.n_slopes and s.atmosphere.dt == tel.dt
    s2 = system_from_telemetry(tel, tel.truth["atmosphere"], snr=10.0)
    assert len(s2.atmosphere.layers) == 1 and s2.snr == 10.0
    with pytest.raises(ValueError, match="frame period"):
        system_from_telemetry(tel, {**tel.truth["atmosphere"], "dt": 0.001})
    with pytest.raises(ValueError, match="override"):
        system_from_telemetry(tel, snrr=3)


def test_pseudo_open_loop_adds_the_command_slopes():
    """POL = residual + D c, with D the slopes of unit commands through the sensor (tilt check)."""
    tel = small_tel("closed")
    sysm = system_from_telemetry(tel)
    D = interaction_matrix(sysm)
    # all actuators pushed by 1 rad: a near-flat surface, slopes near zero inside the pupil
    # (a Fried DM with equal commands is flat where every influence overlaps); a tilt of commands
    # along x gives a uniform x slope of (1 rad per actuator pitch) / pitch.
    xy = sysm.dm.actuator_xy
    c_tilt = xy[:, 0] / sysm.telescope.pitch  # 1 rad per pitch
    s = D @ c_tilt
    M = sysm.telescope.n_valid
    # interior lenslets (away from the edge actuators): uniform slope
    interior = np.all((sysm.telescope.lenslet_index >= 1) & (sysm.telescope.lenslet_index <= 2), axis=1)
    np.testing.assert_allclose(s[:M][interior], s[:M][interior][0], rtol=0.05)
    assert s[:M][interior][0] > 0 and np.all(np.abs(s[M:][interior]) < 0.05 * s[:M][interior][0])
    pol = pseudo_open_loop_slopes(tel, sysm)
    np.testing.assert_allclose(pol, tel.slopes + tel.dm_commands @ D.T)
    open_tel = small_tel("open")
    np.testing.assert_array_equal(pseudo_open_loop_slopes(open_tel, sysm), open_tel.slopes)


SMALL_TOML = """
[telescope]
n_lenslets = 4
diameter = 0.8
obstruction = 0.0
[atmosphere]
preset = "none"
L0 = 2.0
[[atmosphere.layers]]
cn2 = 0.7
speed = 9.0
direction = 40.0
[[atmosphere.layers]]
cn2 = 0.3
speed = 1.5
direction = 250.0
direction_rate = 10.0
"""


def test_cli_simulate(tmp_path, capsys):
    from stgpao.cli import main

    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL_TOML)
    out = tmp_path / "tel.h5"
    assert main(["simulate", str(cfg), "--frames", "30", "--out", str(out), "--seed", "4", "--no-progress"]) == 0
    assert "30 frames" in capsys.readouterr().out
    tel = read_telemetry(out)
    assert tel.n_frames == 30 and tel.loop == "open" and tel.truth["atmosphere"]["layers"][1]["direction_rate"] == 10.0
    closed = tmp_path / "closed.h5"
    args = [
        "simulate",
        str(cfg),
        "--frames",
        "30",
        "--out",
        str(closed),
        "--loop",
        "closed",
        "--gain",
        "0.3",
        "--seed",
        "4",
        "--no-progress",
    ]
    assert main(args) == 0
    cl = read_telemetry(closed)
    assert cl.loop == "closed" and cl.delay_frames == 2.0
    # same seed: the pseudo-open-loop slopes are the open-loop file's slopes
    np.testing.assert_allclose(pseudo_open_loop_slopes(cl, system_from_telemetry(cl)), tel.slopes, atol=1e-9)
    bad = tmp_path / "bad.h5"
    assert main(["simulate", str(cfg), "--frames", "0", "--out", str(bad), "--no-progress"]) == 2
    assert "frames" in capsys.readouterr().err and not bad.exists()
    assert main(["simulate", str(cfg), "--frames", "5", "--out", str(bad), "--remainder-features", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "remainder_features" in err and "Traceback" not in err and not bad.exists()
    assert main(["simulate", str(tmp_path / "none.toml"), "--frames", "5", "--out", str(bad)]) == 2
    assert "does not exist" in capsys.readouterr().err and not list(tmp_path.glob(".bad*"))
    again = ["simulate", str(cfg), "--frames", "5", "--out", str(out), "--no-progress"]
    assert main(again) == 2 and "--overwrite" in capsys.readouterr().err
    assert read_telemetry(out).n_frames == 30  # untouched
    assert main(again + ["--overwrite"]) == 0 and read_telemetry(out).n_frames == 5
