"""The model card's INT8 section comes from the INT8 manifest and refuses one built from other files."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
INT8, FLOAT = REPO / "runtime" / "default_model_int8", REPO / "runtime" / "default_model"
pytestmark = pytest.mark.skipif(not (INT8 / "manifest.json").is_file(), reason="no INT8 default model shipped")


def _script():
    spec = importlib.util.spec_from_file_location("model_card_int8", REPO / "scripts" / "model_card_int8.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_section_reports_the_manifest_figures_and_the_shipped_card_holds_it():
    mod = _script()
    section = mod.render(INT8, FLOAT)
    val = json.loads((INT8 / "manifest.json").read_text())["quantization"]["validation"]
    row = next(line for line in section.splitlines() if line.startswith("| INT8"))
    assert [float(x) for x in row.split("|")[2:-1]] == [round(v, 1) for v in val["iou_quantized"].values()]
    assert section in (REPO / "docs" / "model-card.md").read_text()  # the card was written from this manifest


def test_a_manifest_from_other_float_files_is_refused(tmp_path):
    mod = _script()
    other = tmp_path / "float"
    shutil.copytree(FLOAT, other, ignore=shutil.ignore_patterns("*.ort-opt.*"))
    with open(other / "head.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(SystemExit, match="quantized from another head.onnx"):
        mod.render(INT8, other)
