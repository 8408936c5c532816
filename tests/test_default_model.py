"""The shipped default model: intact, documented, small, and doing its job through `gbev demo`."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from gaussianbev.cli.main import app
from gaussianbev.config import ModelConfig
from gaussianbev.runtime.engine.manifest import read_manifest
from gaussianbev.runtime.engine.options import default_model_dir

runner = CliRunner()
MODEL = default_model_dir()
pytestmark = pytest.mark.skipif(MODEL is None, reason="no default model in runtime/default_model/")


def test_manifest_verifies_and_carries_the_model_card():
    m = read_manifest(MODEL)  # sha256 of every file checked
    card = m.model_card
    assert card["preset"] == m.config["name"] == "tiny"
    assert card["data"]["train"]["seed"] != card["data"]["val"]["seed"]
    for key in ("torch_vis0", "runtime_vis0", "torch_vis2", "runtime_vis2"):
        assert set(card["iou"][key]["iou"]) == {"vehicle", "pedestrian", "drivable_area", "lane_boundary"}
    assert card["torch_runtime_max_abs_iou_diff"] <= 0.2
    assert card["training"]["steps"] > 0 and card["training"]["wall_seconds"] > 0
    doc = (Path(__file__).resolve().parent.parent / "docs" / "model-card.md").read_text()
    assert f"{card['training']['steps']} steps" in doc


def test_shipped_files_stay_small():
    sizes = {p.name: p.stat().st_size for p in MODEL.iterdir()
             if not p.name.startswith(".") and "ort-opt" not in p.name}
    assert {"generator.onnx", "head.onnx", "manifest.json", "model.pt"} <= set(sizes)
    assert sum(sizes.values()) < 20e6, sizes


def test_demo_with_the_default_model_segments_the_road(tmp_path):
    res = runner.invoke(app, ["demo", "--out", str(tmp_path / "demo"), "--frames", "3", "--splat", "numpy"])
    assert res.exit_code == 0, res.output
    assert len(list((tmp_path / "demo").glob("*.png"))) == 3
    # the rich table prints the classes, then one row of IoU figures in that order
    row = re.findall(r"│\s*([0-9]+\.[0-9]|-)\s*", res.output)
    values = [float(v) for v in row if v != "-"]
    assert len(values) >= 3, res.output
    drivable = float(row[2])
    assert drivable > 40.0, res.output  # an empty prediction scores 0; the model card's figure is far higher


def test_checkpoint_reexports(tmp_path):
    pytest.importorskip("torch")
    ckpt = MODEL / "model.pt"
    res = runner.invoke(app, ["export", "--ckpt", str(ckpt), "--out", str(tmp_path / "re")])
    assert res.exit_code == 0, res.output
    again, shipped = read_manifest(tmp_path / "re").config, read_manifest(MODEL).config
    # the same model: config keys added since the model shipped (loss-only options such as dice_weight)
    # are absent from its manifest and take their defaults, which a re-export writes out
    assert ModelConfig.from_dict(again) == ModelConfig.from_dict(shipped)
    assert set(shipped) <= set(again)
