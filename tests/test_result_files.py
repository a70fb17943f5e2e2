"""Self-describing result files: units and a description on every HDF5 dataset, the resolved atmosphere."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stgpao.atmosphere import PAPER_LAYERS
from stgpao.cli import main
from stgpao.config import build_system, validate_config
from stgpao.files import COMMON_DATASETS, dataset_info, write_hdf5

h5py = pytest.importorskip("h5py")


def datasets_without_units(path) -> list[str]:
    """Datasets of an HDF5 file that lack a non-empty ``units`` or ``description`` attribute."""
    bad: list[str] = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and not (obj.attrs.get("units") and obj.attrs.get("description")):
            bad.append(name)

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return bad


def test_write_hdf5_describes_every_dataset_or_refuses(tmp_path):
    data = {"variance_dm_rad2": {"ff": np.ones(3)}, "grid": {"node_xy_m": np.zeros((3, 2)), "h_m": 0.05}}
    write_hdf5(tmp_path / "a.h5", data, {}, describe=COMMON_DATASETS)
    assert datasets_without_units(tmp_path / "a.h5") == []
    with h5py.File(tmp_path / "a.h5") as f:
        assert f["variance_dm_rad2/ff"].attrs["units"] == "rad^2"
        assert f["grid/node_xy_m"].attrs["units"] == "m"
        assert f["grid"].attrs["h_m"] == 0.05  # scalars stay attributes
    with pytest.raises(ValueError, match="'extra/map'"):
        write_hdf5(tmp_path / "b.h5", {"extra": {"map": np.ones(2)}}, {}, describe=COMMON_DATASETS)
    assert not (tmp_path / "b.h5").exists() and not list(tmp_path.glob(".*"))  # nothing half-written
    assert dataset_info("reconstructor_dm/ff", COMMON_DATASETS)[0] == "rad / (rad/m)"


@pytest.mark.slow
def test_demo_records_the_resolved_atmosphere_and_units(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--no-progress", "--out", str(out)]) == 0
    assert datasets_without_units(out / "results.h5") == []
    summary = json.loads((out / "summary.json").read_text())
    with h5py.File(out / "results.h5") as f:
        h5_config = json.loads(f.attrs["config"])
    paper = [{"cn2": c, "speed": s, "direction": d} for d, s, c in PAPER_LAYERS]
    for cfg in (summary["config"], h5_config):
        assert cfg["atmosphere"]["layers"] == paper  # the preset's seven layers, written out
        # the recorded configuration rebuilds the same atmosphere without the preset
        alone = validate_config({**cfg, "atmosphere": {**cfg["atmosphere"], "preset": "none"}})
        assert build_system(alone).atmosphere == build_system(validate_config({})).atmosphere


def test_telemetry_file_datasets_carry_units(tmp_path):
    from stgpao.telemetry import Telemetry, write_telemetry

    sysm = build_system(validate_config({}))  # an empty system config: the paper's system
    T, M, n_act = 3, sysm.telescope.n_valid, sysm.dm.n_actuators
    rng = np.random.default_rng(0)
    tel = Telemetry(
        slopes=rng.standard_normal((T, 2 * M)),
        dt=0.002,
        config={},
        loop="closed",
        dm_commands=rng.standard_normal((T, n_act)),
        delay_frames=2,
        truth={"atmosphere": {}, "wfs": {"snr": 10.0}, "noise_variance": 0.1},
        truth_dm=rng.standard_normal((T, n_act)),
    )
    write_telemetry(tmp_path / "t.h5", tel)
    assert datasets_without_units(tmp_path / "t.h5") == []
    with h5py.File(tmp_path / "t.h5") as f:
        assert f["slopes"].attrs["units"] == "rad/m" and f["truth/dm_coefficients"].attrs["units"] == "rad"


@pytest.mark.slow
def test_every_hdf5_writer_in_the_package_describes_its_datasets():
    """Each ``write_hdf5`` call in src/ passes ``describe`` (which then refuses an undescribed dataset)."""
    import ast
    from pathlib import Path

    import stgpao

    missing = []
    for path in Path(stgpao.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "write_hdf5":
                if "describe" not in {k.arg for k in node.keywords}:
                    missing.append(f"{path.name}:{node.lineno}")
    assert missing == []
