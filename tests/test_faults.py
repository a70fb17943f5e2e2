"""Fault suite: bad input through the Python API, TOML files and the CLI.

Every case must end in a clear ``ValueError`` (CLI: one line ``stgpao: error:``
and exit code 2, no traceback unless ``--debug``) that names the field, or in
a correct result.  Case ids start with ``msg-`` (a message is expected) or
``ok-`` (a correct result is expected).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from stgpao.atmosphere import Atmosphere, Layer, paper_atmosphere
from stgpao.checks import check_finite
from stgpao.cli import main
from stgpao.config import build_system, load_config, model_settings, validate_config
from stgpao.dm import DeformableMirror
from stgpao.files import MANIFEST, atomic_path, read_manifest, run_folder, stale_temporaries, verify_manifest
from stgpao.geometry import Telescope
from stgpao.kernels import SpatialKernel
from stgpao.posterior import parse_lags
from stgpao.config import estimate_prediction
from stgpao.resources import check_memory, estimate_sizes
from stgpao.system import AOSystem

ROOT = Path(__file__).resolve().parents[1]

#: A system small enough for a full CLI run in about a second.
TINY = """
[telescope]
diameter = 0.8
obstruction = 0.0
n_lenslets = 4
[model]
priors = ["ff", "sgp"]
history = 2
n_angles = 8
"""


def _layer(**kw):
    return Layer(**({"cn2": 1.0, "speed": 5.0, "direction": 0.0} | kw))


def _atm(**kw):
    return Atmosphere(**({"r0": 0.15, "L0": 20.0, "layers": (_layer(),)} | kw))


def _no_lenslet():
    return Telescope(obstruction=0.99).lenslet_index


# ------------------------------------------------------------------ the API door
API_MESSAGES = [
    ("msg-telescope-diameter-str", lambda: Telescope(diameter="3.2"), "diameter"),
    ("msg-telescope-n_lenslets-str", lambda: Telescope(n_lenslets="16"), "n_lenslets"),
    ("msg-telescope-obstruction-str", lambda: Telescope(obstruction="0.1"), "obstruction"),
    ("msg-telescope-threshold-nan", lambda: Telescope(illumination_threshold=float("nan")), "illumination_threshold"),
    ("msg-telescope-no-valid-lenslet", _no_lenslet, "no valid lenslet.*obstruction"),
    ("msg-atmosphere-r0-str", lambda: _atm(r0="0.15"), "r0"),
    ("msg-atmosphere-r0-tiny", lambda: _atm(r0=1e-200), "r0"),
    ("msg-atmosphere-r0-bool", lambda: _atm(r0=True), "r0"),
    ("msg-atmosphere-dt-huge", lambda: _atm(dt=1e300), "dt"),
    ("msg-atmosphere-no-layers", lambda: _atm(layers=()), "layers"),
    ("msg-atmosphere-layers-not-layer", lambda: _atm(layers=({"cn2": 1},)), "Layer"),
    ("msg-layer-cn2-str", lambda: _layer(cn2="1"), "cn2"),
    ("msg-layer-speed-huge", lambda: _layer(speed=1e300), "speed"),
    ("msg-layer-speed-negative", lambda: _layer(speed=-1.0), "speed"),
    ("msg-layer-direction-inf", lambda: _layer(direction=math.inf), "direction"),
    ("msg-layer-L0-str", lambda: _layer(L0="20"), "L0"),
    ("msg-system-snr-str", lambda: AOSystem(snr="100"), "snr"),
    ("msg-system-snr-huge", lambda: AOSystem(snr=1e200), "snr"),
    ("msg-system-snr-tiny", lambda: AOSystem(snr=1e-300), "snr"),
    ("msg-system-telescope-type", lambda: AOSystem(telescope="paper"), "telescope"),
    ("msg-system-S", lambda: AOSystem(S="3+1"), "S"),
    ("msg-system-n_angles-float", lambda: AOSystem(n_angles=2.5), "n_angles"),
    ("msg-dm-cutoff-tiny", lambda: DeformableMirror(Telescope(), cutoff=1e-3), "cutoff"),
    ("msg-dm-cutoff-huge", lambda: DeformableMirror(Telescope(), cutoff=1e300), "cutoff"),
    ("msg-dm-coupling-one", lambda: DeformableMirror(Telescope(), coupling=1.0), "coupling"),
    ("msg-lags-strings", lambda: parse_lags(["1"]), "lag"),
    ("msg-lags-negative", lambda: parse_lags([0, -1]), "lags"),
    ("msg-lags-repeated", lambda: parse_lags([0, 0]), "distinct"),
    ("msg-kernel-times-kernel", lambda: SpatialKernel(0.15, 20.0) * SpatialKernel(0.15, 20.0), "multiplied by a kernel"),
    ("msg-check-finite-overflow", lambda: check_finite("x", 10**400), "x must be a finite number"),
    ("msg-estimate-sizes", lambda: estimate_sizes(0, 5, 10, 10), "n_lenslets"),
    (
        "msg-predictor-too-large",
        lambda: AOSystem(telescope=Telescope(diameter=20.0, n_lenslets=100)).predictor("ff", lags=16),
        "GB of memory",
    ),
]


@pytest.mark.parametrize("make, match", [c[1:] for c in API_MESSAGES], ids=[c[0] for c in API_MESSAGES])
def test_api_refuses_bad_input_naming_the_field(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_ok_api_numpy_scalars_are_stored_as_plain_numbers():
    t = Telescope(diameter=np.float32(3.2), n_lenslets=np.int64(16))
    assert type(t.diameter) is float and type(t.n_lenslets) is int
    assert t.pitch == pytest.approx(0.2)
    a = _atm(r0=np.float64(0.15))
    assert type(a.r0) is float


def test_ok_api_huge_cn2_normalise_without_overflow():
    a = _atm(layers=(_layer(cn2=1e308), _layer(cn2=1e308, direction=90.0)))
    np.testing.assert_allclose(a.weights, [0.5, 0.5])
    b = _atm(layers=(_layer(cn2=3e307), _layer(cn2=1e307)))
    np.testing.assert_allclose(b.weights, [0.75, 0.25])


# ------------------------------------------------------------------ TOML / config
TOML_MESSAGES = [
    ("msg-lags-strings", '[model]\nlags = ["1"]\n', "model.lags"),
    ("msg-lags-bool", "[model]\nlags = [true]\n", "model.lags"),
    ("msg-lags-float", "[model]\nlags = [1.5]\n", "model.lags"),
    ("msg-lags-and-history", "[model]\nlags = [0, 3]\nhistory = 4\n", "model.lags.*model.history"),
    ("msg-history-negative", "[model]\nhistory = -1\n", "model.history"),
    ("msg-history-huge", "[model]\nhistory = 100000\n", "model.history"),
    ("msg-snr-huge", "[wfs]\nsnr = 1e200\n", "wfs.snr"),
    ("msg-snr-tiny", "[wfs]\nsnr = 1e-300\n", "wfs.snr"),
    ("msg-snr-string", '[wfs]\nsnr = "100"\n', "wfs.snr"),
    ("msg-r0-tiny", "[atmosphere]\nr0 = 1e-200\n", "atmosphere.r0"),
    ("msg-r0-string", '[atmosphere]\nr0 = "0.15"\n', "atmosphere.r0"),
    ("msg-dt-huge", "[atmosphere]\ndt = 1e300\n", "atmosphere.dt"),
    ("msg-L0-nan", "[atmosphere]\nL0 = nan\n", "atmosphere.L0"),
    ("msg-delay-huge", "[model]\ndelay = 1e300\n", "model.delay"),
    ("msg-delay-negative", "[model]\ndelay = -1.0\n", "model.delay"),
    ("msg-cutoff-tiny", "[dm]\ncutoff = 1e-3\n", "dm.cutoff"),
    ("msg-diameter-huge", "[telescope]\ndiameter = 1e300\n", "telescope.diameter"),
    ("msg-n_lenslets-huge", "[telescope]\nn_lenslets = 1000000\n", "telescope.n_lenslets"),
    ("msg-n_angles-huge", "[model]\nn_angles = 1000000000\n", "model.n_angles"),
    ("msg-exposure-huge", "[wfs]\nexposure_time = 1e300\n", "wfs.exposure_time"),
    ("msg-wavelength-zero", "[atmosphere]\nwavelength = 0.0\n", "atmosphere.wavelength"),
    ("msg-S-zero", "[wfs]\nS = 0\n", "wfs.S"),
    (
        "msg-layer-speed-huge",
        "[[atmosphere.layers]]\ncn2 = 1.0\nspeed = 1e300\ndirection = 0.0\n",
        r"atmosphere.layers\[0\].speed",
    ),
    ("msg-layer-cn2-zero", "[[atmosphere.layers]]\ncn2 = 0.0\nspeed = 5.0\ndirection = 0.0\n", r"atmosphere.layers\[0\].cn2"),
    (
        "msg-layer-L0-string",
        '[[atmosphere.layers]]\ncn2 = 1.0\nspeed = 5.0\ndirection = 0.0\nL0 = "20"\n',
        r"atmosphere.layers\[0\].L0",
    ),
    ("msg-layer-missing-speed", "[[atmosphere.layers]]\ncn2 = 1.0\ndirection = 0.0\n", r"layers\[0\].speed"),
    ("msg-priors-string", '[model]\npriors = "ff"\n', "model.priors"),
    ("msg-speed-negative", "[model]\nspeed = -1.0\n", "model.speed"),
    ("msg-ff_layers-range", "[model]\nff_layers = [9]\n", "model.ff_layers"),
    ("msg-unknown-key", "[dm]\ncouplng = 0.3\n", "dm.couplng"),
    ("msg-not-toml", "[telescope\n", "not valid TOML"),
]


@pytest.mark.parametrize("text, match", [c[1:] for c in TOML_MESSAGES], ids=[c[0] for c in TOML_MESSAGES])
def test_toml_refuses_bad_values_naming_the_key(tmp_path, text, match):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        build_system(load_config(p))


def test_msg_config_directory_and_binary_file_are_named(tmp_path):
    with pytest.raises(ValueError, match="is a directory"):
        load_config(tmp_path)
    b = tmp_path / "binary.toml"
    b.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(ValueError, match="binary.toml.*not UTF-8"):
        load_config(b)


def test_ok_validate_config_leaves_the_callers_dicts_alone():
    layers = [{"cn2": 1, "speed": 5, "direction": 0}]
    user = {"atmosphere": {"preset": "none", "layers": layers}, "model": {"lags": [0, 2]}}
    cfg = validate_config(user)
    assert layers == [{"cn2": 1, "speed": 5, "direction": 0}] and type(layers[0]["cn2"]) is int
    assert user == {"atmosphere": {"preset": "none", "layers": layers}, "model": {"lags": [0, 2]}}
    # only the design that is used is recorded
    assert "history" not in cfg["model"] and model_settings(cfg)["lags"] == (0, 2)


def test_ok_toml_two_layers_with_cn2_near_the_float_limit(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(
        "[[atmosphere.layers]]\ncn2 = 1e308\nspeed = 5.0\ndirection = 0.0\n"
        "[[atmosphere.layers]]\ncn2 = 1e308\nspeed = 8.0\ndirection = 90.0\n"
    )
    np.testing.assert_allclose(build_system(load_config(p)).atmosphere.weights, [0.5, 0.5])


# ------------------------------------------------------------------ the CLI in-process
def _cli(argv, capsys):
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _tiny(tmp_path, extra: str = "", name: str = "tiny.toml") -> Path:
    p = tmp_path / name
    p.write_text(TINY + extra)
    return p


CLI_CASES = [
    ("msg-run-lags-strings", lambda d: ["run", _tiny(d, 'lags = ["1"]\n'), "--out", d / "o"], "model.lags"),
    ("msg-run-out-is-file", lambda d: ["run", _tiny(d), "--out", _file(d)], "--out"),
    ("msg-run-out-under-file", lambda d: ["run", _tiny(d), "--out", _file(d) / "sub"], "--out"),
    ("msg-demo-out-is-file", lambda d: ["demo", "--quick", "--out", _file(d)], "--out"),
    ("msg-reproduce-out-is-file", lambda d: ["reproduce", "variance", "--quick", "--out", _file(d)], "--out"),
    ("msg-reproduce-out-under-file", lambda d: ["reproduce", "greedy", "--quick", "--out", _file(d) / "x"], "--out"),
    ("msg-run-config-directory", lambda d: ["run", d, "--out", d / "o"], "is a directory"),
    ("msg-run-config-binary", lambda d: ["run", _binary(d), "--out", d / "o"], "bin.toml"),
    ("msg-run-config-missing", lambda d: ["run", d / "missing.toml", "--out", d / "o"], "missing.toml"),
    ("msg-run-snr-huge", lambda d: ["run", _tiny(d, "[wfs]\nsnr = 1e200\n"), "--out", d / "o"], "wfs.snr"),
    ("msg-run-snr-tiny", lambda d: ["run", _tiny(d, "[wfs]\nsnr = 1e-300\n"), "--out", d / "o"], "wfs.snr"),
    ("msg-run-r0-tiny", lambda d: ["run", _tiny(d, "[atmosphere]\nr0 = 1e-200\n"), "--out", d / "o"], "atmosphere.r0"),
    ("msg-run-cutoff", lambda d: ["run", _tiny(d, "[dm]\ncutoff = 1e-3\n"), "--out", d / "o"], "dm.cutoff"),
    (
        "msg-run-obstruction",
        lambda d: ["run", _write(d, "obs.toml", "[telescope]\nobstruction = 0.99\n"), "--out", d / "o"],
        "no valid lenslet",
    ),
    ("msg-validate-out-under-file", lambda d: ["validate", "hcipy", "--quick", "--out", _file(d) / "v"], "--out"),
    ("msg-simulate-out-under-file", lambda d: ["simulate", _tiny(d), "--frames", "4", "--out", _file(d) / "t.h5"], "--out"),
    ("msg-fit-missing-telemetry", lambda d: ["fit", d / "missing.h5", "--out", d / "f"], "missing.h5"),
    ("msg-fit-not-hdf5", lambda d: ["fit", _write(d, "t.h5", "text"), "--out", d / "f"], "not an HDF5 file"),
    (
        "msg-run-too-large",
        lambda d: [
            "run",
            _write(d, "big.toml", "[telescope]\nn_lenslets = 100\ndiameter = 20.0\n[model]\nhistory = 16\n"),
            "--out",
            d / "o",
        ],
        "memory",
    ),
    (
        "msg-run-S-40x40-64",
        lambda d: [
            "run",
            _write(d, "s64.toml", "[telescope]\nn_lenslets = 40\ndiameter = 8.0\n[wfs]\nS = 64\n"),
            "--out",
            d / "o",
        ],
        "memory",
    ),
]


def _file(d: Path) -> Path:
    f = d / "a_file"
    f.write_text("not a folder\n")
    return f


def _binary(d: Path) -> Path:
    f = d / "bin.toml"
    f.write_bytes(bytes(range(128, 256)))
    return f


def _write(d: Path, name: str, text: str) -> Path:
    p = d / name
    p.write_text(text)
    return p


@pytest.fixture
def eight_gb(monkeypatch):
    """Pretend 8 GB is available, so that "too large" does not depend on the machine."""
    import stgpao.resources

    monkeypatch.setattr(stgpao.resources, "available_memory", lambda: 8 * 10**9)


@pytest.mark.parametrize("argv, match", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, eight_gb, argv, match):
    rc, out, err = _cli(argv(tmp_path), capsys)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stgpao: error: "), err
    assert match in lines[0]
    assert "Traceback" not in err


def test_msg_cli_memory_refusal_gives_estimate_available_and_advice(tmp_path, capsys, eight_gb):
    cfg = _write(tmp_path, "big.toml", "[telescope]\nn_lenslets = 100\ndiameter = 20.0\n[model]\nhistory = 16\n")
    rc, _, err = _cli(["run", cfg, "--out", tmp_path / "o"], capsys)
    assert rc == 2
    assert "GB of memory at its peak" in err and "is available" in err and "--force" in err and "fewer past frames" in err
    assert not (tmp_path / "o").exists()  # refused before the folder is touched


def test_ok_cli_dry_run_prints_sizes_and_writes_nothing(tmp_path, capsys):
    cfg = _write(tmp_path, "big.toml", "[telescope]\nn_lenslets = 100\ndiameter = 20.0\n[model]\nhistory = 16\n")
    rc, out, _ = _cli(["run", cfg, "--out", tmp_path / "o", "--dry-run"], capsys)
    assert rc == 0 and not (tmp_path / "o").exists()
    assert "slopes 2pM" in out and "estimated peak memory" in out and "estimated time" in out
    est = estimate_prediction(load_config(cfg))
    # 2pM slopes: the data covariances are (2pM)² float64, of the GP predictors and of the one-frame S-GP baseline
    assert est.n_data == 2 * 16 * est.n_lenslets
    assert est.parts["data covariance C_WW (2pM)^2 float64"] == 8 * est.n_data**2 + 8 * (2 * est.n_lenslets) ** 2
    with pytest.raises(ValueError, match="memory"):
        check_memory(est, available=10**9)
    check_memory(est, force=True, available=10**9)  # --force


def test_ok_cli_demo_quick_says_what_it_runs(tmp_path, capsys):
    rc, out, _ = _cli(["demo", "--quick", "--dry-run"], capsys)
    assert rc == 0
    rc, out, _ = _cli(["run", _tiny(tmp_path), "--out", tmp_path / "o", "--no-progress"], capsys)
    assert rc == 0
    from stgpao.cli import system_words

    assert "reduced" in system_words(validate_config({"telescope": {"n_lenslets": 8, "diameter": 1.6}}))
    assert "8x8" in system_words(validate_config({"telescope": {"n_lenslets": 8, "diameter": 1.6}}))
    assert "paper" in system_words(validate_config({}))


# ------------------------------------------------------------------ output folders
def test_ok_rerun_into_a_used_folder(tmp_path, capsys):
    cfg, out = _tiny(tmp_path), tmp_path / "o"
    assert _cli(["run", cfg, "--out", out, "--no-progress", "--fits"], capsys)[0] == 0
    first = read_manifest(out)
    assert first["status"] == "complete" and verify_manifest(out) == []
    names = {e["path"] for e in first["files"]}
    assert {"results.h5", "summary.json", "reconstructor_dm_ff.fits"} <= names
    # a second run into the same folder is refused, naming --overwrite ...
    rc, _, err = _cli(["run", cfg, "--out", out, "--no-progress"], capsys)
    assert rc == 2 and "--overwrite" in err and first["run_id"] in err
    # ... and with --overwrite the first run's files are gone (no stale FITS reconstructor beside new results)
    assert _cli(["run", cfg, "--out", out, "--no-progress", "--overwrite"], capsys)[0] == 0
    second = read_manifest(out)
    assert second["run_id"] != first["run_id"] and verify_manifest(out) == []
    assert not list(out.glob("*.fits"))
    assert {p.name for p in out.iterdir()} == {e["path"] for e in second["files"]} | {MANIFEST}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run_id"] == second["run_id"]


def test_msg_folder_with_foreign_files_is_refused_even_with_overwrite(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    for extra in ([], ["--overwrite"]):
        rc, _, err = _cli(["run", _tiny(tmp_path), "--out", out, "--no-progress", *extra], capsys)
        assert rc == 2 and "notes.txt" in err
    assert (out / "notes.txt").read_text() == "mine\n"


def test_ok_manifest_checksums_detect_a_changed_file(tmp_path):
    with run_folder(tmp_path / "o", {"a": 1}) as m:
        (tmp_path / "o" / "x.txt").write_text("x")
    assert m["status"] == "complete" and verify_manifest(tmp_path / "o") == []
    (tmp_path / "o" / "x.txt").write_text("y")
    assert verify_manifest(tmp_path / "o") == ["x.txt: checksum differs"]


def test_ok_failed_run_is_recorded_and_its_temporaries_removed(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(RuntimeError):
        with run_folder(out, {}):
            (out / "part.json").write_text("{}")
            (out / ".results.h5.abcd1234.h5").write_bytes(b"half")  # as atomic_path names it
            raise RuntimeError("boom")
    m = read_manifest(out)
    assert m["status"] == "failed" and "boom" in m["error"] and not stale_temporaries(out)
    with pytest.raises(ValueError, match="overwrite"):
        with run_folder(out, {}):
            pass
    with run_folder(out, {}, overwrite=True):
        pass
    assert not (out / "part.json").exists() and read_manifest(out)["status"] == "complete"


_KILL_CHILD = textwrap.dedent(
    """
    import sys, time
    from stgpao.files import atomic_path, run_folder
    out = sys.argv[1]
    with run_folder(out, {"case": "kill -9"}):
        with atomic_path(out + "/results.h5") as tmp:
            tmp.write_bytes(b"x" * 100000)
            print("writing", flush=True)
            time.sleep(60)
    """
)


def _kill_during_write(out: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    child = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(out)], stdout=subprocess.PIPE, env=env, text=True)
    try:
        assert child.stdout.readline().strip() == "writing"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL


def test_ok_kill_9_during_a_write_then_rerun(tmp_path, capsys):
    out = tmp_path / "o"
    _kill_during_write(out)
    temps = stale_temporaries(out)
    assert len(temps) == 1 and temps[0].name.startswith(".results.h5.")
    assert not (out / "results.h5").exists() and read_manifest(out)["status"] == "running"
    # the killed run's folder is refused without --overwrite, naming it; its temporaries are cleaned anyway
    rc, _, err = _cli(["run", _tiny(tmp_path), "--out", out, "--no-progress"], capsys)
    assert rc == 2 and "'running'" in err and not stale_temporaries(out)
    assert _cli(["run", _tiny(tmp_path), "--out", out, "--no-progress", "--overwrite"], capsys)[0] == 0
    assert verify_manifest(out) == [] and not stale_temporaries(out)


def test_ok_atomic_temporaries_are_recognised_by_their_prefix(tmp_path):
    (tmp_path / ".bashrc").write_text("")
    (tmp_path / ".notes.txt").write_text("")
    with pytest.raises(KeyError):
        with atomic_path(tmp_path / "summary.json") as tmp:
            assert stale_temporaries(tmp_path) == [tmp]
            raise KeyError("interrupted")
    assert stale_temporaries(tmp_path) == [] and not (tmp_path / "summary.json").exists()


# ------------------------------------------------------------------ subprocess: no traceback
def _stgpao(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    return subprocess.run(
        [sys.executable, "-m", "stgpao.cli", *argv], capture_output=True, text=True, cwd=cwd, env=env, timeout=120
    )


def test_msg_subprocess_no_traceback_unless_debug(tmp_path):
    _write(tmp_path, "bad.toml", '[model]\nlags = ["1"]\n')
    r = _stgpao("run", "bad.toml", "--out", "o", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
    assert "model.lags" in r.stderr
    r = _stgpao("--debug", "run", "bad.toml", "--out", "o", cwd=tmp_path)
    assert r.returncode == 1 and "Traceback" in r.stderr and "model.lags" in r.stderr


def test_msg_subprocess_out_is_a_file(tmp_path):
    _file(tmp_path)
    r = _stgpao("demo", "--quick", "--out", "a_file", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "--out" in r.stderr


# ------------------------------------------------------------------ memory estimate vs measurement
def _benchmark_points():
    pts = []
    for name, key in (("scaling_N", "N_sweep"), ("scaling_p", "p_sweep")):
        data = json.loads((ROOT / "benchmarks" / "results" / f"{name}.json").read_text())
        pts += [(q["n_lenslets"], q["p"], q["n_actuators"], q["n_nodes"], q["peak_gb"]) for q in data["results"][key]["points"]]
    data = json.loads((ROOT / "benchmarks" / "results" / "xao40_p16.json").read_text())["results"]["p16"]
    pts.append((data["n_lenslets"], 16, data["n_actuators"], data["n_nodes"], data["peak_gb"]))
    return pts


def test_ok_memory_estimate_within_20_percent_of_the_measured_benchmark_peaks():
    pts = _benchmark_points()
    assert len(pts) >= 20
    for M, p, a, m, peak_gb in pts:
        est = estimate_sizes(M, p, a, m).peak_bytes / 1e9
        assert 0.8 <= est / peak_gb <= 1.2, (M, p, est, peak_gb)


def test_ok_memory_estimate_grows_as_the_square_of_the_slopes():
    a = estimate_sizes(1000, 8, 1000, 10000)
    b = estimate_sizes(1000, 16, 1000, 10000)
    ca, cb = (e.parts["data covariance C_WW (2pM)^2 float64"] for e in (a, b))
    assert cb == 4 * ca and b.peak_bytes > 3 * (a.peak_bytes - a.parts["interpreter and libraries"])


# ------------------------------------------------------------------ L0 -> inf: the Kolmogorov limit
def test_ok_structure_function_tends_to_kolmogorov_as_L0_grows():
    from stgpao.atmosphere import KOLMOGOROV_CONSTANT, structure_function

    assert KOLMOGOROV_CONSTANT == pytest.approx(6.88, abs=0.005)  # Fried's 6.88
    r = np.array([0.01, 0.2, 3.2])
    kol = structure_function(r, 0.15, math.inf)
    np.testing.assert_allclose(kol, 6.88 * (r / 0.15) ** (5 / 3), rtol=1e-3)
    dev = [1 - structure_function(r, 0.15, L0) / kol for L0 in (1e4, 1e6, 1e8)]
    # the von Karman correction falls as (r/L0)^(1/3): a factor 100^(1/3) = 4.64 per step of 100 in L0
    for a, b in zip(dev, dev[1:]):
        assert np.all(b > 0) and np.all(a / b == pytest.approx(100 ** (1 / 3), rel=0.05))


@pytest.mark.parametrize("L0", [20.0, 1e4, 1e8, math.inf], ids=["ok-L0-20", "ok-L0-1e4", "ok-L0-1e8", "ok-L0-inf"])
def test_ok_relative_kernels_are_finite_and_match_the_direct_form_where_it_is_accurate(L0):
    from stgpao.kernels import FrozenFlowKernel, WindAveragedKernel

    layers = (_layer(L0=L0), _layer(cn2=0.5, speed=12.0, direction=100.0))
    atm = _atm(L0=L0, layers=layers)
    for k in (
        FrozenFlowKernel.from_atmosphere(atm),
        WindAveragedKernel.from_atmosphere(atm, n_angles=8),
        SpatialKernel(0.15, L0),
    ):
        assert k.relative_lattice(0.1, 12, 0.0)[12, 12] == 0.0
        rel = k.relative_lattice(0.1, 12, 0.004)
        assert np.all(np.isfinite(rel)) and np.all(rel <= 0.0)  # c(r) <= c(0)
        if L0 == 20.0:
            direct = k.lattice(0.1, 12, 0.004) - k.variance
            np.testing.assert_allclose(rel, direct, rtol=1e-12, atol=1e-12 * k.variance)


def test_msg_kolmogorov_has_no_finite_covariance():
    from stgpao.atmosphere import von_karman_covariance

    assert _atm(L0=math.inf).L0 == math.inf
    with pytest.raises(ValueError, match="L0 = inf"):
        von_karman_covariance(0.0, 0.15, math.inf)
    with pytest.raises(ValueError, match="L0"):
        _atm(L0=-math.inf)


def test_ok_reproduce_writes_the_hdf5_before_the_json(tmp_path, monkeypatch):
    from stgpao.experiments import reproduce

    monkeypatch.setitem(reproduce.EXPERIMENTS, "fake", lambda out, **kw: ({"setup": {}}, {"x": np.arange(3.0)}))
    monkeypatch.setitem(reproduce.DATASETS, "fake/x", ("1", "(3,) a test array"))  # every dataset is described

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # the process is stopped between the two writes

    monkeypatch.setattr(reproduce, "write_json", killed)
    with pytest.raises(KeyboardInterrupt):
        reproduce.run("fake", tmp_path / "o", quick=True, progress=False)
    assert (tmp_path / "o" / "results.h5").exists() and not (tmp_path / "o" / "results.json").exists()
    assert read_manifest(tmp_path / "o")["status"] == "failed"


@pytest.mark.parametrize(
    "exc, rc, text",
    [
        (MemoryError("Unable to allocate 453. GiB"), 2, "out of memory"),
        (OverflowError("(34, 'Numerical result out of range')"), 2, "too extreme"),
        (ZeroDivisionError("float division by zero"), 2, "too extreme"),
        (PermissionError(13, "Permission denied", "/root/x"), 2, "Permission denied"),
        (RuntimeError("a bug"), 1, "internal error"),
    ],
    ids=["msg-memory-error", "msg-overflow", "msg-zero-division", "msg-permission", "msg-internal-error"],
)
def test_cli_other_error_classes_are_one_line(tmp_path, capsys, monkeypatch, exc, rc, text):
    import stgpao.experiments.prediction as prediction

    def boom(*args, **kwargs):
        raise exc

    monkeypatch.setattr(prediction, "run_prediction", boom)
    got, _, err = _cli(["run", _tiny(tmp_path), "--out", tmp_path / "o"], capsys)
    assert got == rc and len(err.strip().splitlines()) == 1 and text in err and "Traceback" not in err
    with pytest.raises(type(exc)):
        main(["--debug", "run", str(_tiny(tmp_path)), "--out", str(tmp_path / "o")])


# ------------------------------------------------------------------ L0 -> inf through the predictors
def _tiny_system(L0: float) -> AOSystem:
    layers = (_layer(cn2=0.7, speed=8.3, direction=31.0), _layer(cn2=0.3, speed=17.0, direction=200.0))
    return AOSystem(
        telescope=Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4),
        atmosphere=_atm(L0=L0, layers=layers),
        S=4,
        snr=100.0,
        n_angles=8,
    )


@pytest.fixture(scope="module")
def l0_sweep():
    out = {}
    for L0 in (20.0, 1e4, 1e6, 1e8, math.inf):
        p = _tiny_system(L0).predictor("ff", lags=2, delay=2.0)
        out[L0] = (p.prior_covariance_dm, p.posterior_variance_dm)
    return out


@pytest.mark.parametrize("L0", [1e4, 1e6, 1e8, math.inf], ids=["ok-L0-1e4", "ok-L0-1e6", "ok-L0-1e8", "ok-L0-inf"])
def test_ok_dm_prior_stays_positive_semidefinite_as_L0_grows(l0_sweep, L0):
    C, var = l0_sweep[L0]
    w = np.linalg.eigvalsh(C)
    assert w.min() >= -1e-9 * w.max(), (w.min(), w.max())
    assert np.all(np.isfinite(var)) and np.all(var > 0)


def test_ok_predictions_converge_smoothly_to_the_kolmogorov_limit(l0_sweep):
    kol = l0_sweep[math.inf][1]
    dev = [np.max(np.abs(l0_sweep[L0][1] / kol - 1)) for L0 in (1e4, 1e6, 1e8)]
    assert dev[0] > dev[1] > dev[2] and dev[2] < 0.01
    # the von Karman correction of the piston-free statistics falls as L0^(-1/3): 100^(1/3) = 4.6 per step
    for a, b in zip(dev, dev[1:]):
        assert 3.0 < a / b < 6.5, dev
    # and the outer scale matters at 20 m: the 20 m posterior is not the Kolmogorov one
    assert np.max(np.abs(l0_sweep[20.0][1] / kol - 1)) > 5 * dev[0]


def test_msg_predictor_is_immutable():
    p = _tiny_system(20.0).predictor("ff", lags=2, delay=2.0)
    before = p.posterior_variance_dm.copy()
    for name, value in (("delay", 3.0), ("noise_variance", 1.0), ("lags", (0, 1, 2))):
        with pytest.raises(AttributeError, match=f"Predictor.{name} cannot be changed"):
            setattr(p, name, value)
    np.testing.assert_array_equal(p.posterior_variance_dm, before)
    # a new predictor at another delay predicts worse (further ahead), as it should
    q = _tiny_system(20.0).predictor("ff", lags=2, delay=3.0)
    assert np.mean(q.posterior_variance_dm) > np.mean(before)


def test_ok_predict_accepts_a_batch_and_keeps_its_reconstructor(rng, monkeypatch):
    p = _tiny_system(20.0).predictor("ff", lags=2, delay=2.0)
    W = rng.standard_normal((7, p.n_data))
    R = p.reconstructor_dm()
    calls = []
    solve = p.factor.solve_upper
    monkeypatch.setattr(p.factor, "solve_upper", lambda b: calls.append(1) or solve(b))
    batch = p.predict(W)
    np.testing.assert_allclose(batch, W @ R.T, rtol=1e-12, atol=1e-12 * np.abs(W @ R.T).max())
    np.testing.assert_allclose(p.predict(W[3]), batch[3], rtol=1e-12)
    assert len(calls) == 1  # solved once, then reused
    with pytest.raises(ValueError, match="finite"):
        p.predict(np.full(p.n_data, np.nan))
    with pytest.raises(ValueError, match="2pM"):
        p.predict(W[:, :-1])


def test_msg_predictor_delay_extreme():
    with pytest.raises(ValueError, match="delay"):
        _tiny_system(20.0).predictor("ff", lags=2, delay=1e300)
    with pytest.raises(ValueError, match="delay"):
        _tiny_system(20.0).predictor("waff", lags=2, delay=1e300)


@pytest.mark.parametrize(
    "snr", [1e200, 1e-300, "100"], ids=["msg-predictor-snr-huge", "msg-predictor-snr-tiny", "msg-predictor-snr-str"]
)
def test_msg_predictor_snr_extremes(snr):
    from stgpao.posterior import Predictor
    from stgpao.wfs import ShackHartmann
    from stgpao.kernels import FrozenFlowKernel

    tel = Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4)
    with pytest.raises(ValueError, match="snr"):
        Predictor(ShackHartmann(tel, 4), FrozenFlowKernel.from_atmosphere(paper_atmosphere()), lags=2, snr=snr)


# ------------------------------------------------------------------ telemetry file against config, banks, run folders
def _tiny_cfg(**sections) -> dict:
    """TINY as a validated configuration with ``sections`` merged in (an open-loop telemetry system)."""
    import tomllib

    user = tomllib.loads(TINY)
    user["atmosphere"] = {"preset": "none", "layers": [{"cn2": 1.0, "speed": 5.0, "direction": 30.0}]}
    for sec, kv in sections.items():
        user.setdefault(sec, {}).update(kv)
    return validate_config(user)


@pytest.fixture(scope="module")
def tiny_telemetry(tmp_path_factory):
    """A 300-frame open-loop telemetry file of the TINY system (with truth)."""
    from stgpao.telemetry import simulate_telemetry, write_telemetry

    d = tmp_path_factory.mktemp("tel")
    return write_telemetry(d / "tel.h5", simulate_telemetry(_tiny_cfg(), 300, seed=3, progress=False))


def _toml(d: Path, cfg: dict, name: str = "c.toml") -> Path:
    from stgpao.config import dumps_toml

    p = d / name
    p.write_text(dumps_toml(cfg))
    return p


EVALUATE_MISMATCH = [
    ("msg-evaluate-diameter", {"telescope": {"diameter": 1.0}}, "telescope.diameter"),
    ("msg-evaluate-obstruction", {"telescope": {"obstruction": 0.1}}, "telescope.obstruction"),
    ("msg-evaluate-n_lenslets", {"telescope": {"n_lenslets": 5}}, "telescope.n_lenslets"),
    ("msg-evaluate-threshold", {"telescope": {"illumination_threshold": 0.9}}, "telescope.illumination_threshold"),
    ("msg-evaluate-wfs-S", {"wfs": {"S": 2}}, "wfs.S.*--allow-model-mismatch"),
    ("msg-evaluate-wfs-model", {"wfs": {"model": "lit"}}, "wfs.model"),
    ("msg-evaluate-wfs-gain", {"wfs": {"gain": 0.8}}, "wfs.gain"),
    ("msg-evaluate-wfs-exposure", {"wfs": {"exposure_time": 0.001}}, "wfs.exposure_time"),
    ("msg-evaluate-dm-coupling", {"dm": {"coupling": 0.3}}, "dm.coupling"),
    ("msg-evaluate-dm-cutoff", {"dm": {"cutoff": 3.0}}, "dm.cutoff"),
    ("msg-evaluate-dm-pitch", {"dm": {"pitch": 0.25}}, "dm.pitch"),
    ("msg-evaluate-dm-shift", {"dm": {"shift_x": 0.01}}, "dm.shift_x"),
    ("msg-evaluate-dm-rotation", {"dm": {"rotation": 2.0}}, "dm.rotation"),
    ("msg-evaluate-dt", {"atmosphere": {"dt": 0.003}}, "dt"),
]


@pytest.mark.parametrize("change, match", [c[1:] for c in EVALUATE_MISMATCH], ids=[c[0] for c in EVALUATE_MISMATCH])
def test_evaluate_refuses_a_config_of_another_system(tmp_path, capsys, tiny_telemetry, change, match):
    cfg = _tiny_cfg(**change)
    rc, out, err = _cli(
        ["evaluate", tiny_telemetry, "--config", _toml(tmp_path, cfg), "--out", tmp_path / "ev", "--no-progress"], capsys
    )
    assert rc == 2 and err.count("\n") == 1 and err.startswith("stgpao: error:")
    import re

    assert re.search(match, err), err
    assert not (tmp_path / "ev").exists()


def test_ok_evaluate_allow_model_mismatch_records_the_fields(tmp_path, capsys, tiny_telemetry):
    cfg = _tiny_cfg(wfs={"S": 2})
    rc, _, err = _cli(
        [
            "evaluate",
            tiny_telemetry,
            "--config",
            _toml(tmp_path, cfg),
            "--out",
            tmp_path / "ev",
            "--no-progress",
            "--allow-model-mismatch",
        ],
        capsys,
    )
    assert rc == 0, err
    rec = json.loads((tmp_path / "ev" / "evaluate.json").read_text())
    assert "wfs.S" in rec["settings"]["model_mismatch"]
    assert "telescope.diameter" not in rec["settings"]["model_mismatch"]


def test_msg_evaluate_allow_model_mismatch_does_not_allow_another_telescope(tmp_path, capsys, tiny_telemetry):
    cfg = _tiny_cfg(wfs={"S": 2}, telescope={"diameter": 1.0})
    rc, _, err = _cli(
        [
            "evaluate",
            tiny_telemetry,
            "--config",
            _toml(tmp_path, cfg),
            "--out",
            tmp_path / "ev",
            "--no-progress",
            "--allow-model-mismatch",
        ],
        capsys,
    )
    assert rc == 2 and "telescope.diameter" in err and err.count("\n") == 1
    assert not (tmp_path / "ev").exists()


def test_ok_evaluate_same_system_records_no_mismatch(tmp_path, capsys, tiny_telemetry):
    rc, _, err = _cli(
        ["evaluate", tiny_telemetry, "--config", _toml(tmp_path, _tiny_cfg()), "--out", tmp_path / "ev", "--no-progress"], capsys
    )
    assert rc == 0, err
    assert json.loads((tmp_path / "ev" / "evaluate.json").read_text())["settings"]["model_mismatch"] == []


def test_ok_system_differences_lists_each_changed_field():
    import dataclasses

    from stgpao.system_match import system_differences

    a = build_system(_tiny_cfg())
    b = dataclasses.replace(a, coupling=0.3, wfs_gain=0.9)
    assert [f for f, *_ in system_differences(a, b)] == ["wfs.gain", "dm.coupling"]
    assert system_differences(a, a) == []


# ------------------------------------------------------------------ banks: checksums, shapes, size, scheduler, select
@pytest.fixture
def tiny_bank(tmp_path):
    """A 2-entry bank of the TINY system built in this process; returns (config, grid, folder)."""
    from stgpao.bank import build_bank, parse_grid

    cfg = _tiny_cfg()
    grid = parse_grid({"r0": [0.1, 0.2]})
    out = tmp_path / "bank"
    rep = build_bank(cfg, grid, out, workers=0, blas_threads=1, progress=False)
    assert rep.computed == 2
    return cfg, grid, out


def _corrupt(path: Path, how: str) -> None:
    import h5py

    if how == "truncate":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif how == "delete":
        path.unlink()
    else:
        with h5py.File(path, "r+") as f:
            ds = f["reconstructor_dm/ff"]
            if how == "3x3":
                del f["reconstructor_dm/ff"]
                f["reconstructor_dm/ff"] = np.zeros((3, 3), dtype=np.float32)
            elif how == "1e30":
                ds[...] = np.float32(1e30)
            elif how == "nan":
                ds[0, 0] = np.nan


CORRUPTIONS = ["3x3", "1e30", "nan", "truncate", "delete"]


@pytest.mark.parametrize("how", CORRUPTIONS, ids=[f"msg-bank-entry-{h}" for h in CORRUPTIONS])
def test_bank_entry_edited_or_gone_is_refused_on_read(tiny_bank, how):
    from stgpao.bank import Bank

    _, _, out = tiny_bank
    bank = Bank(out)
    entry = bank.nearest({"r0": 0.1})
    _corrupt(entry.path, how)
    with pytest.raises(ValueError, match="bank entry"):
        Bank(out).nearest({"r0": 0.1}).reconstructor("ff")


@pytest.mark.parametrize("how", CORRUPTIONS, ids=[f"ok-bank-resume-recomputes-{h}" for h in CORRUPTIONS])
def test_ok_bank_resume_recomputes_an_edited_entry(tiny_bank, how):
    from stgpao.bank import Bank, build_bank

    cfg, grid, out = tiny_bank
    before = Bank(out).nearest({"r0": 0.1}).reconstructor("ff")
    other = Bank(out).nearest({"r0": 0.2}).path.read_bytes()
    _corrupt(Bank(out).nearest({"r0": 0.1}).path, how)
    rep = build_bank(cfg, grid, out, workers=0, blas_threads=1, progress=False)
    assert (rep.computed, rep.skipped) == (1, 1)
    after = Bank(out).nearest({"r0": 0.1}).reconstructor("ff")
    np.testing.assert_array_equal(after, before)
    assert Bank(out).nearest({"r0": 0.2}).path.read_bytes() == other  # the intact entry is not rewritten


def test_ok_bank_index_records_checksum_shape_and_dtype(tiny_bank):
    import hashlib

    _, _, out = tiny_bank
    index = json.loads((out / "index.json").read_text())
    for e in index["entries"]:
        rec = e["record"]
        assert rec["sha256"] == hashlib.sha256((out / e["file"]).read_bytes()).hexdigest()
        assert rec["arrays"]["reconstructor_dm/ff"]["dtype"] == "float32"
        n_act = build_system(_tiny_cfg()).dm.n_actuators
        assert rec["arrays"]["reconstructor_dm/ff"]["shape"][0] == n_act


def test_msg_cli_bank_grid_of_a_million_points_needs_force(tmp_path, capsys):
    vals = lambda a, b: "[" + ", ".join(f"{a + (b - a) * i / 99:.6g}" for i in range(100)) + "]"  # noqa: E731
    grid = _write(
        tmp_path, "grid.toml", f"[grid]\nr0 = {vals(0.05, 0.3)}\nsnr = {vals(5, 500)}\nspeed_scale = {vals(0.5, 2.0)}\n"
    )
    rc, _, err = _cli(
        ["bank", _toml(tmp_path, _tiny_cfg()), "--grid", grid, "--out", tmp_path / "b", "--workers", "0", "--no-progress"], capsys
    )
    assert rc == 2 and "1000000 points" in err and "--force" in err and err.count("\n") == 1
    assert not (tmp_path / "b").exists()


def test_msg_cli_bank_unreachable_scheduler_writes_nothing(tmp_path, capsys):
    grid = _write(tmp_path, "grid.toml", "[grid]\nr0 = [0.1, 0.2]\n")
    rc, _, err = _cli(
        [
            "bank",
            _toml(tmp_path, _tiny_cfg()),
            "--grid",
            grid,
            "--out",
            tmp_path / "b",
            "--scheduler",
            "tcp://127.0.0.1:1",
            "--no-progress",
        ],
        capsys,
    )
    assert rc == 2 and "--scheduler" in err and err.count("\n") == 1
    assert not (tmp_path / "b").exists()


def _fit_record(**kw) -> dict:
    base = {
        "layers": [{"cn2_fraction": 1.0, "speed_ms": 5.0, "direction_deg": 30.0}],
        "r0_m": 0.15,
        "wavelength_m": 500e-9,
        "L0_m": 20.0,
        "noise_variance_rad2_per_m2": 0.01,
        "dt_s": 0.002,
    }
    return base | kw


BANK_SELECT_FITS = [
    ("msg-bank-select-noise-zero", {"noise_variance_rad2_per_m2": 0.0}, "noise_variance_rad2_per_m2"),
    ("msg-bank-select-noise-negative", {"noise_variance_rad2_per_m2": -1.0}, "noise_variance_rad2_per_m2"),
    ("msg-bank-select-r0-zero", {"r0_m": 0.0}, "r0_m"),
    ("msg-bank-select-wavelength-str", {"wavelength_m": "500e-9"}, "wavelength_m"),
    ("msg-bank-select-layers-not-list", {"layers": 3}, "layers"),
]


@pytest.mark.parametrize("change, match", [c[1:] for c in BANK_SELECT_FITS], ids=[c[0] for c in BANK_SELECT_FITS])
def test_cli_bank_select_refuses_a_bad_fit_record(tmp_path, capsys, change, match):
    from stgpao.bank import BankGrid
    from stgpao.files import write_json

    grid = BankGrid({"r0": (0.1, 0.2), "snr": (10.0, 100.0)})  # the noise enters through the snr axis
    write_json(tmp_path / "bank.json", {"format": "stgpao-bank", "version": "0", "config": _tiny_cfg(), "grid": grid.to_dict()})
    write_json(tmp_path / "index.json", {"entries": []})
    (tmp_path / "fit.json").write_text(json.dumps(_fit_record(**change)))
    rc, so, err = _cli(["bank-select", tmp_path, "--fit", tmp_path / "fit.json"], capsys)
    assert rc == 2 and match in err and err.count("\n") == 1 and so == ""


def test_msg_cli_bank_select_fit_of_another_telescope(tiny_bank, tmp_path, capsys):
    cfg, _, out = tiny_bank
    fitdir = tmp_path / "fit"
    fitdir.mkdir()
    (fitdir / "fit.json").write_text(json.dumps(_fit_record()))
    _toml(fitdir, _tiny_cfg(telescope={"diameter": 1.6}), "fitted.toml")
    rc, so, err = _cli(["bank-select", out, "--fit", fitdir / "fit.json", "--out", tmp_path / "sel.json"], capsys)
    assert rc == 2 and "telescope.diameter" in err and err.count("\n") == 1 and so == ""
    assert not (tmp_path / "sel.json").exists()


def test_ok_cli_bank_select_fit_of_the_same_system(tiny_bank, tmp_path, capsys):
    cfg, _, out = tiny_bank
    fitdir = tmp_path / "fit"
    fitdir.mkdir()
    (fitdir / "fit.json").write_text(json.dumps(_fit_record(r0_m=0.19)))
    _toml(fitdir, _tiny_cfg(), "fitted.toml")
    rc, so, err = _cli(["bank-select", out, "--fit", fitdir / "fit.json"], capsys)
    assert rc == 0, err
    assert "r0" in so and "0.2" in so  # nearest in log r0: 0.19 is nearer 0.2 than 0.1


def test_msg_cli_bank_select_entry_file_gone_prints_no_entry(tiny_bank, tmp_path, capsys):
    from stgpao.bank import Bank

    _, _, out = tiny_bank
    Bank(out).nearest({"r0": 0.2}).path.unlink()
    (tmp_path / "fit.json").write_text(json.dumps(_fit_record(r0_m=0.19)))
    rc, so, err = _cli(["bank-select", out, "--fit", tmp_path / "fit.json"], capsys)
    assert rc == 2 and "is missing" in err and so == "" and err.count("\n") == 1


# ------------------------------------------------------------------ run folders after a failure
def test_ok_failed_run_without_results_releases_the_folder_it_created(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(ValueError):
        with run_folder(out, {}):
            raise ValueError("bad input")
    assert not out.exists()
    with run_folder(out, {}):
        (out / "r.json").write_text("{}")
    assert read_manifest(out)["status"] == "complete"


def test_ok_failed_run_without_results_leaves_an_existing_folder_reusable(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    with pytest.raises(ValueError):
        with run_folder(out, {}):
            raise ValueError("bad input")
    assert out.is_dir() and not (out / MANIFEST).exists()
    with run_folder(out, {}):
        pass


def test_ok_an_old_failed_manifest_without_files_does_not_block(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / MANIFEST).write_text(json.dumps({"run_id": "x", "status": "failed", "start_utc": "2026-01-01T00:00:00+00:00"}))
    with run_folder(out, {}):
        pass
    assert read_manifest(out)["status"] == "complete"


def test_ok_cli_run_after_an_input_error_reruns_without_overwrite(tmp_path, capsys, monkeypatch):
    import stgpao.experiments.prediction as prediction

    def boom(*a, **k):
        raise ValueError("config key 'model.x': bad")

    out = tmp_path / "o"
    with monkeypatch.context() as m:
        m.setattr(prediction, "_run", boom)
        rc, _, err = _cli(["run", _tiny(tmp_path), "--out", out, "--no-progress"], capsys)
    assert rc == 2 and err.count("\n") == 1 and not out.exists()
    assert _cli(["run", _tiny(tmp_path), "--out", out, "--no-progress"], capsys)[0] == 0


@pytest.mark.parametrize("kind", ["folder", "file"], ids=["msg-out-parent-read-only-folder", "msg-out-parent-read-only-file"])
def test_msg_read_only_out_parent_is_found_up_front(tmp_path, monkeypatch, kind):
    from stgpao.files import check_output_file, check_output_folder

    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p) == ro else real(p, mode, **k))
    check = check_output_folder if kind == "folder" else check_output_file
    with pytest.raises(ValueError, match="not writable"):
        check(ro / "sub" / "out")


def test_msg_cli_run_read_only_out_parent_writes_nothing(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p) == ro else real(p, mode, **k))
    rc, _, err = _cli(["run", _tiny(tmp_path), "--out", ro / "o", "--no-progress"], capsys)
    assert rc == 2 and "not writable" in err and err.count("\n") == 1
    assert not (ro / "o").exists()


def test_msg_cli_compare_train_seconds_beyond_the_file(tmp_path, capsys, tiny_telemetry):
    rc, _, err = _cli(
        [
            "compare",
            "--train",
            tiny_telemetry,
            "--test",
            tiny_telemetry,
            "--out",
            tmp_path / "c",
            "--train-seconds",
            "5",
            "--no-progress",
        ],
        capsys,
    )
    assert rc == 2 and "train_seconds" in err and "0.6 s" in err and err.count("\n") == 1
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize(
    "how, match",
    [("3x3", "shape"), ("1e30", "beyond 1e20"), ("nan", "non-finite")],
    ids=["msg-bank-entry-3x3-reindexed", "msg-bank-entry-1e30-reindexed", "msg-bank-entry-nan-reindexed"],
)
def test_bank_entry_edited_with_its_index_is_refused_by_content(tiny_bank, how, match):
    from stgpao.bank import Bank
    from stgpao.bank.store import entry_record
    from stgpao.files import write_json

    _, _, out = tiny_bank
    entry = Bank(out).nearest({"r0": 0.1})
    _corrupt(entry.path, how)
    index = json.loads((out / "index.json").read_text())
    for e in index["entries"]:
        if e["id"] == entry.id:
            e["record"] = entry_record(entry.path)  # the checksum agrees: the content must be checked as well
    write_json(out / "index.json", index)
    with pytest.raises(ValueError, match=match):
        Bank(out).nearest({"r0": 0.1}).reconstructor("ff")


def _read_only(monkeypatch, folder: Path) -> None:
    """``os.access`` says ``folder`` is not writable (tests may run as root, for whom a chmod changes nothing)."""
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if Path(p) == folder else real(p, mode, **k))


READ_ONLY_CLI = [
    ("msg-fit-out-parent-read-only", lambda t, c, o: ["fit", t, "--out", o, "--no-progress"]),
    ("msg-evaluate-out-parent-read-only", lambda t, c, o: ["evaluate", t, "--config", c, "--out", o, "--no-progress"]),
    ("msg-compare-out-parent-read-only", lambda t, c, o: ["compare", "--train", t, "--test", t, "--out", o, "--no-progress"]),
]


@pytest.mark.parametrize("argv", [c[1] for c in READ_ONLY_CLI], ids=[c[0] for c in READ_ONLY_CLI])
def test_cli_read_only_out_parent_is_refused_before_the_work(tmp_path, capsys, monkeypatch, tiny_telemetry, argv):
    import stgpao.telemetry as telemetry

    ro = tmp_path / "ro"
    ro.mkdir()
    cfg = _toml(tmp_path, _tiny_cfg())
    _read_only(monkeypatch, ro)
    monkeypatch.setattr(telemetry, "read_telemetry", lambda *a, **k: pytest.fail("the telemetry was read first"))
    rc, _, err = _cli(argv(tiny_telemetry, cfg, ro / "o"), capsys)
    assert rc == 2 and "not writable" in err and err.count("\n") == 1
    assert not (ro / "o").exists()


def test_ok_evaluate_closed_loop_pol_slopes_use_the_files_system(tmp_path, capsys, monkeypatch):
    import stgpao.telemetry as telemetry
    from stgpao.telemetry import simulate_telemetry, write_telemetry

    tel = write_telemetry(tmp_path / "cl.h5", simulate_telemetry(_tiny_cfg(), 200, seed=4, loop="closed", progress=False))
    used = []
    real = telemetry.pseudo_open_loop_slopes
    monkeypatch.setattr(telemetry, "pseudo_open_loop_slopes", lambda t, s, *a, **k: used.append(s) or real(t, s, *a, **k))
    # a model-error study with another discretization: the commands' slopes still come from the file's system
    rc, _, err = _cli(
        [
            "evaluate",
            tel,
            "--config",
            _toml(tmp_path, _tiny_cfg(wfs={"S": 2})),
            "--out",
            tmp_path / "ev",
            "--no-progress",
            "--allow-model-mismatch",
        ],
        capsys,
    )
    assert rc == 0, err
    assert [str(s.S) for s in used] == ["4"]
    assert str(build_system(_tiny_cfg(wfs={"S": 2})).S) == "2"


def test_ok_compare_crash_before_any_result_leaves_no_folder(tmp_path, capsys, monkeypatch, tiny_telemetry):
    import stgpao.experiments.compare as compare

    def crash(*a, **k):
        raise IndexError("list index out of range")

    out = tmp_path / "c"
    monkeypatch.setattr(compare, "_prepare", crash)
    rc, _, err = _cli(
        ["compare", "--train", tiny_telemetry, "--test", tiny_telemetry, "--out", out, "--train-seconds", "0.2", "--no-progress"],
        capsys,
    )
    assert rc != 0 and err.count("\n") == 1
    assert not out.exists()  # the corrected rerun is not blocked by a failed manifest


def test_ok_cli_bank_select_says_when_the_fit_system_was_not_compared(tiny_bank, tmp_path, capsys):
    _, _, out = tiny_bank
    (tmp_path / "fit.json").write_text(json.dumps(_fit_record(r0_m=0.11)))
    rc, so, err = _cli(["bank-select", out, "--fit", tmp_path / "fit.json"], capsys)
    assert rc == 0, err
    assert "not compared" in so and "fitted.toml" in so


# ================================================================== reading configs and telemetry, memory, caches
# Cases: "msg-" a one-line refusal naming the file or parameter, "ok-" a correct result.
import tomllib  # noqa: E402

from stgpao.checks import shown  # noqa: E402
from stgpao.config import MAX_CONFIG_BYTES, build_dm, build_telescope  # noqa: E402
from stgpao.files import remove_stale_temporaries  # noqa: E402
from stgpao.resources import available_memory, cgroup_available  # noqa: E402
from stgpao.telemetry import simulate_telemetry  # noqa: E402
from stgpao.telemetry.files import Telemetry, read_telemetry_hdf5, write_telemetry_hdf5  # noqa: E402

_TINY_SYSTEM = {"telescope": {"diameter": 0.8, "obstruction": 0.0, "n_lenslets": 4}}


def _fifo(d: Path) -> Path:
    p = d / "pipe.toml"
    os.mkfifo(p)
    return p


def _deep_array(d: Path) -> Path:
    return _write(d, "deep.toml", "x = " + "[" * 3000 + "]" * 3000 + "\n")


def _deep_table(d: Path) -> Path:
    return _write(d, "deept.toml", "x = " + "{a = " * 3000 + "1" + "}" * 3000 + "\n")


def _oversized(d: Path) -> Path:
    p = d / "big.toml"
    p.write_text("# padding\n" * (MAX_CONFIG_BYTES // 10 + 1))
    return p


CONFIG_FILE_CASES = [
    ("msg-config-fifo", _fifo, "pipe.toml' is not a regular file"),
    ("msg-config-dev-zero", lambda d: Path("/dev/zero"), "/dev/zero' is not a regular file"),
    ("msg-config-dev-null", lambda d: Path("/dev/null"), "/dev/null' is not a regular file"),
    ("msg-config-over-1-MB", _oversized, "big.toml' is 1 MB; a configuration is at most 1 MB"),
    ("msg-config-deep-array", _deep_array, "deep.toml' nests tables or arrays too deeply"),
    ("msg-config-deep-inline-table", _deep_table, "deept.toml' nests tables or arrays too deeply"),
]


@pytest.mark.parametrize("make, match", [c[1:] for c in CONFIG_FILE_CASES], ids=[c[0] for c in CONFIG_FILE_CASES])
def test_msg_config_file_that_cannot_be_a_config_is_refused_without_reading(tmp_path, make, match):
    with pytest.raises(ValueError, match=match) as info:
        load_config(make(tmp_path))
    assert "\n" not in str(info.value)


HUGE = "x" * 10_000_000  # 10 MB: echoing it whole would make a 10-million-character line

HUGE_VALUE_CASES = [
    ("msg-huge-string-wfs-model", f'[wfs]\nmodel = "{HUGE}"\n', "wfs.model"),
    ("msg-huge-string-preset", f'[atmosphere]\npreset = "{HUGE}"\n', "atmosphere.preset"),
    ("msg-huge-string-r0", f'[atmosphere]\nr0 = "{HUGE}"\n', "atmosphere.r0"),
    ("msg-huge-string-prior", f'[model]\npriors = ["{HUGE}"]\n', "model.priors"),
    ("msg-huge-string-subapertures-path", f'[wfs]\nsubapertures = "{HUGE}.npy"\n', "wfs.subapertures"),
    ("msg-huge-list-lags", "[model]\nlags = [" + ", ".join(['"1"'] * 100_000) + "]\n", "model.lags"),
]


@pytest.mark.parametrize("text, match", [c[1:] for c in HUGE_VALUE_CASES], ids=[c[0] for c in HUGE_VALUE_CASES])
def test_msg_huge_values_are_cut_in_the_message(tmp_path, monkeypatch, text, match):
    monkeypatch.setattr("stgpao.config.MAX_CONFIG_BYTES", 50_000_000)  # the cut, not the size limit, is tested
    p = _write(tmp_path, "c.toml", text)
    with pytest.raises(ValueError, match=match) as info:
        load_config(p)
    msg = str(info.value)
    assert len(msg) < 700 and "\n" not in msg, len(msg)


def test_ok_config_just_under_the_size_limit_is_read(tmp_path):
    p = _write(tmp_path, "c.toml", TINY + "#" * (MAX_CONFIG_BYTES - len(TINY) - 10) + "\n")
    assert load_config(p)["telescope"]["n_lenslets"] == 4


@pytest.mark.parametrize(
    "value, expect",
    [
        ("short", "'short'"),
        ("y" * 200, "'" + "y" * 80 + "'… (200 characters)"),
        (list(range(500)), "list of 500 items"),
        (np.zeros((30, 30)), "array of shape (30, 30)"),
        (3.5, "3.5"),
    ],
    ids=["ok-shown-short", "ok-shown-long-string", "ok-shown-long-list", "ok-shown-array", "ok-shown-number"],
)
def test_ok_shown_cuts_only_what_is_long(value, expect):
    assert shown(value) == expect


def test_msg_cli_fifo_config_exits_2_without_blocking(tmp_path, capsys):
    rc, _, err = _cli(["run", _fifo(tmp_path), "--out", tmp_path / "o"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "pipe.toml' is not a regular file" in err
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ the turning wind
DIRECTION_RATE_CASES = [
    ("msg-layer-direction-rate-1e12", lambda: _layer(direction_rate=1e12), "direction_rate must be between -360 and 360"),
    ("msg-layer-direction-rate-minus-1e12", lambda: _layer(direction_rate=-1e12), "direction_rate"),
    (
        "msg-toml-direction-rate-1e12",
        lambda: validate_config(
            {"atmosphere": {"preset": "none", "layers": [{"cn2": 1.0, "speed": 5.0, "direction": 0.0, "direction_rate": 1e12}]}}
        ),
        r"atmosphere.layers\[0\].direction_rate' must be between -360 and 360 deg/s",
    ),
]


@pytest.mark.parametrize("make, match", [c[1:] for c in DIRECTION_RATE_CASES], ids=[c[0] for c in DIRECTION_RATE_CASES])
def test_msg_direction_rate_outside_its_range(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_ok_direction_rate_in_range_is_kept():
    assert _layer(direction_rate=-12.5).direction_rate == -12.5


# ------------------------------------------------------------------ telemetry files
def _n_slopes() -> int:
    return 2 * build_telescope(validate_config(_TINY_SYSTEM)).n_valid


def _tel_file(d: Path, frames: int = 6, name: str = "t.h5") -> Path:
    slopes = np.random.default_rng(1).standard_normal((frames, _n_slopes()))
    return write_telemetry_hdf5(d / name, Telemetry(slopes=slopes, dt=1e-3, config=_TINY_SYSTEM))


def _edit(d: Path, change) -> Path:
    import h5py

    p = _tel_file(d)
    with h5py.File(p, "r+") as f:
        change(f, d)
    return p


def _replace_slopes(f, data):
    del f["slopes"]
    f["slopes"] = data


def _external(target: str):
    import h5py

    def change(f, d):
        del f["slopes"]
        f["slopes"] = h5py.ExternalLink(target, "/slopes")

    return change


def _text_target(f, d):
    (d / "notes.txt").write_text("not HDF5\n")
    _external("notes.txt")(f, d)


def _virtual(f, d):
    import h5py

    shape = f["slopes"].shape
    layout = h5py.VirtualLayout(shape=shape, dtype="f8")
    layout[:] = h5py.VirtualSource("gone.h5", "slopes", shape=shape)
    del f["slopes"]
    f.create_virtual_dataset("slopes", layout, fillvalue=0.0)


def _bad_row(value):
    def change(f, d):
        s = f["slopes"][()]
        s[3, 2] = value
        _replace_slopes(f, s)

    return change


def _claims_1e9_frames(f, d):
    del f["slopes"]
    f.create_dataset("slopes", shape=(10**9, _n_slopes()), dtype="f8", chunks=(1024, _n_slopes()))


def _attr(name, value, group=""):
    def change(f, d):
        (f[group] if group else f).attrs[name] = value

    return change


def _truth(f, d):
    g = f.create_group("truth")
    g.attrs["atmosphere"] = json.dumps({"preset": "paper"})
    g.attrs["wfs"] = json.dumps({"snr": 100.0})
    g.attrs["noise_variance"] = "small"


TELEMETRY_FILE_CASES = [
    ("msg-tel-directory", lambda d: d, "is a directory"),
    ("msg-tel-fifo", lambda d: _fifo(d), "is not a regular file"),
    (
        "msg-tel-external-link-dangling",
        lambda d: _edit(d, _external("gone.h5")),
        "t.h5': dataset 'slopes' is an external link to 'gone.h5'",
    ),
    (
        "msg-tel-external-link-not-hdf5",
        lambda d: _edit(d, _text_target),
        "t.h5': dataset 'slopes' is an external link to 'notes.txt'",
    ),
    (
        "msg-tel-virtual-source-missing",
        lambda d: _edit(d, _virtual),
        "t.h5': dataset 'slopes' is a virtual dataset and its source file 'gone.h5' does not exist",
    ),
    (
        "msg-tel-complex-slopes",
        lambda d: _edit(d, lambda f, d: _replace_slopes(f, f["slopes"][()] * (1 + 1j))),
        "t.h5': dataset 'slopes' holds complex numbers",
    ),
    (
        "msg-tel-string-slopes",
        lambda d: _edit(d, lambda f, d: _replace_slopes(f, np.array([["a"] * 4] * 2, dtype="S1"))),
        "t.h5': dataset 'slopes' must hold real numbers",
    ),
    ("msg-tel-inf-slope", lambda d: _edit(d, _bad_row(np.inf)), "t.h5': slopes of frame 3 hold inf"),
    ("msg-tel-minus-inf-slope", lambda d: _edit(d, _bad_row(-np.inf)), "t.h5': slopes of frame 3 hold -inf"),
    ("msg-tel-overflowing-slope", lambda d: _edit(d, _bad_row(1e300)), "t.h5': slopes of frame 3 hold 1e[+]300"),
    (
        "msg-tel-float128-overflow",
        lambda d: _edit(d, _bad_row(np.longdouble("1e400") if np.finfo(np.longdouble).max > 1e400 else np.inf)),
        "t.h5': slopes of frame 3",
    ),
    ("msg-tel-dt-array", lambda d: _edit(d, _attr("dt_s", np.array([1e-3, 2e-3]))), "attribute 'dt_s' must be one real number"),
    ("msg-tel-dt-string", lambda d: _edit(d, _attr("dt_s", "1e-3")), "attribute 'dt_s' must be one real number"),
    (
        "msg-tel-delay-string",
        lambda d: _edit(d, _attr("delay_frames", "two")),
        "attribute 'delay_frames' must be one real number",
    ),
    ("msg-tel-noise-variance-string", lambda d: _edit(d, _truth), "attribute 'truth/noise_variance' must be one real number"),
    ("msg-tel-claims-1e9-frames", lambda d: _edit(d, _claims_1e9_frames), r"t.h5': reading it needs about .* GB as float64"),
]


@pytest.mark.parametrize("make, match", [c[1:] for c in TELEMETRY_FILE_CASES], ids=[c[0] for c in TELEMETRY_FILE_CASES])
def test_msg_telemetry_file_faults_name_the_file_and_item(tmp_path, make, match):
    path = make(tmp_path)
    with _no_warning(), pytest.raises(ValueError, match=match) as info:
        read_telemetry_hdf5(path)
    assert "\n" not in str(info.value)


class _no_warning:
    """Fail on any warning (numpy's ComplexWarning or overflow RuntimeWarning in place of a message)."""

    def __enter__(self):
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("error")

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def test_ok_tel_external_link_to_a_good_file_reads_its_slopes(tmp_path):
    import h5py

    src = _tel_file(tmp_path, name="src.h5")
    p = _edit(tmp_path, _external("src.h5"))
    with h5py.File(src, "r") as f:
        expect = f["slopes"][()]
    np.testing.assert_array_equal(read_telemetry_hdf5(p).slopes, expect)


def test_ok_tel_virtual_dataset_with_its_source_reads_the_source(tmp_path):
    import h5py

    src = _tel_file(tmp_path, name="src.h5")
    with h5py.File(src, "r") as f:
        expect = f["slopes"][()]
    p = _tel_file(tmp_path)
    with h5py.File(p, "r+") as f:
        layout = h5py.VirtualLayout(shape=expect.shape, dtype="f8")
        layout[:] = h5py.VirtualSource("src.h5", "slopes", shape=expect.shape)
        del f["slopes"]
        f.create_virtual_dataset("slopes", layout, fillvalue=0.0)
    np.testing.assert_array_equal(read_telemetry_hdf5(p).slopes, expect)


def test_ok_tel_nan_frames_stay_dropouts(tmp_path):
    p = _edit(tmp_path, _bad_row(np.nan))
    tel = read_telemetry_hdf5(p)
    assert np.flatnonzero(tel.dropouts).tolist() == [3]


def test_msg_api_complex_slopes_are_refused_without_a_cast():
    s = np.ones((4, _n_slopes()), dtype=complex)
    with _no_warning(), pytest.raises(ValueError, match="slopes holds complex numbers"):
        Telemetry(slopes=s, dt=1e-3, config=_TINY_SYSTEM)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"delay_frames": "2", "loop": "closed"}, "delay_frames must be a number"),
        ({"truth": {"atmosphere": {}, "wfs": {}, "noise_variance": "1e-3"}}, "truth noise_variance must be a number"),
    ],
    ids=["msg-api-delay-frames-string", "msg-api-noise-variance-string"],
)
def test_msg_api_telemetry_strings_name_the_field(kw, match):
    n = _n_slopes()
    cfg = validate_config(_TINY_SYSTEM)
    n_act = build_dm(cfg, build_telescope(cfg)).n_actuators
    extra = {"dm_commands": np.zeros((4, n_act))} if kw.get("loop") == "closed" else {}
    with pytest.raises(ValueError, match=match):
        Telemetry(slopes=np.zeros((4, n)), dt=1e-3, config=_TINY_SYSTEM, **kw, **extra)


def _folder(d: Path) -> Path:
    (d / "in").mkdir()
    return d / "in"


@pytest.mark.parametrize(
    "make, match",
    [(_folder, "is a directory"), (_fifo, "is not a regular file")],
    ids=["msg-cli-fit-telemetry-directory", "msg-cli-fit-telemetry-fifo"],
)
def test_msg_cli_fit_on_a_directory_or_fifo(tmp_path, capsys, make, match):
    target = make(tmp_path)
    rc, _, err = _cli(["fit", target, "--out", tmp_path / "f", "--no-progress"], capsys)
    assert rc == 2 and err.count("\n") == 1 and match in err and "does not exist" not in err
    assert not (tmp_path / "f").exists()


# ------------------------------------------------------------------ memory: cgroups and estimates
def _cg(d: Path, **files: str) -> Path:
    for name, text in files.items():
        p = d / name.replace("__", "/")
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text + "\n")
    return d


@pytest.mark.parametrize(
    "files, expect",
    [
        ({"memory.max": "2000000000", "memory.current": "500000000"}, 1_500_000_000),
        ({"memory.max": "max", "memory.current": "500000000"}, None),
        ({"memory__memory.limit_in_bytes": "1000000000", "memory__memory.usage_in_bytes": "250000000"}, 750_000_000),
        ({"memory__memory.limit_in_bytes": "9223372036854771712", "memory__memory.usage_in_bytes": "1"}, None),
        ({"memory.max": "100", "memory.current": "400"}, 0),
        ({}, None),
    ],
    ids=[
        "ok-cgroup-v2-limit",
        "ok-cgroup-v2-max",
        "ok-cgroup-v1-limit",
        "ok-cgroup-v1-unlimited",
        "ok-cgroup-over-limit",
        "ok-cgroup-none",
    ],
)
def test_ok_cgroup_available(tmp_path, files, expect):
    assert cgroup_available(_cg(tmp_path, **files)) == expect


def test_ok_available_memory_takes_the_cgroup_limit(monkeypatch):
    import stgpao.resources

    free = available_memory()
    monkeypatch.setattr(stgpao.resources, "cgroup_available", lambda: 12345)
    assert stgpao.resources.available_memory() == min(free, 12345) == 12345


def _sim_cfg():
    return validate_config(tomllib.loads(TINY))


SIMULATE_MEMORY_CASES = [
    ("msg-simulate-1e9-frames", {"frames": 10**9}, r"needs an estimated .* GiB .*limit is .*GiB.*fewer frames"),
    (
        "msg-simulate-1e9-features",
        {"frames": 4, "remainder_features": 10**9},
        r"largest part: remainder features.*--remainder-features",
    ),
    ("msg-simulate-max-memory-tiny", {"frames": 4, "max_memory_gb": 1e-9}, r"max_memory_gb = 1e-09"),
    ("msg-simulate-max-memory-negative", {"frames": 4, "max_memory_gb": -1.0}, "max_memory_gb must be > 0"),
    ("msg-simulate-white-hcipy", {"frames": 4, "engine": "hcipy", "remainder": "white"}, "remainder='white'.*'stgpao' engine"),
]


@pytest.mark.parametrize("kw, match", [c[1:] for c in SIMULATE_MEMORY_CASES], ids=[c[0] for c in SIMULATE_MEMORY_CASES])
def test_msg_simulate_is_estimated_before_it_allocates(kw, match):
    kw = dict(kw)
    with pytest.raises(ValueError, match=match):
        simulate_telemetry(_sim_cfg(), kw.pop("frames"), progress=False, **kw)


def test_ok_simulate_max_memory_gb_is_an_option_and_the_screen_limit(monkeypatch):
    cfg = _sim_cfg()
    tel = simulate_telemetry(cfg, 4, progress=False, max_memory_gb=1.0)
    assert tel.n_frames == 4 and np.all(np.isfinite(tel.slopes))
    import stgpao.resources

    # the screen check uses the memory actually available (here 50 MB) below the option's 8 GiB
    monkeypatch.setattr(stgpao.resources, "available_memory", lambda: 50 * 2**20)
    with pytest.raises(ValueError, match=r"screen needs about .*but only 0.0488 GiB is available"):
        simulate_telemetry(cfg, 20_000, progress=False, max_memory_gb=8.0, remainder="none")


SIMULATE_CLI_CASES = [
    ("msg-cli-simulate-1e9-frames", ["--frames", "1000000000"], "fewer frames"),
    ("msg-cli-simulate-1e9-features", ["--frames", "4", "--remainder-features", "1000000000"], "--remainder-features"),
    ("msg-cli-simulate-max-memory", ["--frames", "4", "--max-memory-gb", "1e-9"], "max_memory_gb = 1e-09"),
    ("msg-cli-simulate-white-hcipy", ["--frames", "4", "--engine", "hcipy", "--remainder", "white"], "remainder='white'"),
]


@pytest.mark.parametrize("extra, match", [c[1:] for c in SIMULATE_CLI_CASES], ids=[c[0] for c in SIMULATE_CLI_CASES])
def test_msg_cli_simulate_refusals_leave_nothing(tmp_path, capsys, extra, match):
    out = tmp_path / "run" / "t.h5"
    rc, _, err = _cli(["simulate", _tiny(tmp_path), "--out", out, "--no-progress", *extra], capsys)
    assert rc == 2 and err.count("\n") == 1 and match in err, err
    assert not out.parent.exists() or list(out.parent.iterdir()) == []


# ------------------------------------------------------------------ cached arrays are read-only
@pytest.fixture(scope="module")
def tiny_predictor():
    return _tiny_system(20.0).predictor("ff", lags=2, delay=2.0)


@pytest.mark.parametrize(
    "name",
    ["posterior_variance_dm", "prior_variance_dm", "posterior_covariance_dm", "prior_covariance_dm", "variance_dm"],
    ids=lambda n: f"msg-predictor-{n}-read-only",
)
def test_msg_predictor_cached_arrays_cannot_be_edited_in_place(tiny_predictor, name):
    arr = getattr(tiny_predictor, name)
    before = arr.copy()
    with pytest.raises(ValueError, match="read-only"):
        arr *= 2.0
    np.testing.assert_array_equal(getattr(tiny_predictor, name), before)
    assert getattr(tiny_predictor, name) is arr  # still the cached value, computed once


def test_msg_hold_baseline_cached_arrays_are_read_only():
    hold = _tiny_system(20.0).hold_baseline() if hasattr(AOSystem, "hold_baseline") else None
    if hold is None:
        pytest.skip("no hold baseline on AOSystem")
    for name in ("budget_variance_dm", "temporal_variance_dm", "exact_variance_dm"):
        arr = getattr(hold, name)
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = -1.0
        assert np.all(getattr(hold, name) >= 0)


# ------------------------------------------------------------------ temporaries of a killed writer
def test_ok_remove_stale_temporaries_of_one_file_only(tmp_path):
    names = [".t.h5.abcd1234.h5", ".t.h5.zz_9yy8x.h5", ".other.h5.abcd1234.h5", ".t.h5.notes", "t.h5"]
    for n in names:
        (tmp_path / n).write_text("x")
    removed = remove_stale_temporaries(tmp_path / "t.h5")
    assert sorted(p.name for p in removed) == [".t.h5.abcd1234.h5", ".t.h5.zz_9yy8x.h5"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.h5.abcd1234.h5", ".t.h5.notes", "t.h5"]


def test_ok_cli_simulate_removes_the_temporary_of_a_killed_write(tmp_path, capsys):
    out = tmp_path / "t.h5"
    stale = tmp_path / ".t.h5.k1ll3d00.h5"
    stale.write_bytes(b"half an HDF5 file")
    rc, _, err = _cli(["simulate", _tiny(tmp_path), "--frames", "4", "--out", out, "--no-progress"], capsys)
    assert rc == 0, err
    assert not stale.exists() and read_telemetry_hdf5(out).n_frames == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.h5", "tiny.toml"]
