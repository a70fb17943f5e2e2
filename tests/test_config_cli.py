"""Configuration validation, the CLI, and the files it writes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stgpao.cli import main
from stgpao.config import build_system, default_config, load_config, model_settings, validate_config
from stgpao.files import read_hdf5, write_json


def test_default_config_is_the_paper_system():
    cfg = validate_config({})
    sysm = build_system(cfg)
    assert sysm.telescope.n_lenslets == 16 and sysm.telescope.diameter == 3.2
    assert sysm.S == 4 and sysm.snr == 100
    assert len(sysm.atmosphere.layers) == 7
    assert model_settings(cfg) == {"priors": ["ff", "waff", "sgp"], "lags": (0, 1, 2, 3, 4), "delay": 2.0}


@pytest.mark.parametrize(
    "user, name",
    [
        ({"telescope": {"diameter": 3.2, "diamter": 3}}, "telescope.diamter"),
        ({"telescop": {}}, "telescop"),
        ({"wfs": {"S": 5.5}}, "wfs.S"),
        ({"wfs": {"S": "3+1"}}, "wfs.S"),
        ({"atmosphere": {"r0": -0.1}}, "r0"),
        ({"atmosphere": {"L0": 0}}, "L0"),
        ({"atmosphere": {"layers": [{"cn2": 1, "speed": float("nan"), "direction": 0}]}}, "speed"),
        ({"atmosphere": {"layers": [{"cn2": 1, "speed": 5, "direction": 0, "height": 3}]}}, "height"),
        ({"model": {"history": 0}}, "history"),
        ({"model": {"lags": [0, -2]}}, "lags"),
        ({"model": {"delay": -1}}, "delay"),
        ({"model": {"priors": ["ff", "kalman"]}}, "kalman"),
        ({"telescope": {"n_lenslets": 2.5}}, "n_lenslets"),
    ],
)
def test_bad_configs_are_refused_naming_the_key(user, name):
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        build_system(validate_config(user))


def test_default_config_round_trips_through_toml(tmp_path, capsys):
    assert main(["config"]) == 0
    text = capsys.readouterr().out
    p = tmp_path / "c.toml"
    p.write_text(text)
    assert load_config(p) == default_config()


def test_demo_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--no-progress", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    for key in ("gain_dm", "rms_dm_nm", "config", "version", "elapsed_s"):
        assert key in s
    for p in ("ff", "waff"):
        assert set(s["gain_dm"][p]) == {"median", "min", "max"}
    assert set(s["rms_dm_nm"]) >= {"sgp", "ff", "waff"}
    assert s["gain_dm"]["ff"]["median"] > s["gain_dm"]["waff"]["median"] > 1
    assert s["rms_dm_nm"]["ff"] < s["rms_dm_nm"]["waff"] < s["rms_dm_nm"]["sgp"]
    for png in ("variance_dm.png", "gain_dm.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    h = read_hdf5(out / "results.h5")
    assert h["stgpao_version"] == s["version"]
    assert h["config"]["telescope"]["n_lenslets"] == 8
    R = h["reconstructor_dm"]["ff"]
    assert R.dtype == np.float32 and R.shape[1] == 5 * 2 * s["system"]["n_valid_lenslets"]
    assert not list(out.glob(".*"))  # no temporary files left


def test_run_with_a_toml_file(tmp_path, capsys):
    cfg = tmp_path / "sys.toml"
    cfg.write_text(
        """
[telescope]
diameter = 1.2
obstruction = 0.0
n_lenslets = 6
[wfs]
S = "2+1"
snr = 20
[atmosphere]
preset = "none"
r0 = 0.12
[[atmosphere.layers]]
cn2 = 1.0
speed = 15.0
direction = 45.0
[model]
priors = ["ff", "sgp", "mix"]
lags = [0, 3]
ff_layers = [0]
"""
    )
    out = tmp_path / "run"
    assert main(["run", str(cfg), "--out", str(out), "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["model"]["lags"] == [0, 3]
    assert s["gain_dm"]["ff"]["median"] > 1
    # with one layer modelled as frozen flow the mixture is the FF-GP prior
    assert s["rms_dm_nm"]["mix"] == pytest.approx(s["rms_dm_nm"]["ff"], rel=1e-9)


def test_cli_reports_bad_config(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[dm]\ncouplng = 0.3\n")
    assert main(["run", str(cfg), "--out", str(tmp_path / "x")]) == 2
    assert "dm.couplng" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.toml")]) == 2


def test_interrupted_write_leaves_no_file(tmp_path):
    class Boom:
        pass

    target = tmp_path / "s.json"
    with pytest.raises(TypeError):
        write_json(target, {"a": Boom()})
    assert not target.exists() and not list(tmp_path.iterdir())


@pytest.mark.slow
def test_fits_export_of_reconstructors(tmp_path):
    fits = pytest.importorskip("astropy.io.fits")
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--no-progress", "--fits", "--out", str(out)]) == 0
    h = read_hdf5(out / "results.h5")
    with fits.open(out / "reconstructor_dm_ff.fits") as f:
        np.testing.assert_array_equal(f[0].data, h["reconstructor_dm"]["ff"])
        assert f[0].header["STGPAOV"] == h["stgpao_version"]
