"""The reconstructor bank: grid parsing, nearest with scaled distances, a LocalCluster run, kill and resume, CLI."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from stgpao import Bank
from stgpao.bank import (
    BankGrid,
    build_bank,
    compute_entry,
    condition_config,
    conditions_from_fit,
    entry_id,
    load_grid,
    parse_grid,
)
from stgpao.cli import QUICK_OVERRIDES, main
from stgpao.config import build_system, validate_config
from stgpao.files import write_json

#: The 8x8 quick system with two priors (FF-GP and S-GP hold): about a second per entry.
QUICK = {**QUICK_OVERRIDES, "model": {**QUICK_OVERRIDES["model"], "priors": ["ff", "sgp"]}}
GRID = {"r0": [0.1, 0.2], "speed_scale": [1.0, 2.0]}
QUICK_TOML = """[telescope]
n_lenslets = 8
diameter = 1.6
[model]
n_angles = 16
priors = ["ff", "sgp"]
"""
GRID_TOML = "[grid]\nr0 = [0.1, 0.2]\nspeed_scale = [1.0, 2.0]\n"


# --------------------------------------------------------------------------- grid parsing
def test_grid_is_the_product_of_the_axes():
    g = parse_grid({"r0": [0.1, 0.2, 0.3], "snr": [10, 100], "atmosphere.L0": [20.0]})
    assert len(g) == 6 and len(g.conditions()) == 6
    assert g.conditions()[1] == {"r0": 0.1, "snr": 100.0, "atmosphere.L0": 20.0}
    assert len({entry_id(c) for c in g.conditions()}) == 6


@pytest.mark.parametrize(
    "table, words",
    [
        ({"wind": [1.0]}, "unknown grid axis 'wind'"),
        ({"atmosphere.nothing": [1.0]}, "unknown grid axis 'atmosphere.nothing'"),
        ({"r0": []}, "'r0' is an empty list"),
        ({"r0": 0.1}, "'r0' must be a list"),
        ({"model.priors": [["ff"]]}, "'model.priors' is not a scalar config key"),
        ({"atmosphere.layers": [1]}, "'atmosphere.layers' is not a scalar config key"),
        ({"atmosphere.r0": [0.1]}, "is the axis 'r0'"),
        ({"r0": [0.1, 0.1]}, "repeats a value"),
        ({"r0": [-0.1]}, "must be > 0"),
        ({"snr": ["high"]}, "must be a finite number"),
        ({"atmosphere.L0": [math.inf]}, "must be finite"),
        ({}, "at least one axis"),
    ],
)
def test_bad_grids_are_refused_by_name(table, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        parse_grid(table)


def test_grid_file_has_one_grid_table(tmp_path):
    p = tmp_path / "g.toml"
    p.write_text("[grid]\nr0 = [0.1]\n[other]\nx = 1\n")
    with pytest.raises(ValueError, match="unknown table or key 'other'"):
        load_grid(p)
    p.write_text("r0 = [0.1]\n")
    with pytest.raises(ValueError, match="unknown table or key 'r0'"):
        load_grid(p)
    p.write_text(GRID_TOML)
    assert load_grid(p).axes == {"r0": (0.1, 0.2), "speed_scale": (1.0, 2.0)}


def test_condition_config_scales_speeds_and_turns_directions():
    base = validate_config({})
    atm0 = build_system(base).atmosphere
    cfg = condition_config(base, {"speed_scale": 1.5, "direction_offset": 30.0, "r0": 0.1, "atmosphere.L0": 40.0})
    atm = build_system(cfg).atmosphere
    assert atm.r0 == 0.1 and atm.L0 == 40.0
    assert atm.wind_speed_53 == pytest.approx(1.5 * atm0.wind_speed_53, rel=1e-12)
    # the Cn2-weighted mean velocity turns by the offset and grows by the scale
    v0, v = atm0.weights @ atm0.velocities, atm.weights @ atm.velocities
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    np.testing.assert_allclose(v, 1.5 * np.array([c * v0[0] - s * v0[1], s * v0[0] + c * v0[1]]), rtol=1e-12)
    with pytest.raises(ValueError, match=r"grid entry \{'atmosphere.L0': -1.0\}: config section \[atmosphere\]: L0"):
        condition_config(base, {"atmosphere.L0": -1.0})


# --------------------------------------------------------------------------- nearest
def _fake_bank(path: Path, axes: dict) -> Bank:
    """A bank description and index without entry files (nearest reads only the conditions)."""
    grid = BankGrid({k: tuple(v) for k, v in axes.items()})
    conds = grid.conditions()
    write_json(path / "bank.json", {"format": "stgpao-bank", "version": "0", "config": {}, "grid": grid.to_dict()})
    write_json(
        path / "index.json",
        {"entries": [{"id": entry_id(c), "file": f"entries/{entry_id(c)}.h5", "conditions": c} for c in conds]},
    )
    return Bank(path)


def test_nearest_scales_each_axis_by_its_grid_step(tmp_path):
    bank = _fake_bank(
        tmp_path, {"r0": [0.1, 0.2, 0.4], "atmosphere.L0": [10.0, 30.0], "direction_offset": [0.0, 90.0, 180.0, 270.0]}
    )
    assert len(bank) == 24 and bank.complete and len(list(bank)) == 24
    # r0 is compared in logarithms: 0.145 is nearer 0.2 than 0.1 (a linear distance would say 0.1)
    assert bank.nearest({"r0": 0.145}).conditions["r0"] == 0.2
    # half a grid step in log r0 and nothing else: distance 0.5 whatever the units
    e = bank.nearest({"r0": 0.1 * math.sqrt(2.0) * 0.999, "atmosphere.L0": 10.0, "direction_offset": 0.0})
    assert e.conditions == {"r0": 0.1, "atmosphere.L0": 10.0, "direction_offset": 0.0}
    assert bank.distance({"r0": 0.1 * math.sqrt(2.0), "atmosphere.L0": 10.0}, e) == pytest.approx(0.5, rel=1e-12)
    # L0 step 20 m: 5 m is a quarter step; directions wrap at 360 degrees (350 is 10 from 0)
    assert bank.distance({"atmosphere.L0": 15.0}, e) == pytest.approx(0.25)
    assert bank.nearest({"direction_offset": 350.0}).conditions["direction_offset"] == 0.0
    assert bank.distance({"direction_offset": 350.0}, e) == pytest.approx(10.0 / 90.0)
    # a user scale replaces the grid step
    assert bank.distance({"atmosphere.L0": 15.0}, e, scales={"atmosphere.L0": 5.0}) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown axis 'snr'"):
        bank.nearest({"snr": 10.0})
    with pytest.raises(ValueError, match="must be > 0"):
        bank.nearest({"r0": 0.0})


def test_bank_select_maps_a_fit_to_the_axes(tmp_path):
    base = validate_config(QUICK)
    bank = _fake_bank(
        tmp_path,
        {
            "r0": [0.1, 0.2],
            "snr": [10.0, 100.0],
            "speed_scale": [1.0, 2.0],
            "direction_offset": [0.0, 90.0],
            "model.delay": [1.0, 2.0],
        },
    )
    write_json(tmp_path / "bank.json", {**json.loads((tmp_path / "bank.json").read_text()), "config": base})
    bank = Bank(tmp_path)
    atm = build_system(base).atmosphere
    # the configuration's layers at 1.7x the speed, turned by 50 degrees, r0 0.13 m at 500 nm given at 550 nm,
    # and the noise of S/N 30 at that r0
    at = condition_config(base, {"r0": 0.13, "snr": 30.0})
    fit = {
        "layers": [
            {"cn2_fraction": float(w), "speed_ms": 1.7 * l.speed, "direction_deg": l.direction + 50.0}
            for w, l in zip(atm.weights, atm.layers)
        ],
        "r0_m": 0.13 * (550 / 500) ** 1.2,
        "wavelength_m": 550e-9,
        "L0_m": base["atmosphere"]["L0"],
        "noise_variance_rad2_per_m2": build_system(at).noise_variance,
        "dt_s": 0.002,
    }
    q, missing = conditions_from_fit(bank, fit)
    assert missing == ["model.delay"]
    assert q["r0"] == pytest.approx(0.13, rel=1e-12)
    assert q["snr"] == pytest.approx(30.0, rel=1e-9)
    assert q["speed_scale"] == pytest.approx(1.7, rel=1e-12)
    assert q["direction_offset"] == pytest.approx(50.0, abs=1e-9)
    assert bank.nearest(q).conditions == {
        "r0": 0.1,
        "snr": 10.0,
        "speed_scale": 2.0,
        "direction_offset": 90.0,
        "model.delay": 1.0,
    }
    (tmp_path / "fit.json").write_text(json.dumps(fit))
    # this bank's entries have no files: bank-select never prints an entry whose file is gone
    with pytest.raises(ValueError, match="is missing"):
        bank.nearest(q).reconstructor("ff")
    assert main(["bank-select", str(tmp_path), "--fit", str(tmp_path / "fit.json"), "--out", str(tmp_path / "sel.json")]) == 2
    assert not (tmp_path / "sel.json").exists()


# --------------------------------------------------------------------------- building: cluster, crash, resume
def _arrays(bank: Bank) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for e in bank:
        d = e.load()
        out[e.id] = {f"{g}/{p}": np.asarray(v) for g in ("reconstructor_dm", "variance_dm_rad2") for p, v in d[g].items()}
    return out


def _finished(out: Path) -> list[Path]:
    """Entry files in place (not the hidden temporaries of a write in progress)."""
    return [p for p in (out / "entries").glob("*.h5") if not p.name.startswith(".")] if (out / "entries").is_dir() else []


@pytest.mark.slow
def test_local_cluster_run_and_kill_and_resume_give_the_same_entries(tmp_path):
    cfg = validate_config(QUICK)
    grid = parse_grid(GRID)
    # 1. uninterrupted, on a LocalCluster of 2 worker processes
    full = build_bank(cfg, grid, tmp_path / "full", workers=2, blas_threads=1, progress=False)
    assert (full.computed, full.skipped, full.workers) == (4, 0, 2)
    bank = Bank(tmp_path / "full")
    assert len(bank) == 4 and bank.complete
    # physics: more turbulence (smaller r0) and faster wind give a larger predicted error
    var = {(e.conditions["r0"], e.conditions["speed_scale"]): {p: e.variance_dm(p).mean() for p in ("ff", "sgp")} for e in bank}
    for p in ("ff", "sgp"):
        for s in (1.0, 2.0):
            assert var[(0.1, s)][p] > var[(0.2, s)][p]
        for r0 in (0.1, 0.2):
            assert var[(r0, 2.0)][p] > var[(r0, 1.0)][p]
    e = bank.nearest({"r0": 0.11, "speed_scale": 1.9})
    assert e.conditions == {"r0": 0.1, "speed_scale": 2.0}
    R = e.reconstructor("ff")
    sysm = build_system(e.load()["config"])
    assert R.dtype == np.float32 and R.shape == (sysm.dm.n_actuators, 2 * 5 * sysm.telescope.n_valid)
    assert e.load()["config"]["atmosphere"]["r0"] == 0.1 and "stgpao_version" in e.load()

    # 2. a run killed after its first entry (the process and everything it started), then resumed
    (tmp_path / "c.toml").write_text(QUICK_TOML)
    (tmp_path / "g.toml").write_text(GRID_TOML)
    out = tmp_path / "crashed"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "stgpao.cli",
            "bank",
            str(tmp_path / "c.toml"),
            "--grid",
            str(tmp_path / "g.toml"),
            "--out",
            str(out),
            "--workers",
            "0",
            "--blas-threads",
            "1",
            "--no-progress",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and not _finished(out):
            time.sleep(0.02)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    n_done = len(_finished(out))
    assert 1 <= n_done < 4
    resumed = build_bank(cfg, grid, out, workers=0, blas_threads=1, progress=False)
    assert (resumed.skipped, resumed.computed) == (n_done, 4 - n_done)
    a, b = _arrays(bank), _arrays(Bank(out))
    assert list(a) == list(b)  # same entries, in grid order
    for i in a:
        assert a[i].keys() == b[i].keys()
        for k in a[i]:
            assert a[i][k].dtype == b[i][k].dtype and np.array_equal(a[i][k], b[i][k]), (i, k)
    # a third run has nothing left to do
    again = build_bank(cfg, grid, out, workers=0, progress=False)
    assert (again.skipped, again.computed) == (4, 0)


def test_a_bank_of_another_configuration_is_refused(tmp_path):
    cfg = validate_config(QUICK)
    grid = parse_grid({"r0": [0.15]})
    build_bank(cfg, grid, tmp_path / "b", workers=0, progress=False)
    other = condition_config(cfg, {"snr": 50.0})
    with pytest.raises(ValueError, match="another configuration"):
        build_bank(other, grid, tmp_path / "b", workers=0, progress=False)
    with pytest.raises(ValueError, match="another grid"):
        build_bank(cfg, parse_grid({"r0": [0.2]}), tmp_path / "b", workers=0, progress=False)


def test_compute_entry_is_the_predictor_of_the_config():
    cfg = validate_config({**QUICK, "model": {**QUICK["model"], "priors": ["ff"]}})
    from threadpoolctl import threadpool_limits

    r = compute_entry(cfg, 1)
    with threadpool_limits(1):  # the same threads: the same bits
        pred = build_system(cfg).predictor("ff", lags=5, delay=2.0)
        R, var = pred.reconstructor_dm(np.float32), pred.posterior_variance_dm
    np.testing.assert_array_equal(r["reconstructor_dm"]["ff"], R)
    np.testing.assert_array_equal(r["variance_dm_rad2"]["ff"], var)


# --------------------------------------------------------------------------- command line errors
@pytest.mark.parametrize(
    "argv, words",
    [
        (["bank", "{c}", "--grid", "{d}/missing.toml", "--out", "{d}/b"], "does not exist"),
        (["bank", "{c}", "--grid", "{g}", "--out", "{d}/b", "--workers", "2", "--scheduler", "tcp://x:1"], "--workers"),
        (["bank", "{c}", "--grid", "{g}", "--out", "{d}/b", "--workers", "-1"], "--workers must be an integer >= 0"),
        (["bank", "{c}", "--grid", "{g}", "--out", "{d}/b", "--blas-threads", "0"], "--blas-threads"),
        (["bank", "{c}", "--grid", "{bad}", "--out", "{d}/b"], "grid axis 'r0' is an empty list"),
        (["bank-select", "{d}", "--fit", "{d}/fit.json"], "is not a reconstructor bank"),
    ],
)
def test_cli_errors_exit_2(tmp_path, capsys, argv, words):
    (tmp_path / "c.toml").write_text(QUICK_TOML)
    (tmp_path / "g.toml").write_text(GRID_TOML)
    (tmp_path / "bad.toml").write_text("[grid]\nr0 = []\n")
    sub = {"c": tmp_path / "c.toml", "g": tmp_path / "g.toml", "bad": tmp_path / "bad.toml", "d": tmp_path}
    assert main([a.format(**sub) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("stgpao: error:") and words in err and len(err.strip().splitlines()) == 1
