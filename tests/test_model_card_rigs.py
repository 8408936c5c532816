"""The model card's rig table is docs/rigs.json's records of the shipped graphs, and refuses stale records."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FLOAT = REPO / "runtime" / "default_model"
CARD = REPO / "docs" / "model-card.md"


def _script():
    sys.path.insert(0, str(REPO / "scripts"))  # its rig_common
    spec = importlib.util.spec_from_file_location("model_card_rigs", REPO / "scripts" / "model_card_rigs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_shipped_card_holds_the_rig_table_of_the_shipped_graphs(tmp_path, monkeypatch):
    mod = _script()
    card = tmp_path / "model-card.md"
    card.write_text(CARD.read_text())
    monkeypatch.setattr(sys, "argv", ["model_card_rigs.py", "--card", str(card), "--model", str(FLOAT)])
    mod.main()
    assert card.read_text() == CARD.read_text()  # written from these records, and rewriting it changes nothing
    text = card.read_text()
    assert text.index(mod.HEADING) < text.index(mod.INT8_HEADING)
    rows = [r for r in json.loads((REPO / "docs" / "rigs.json").read_text())["transfer"] if r["model"] == mod.MODEL]
    front5 = next(r for r in rows if r["rig"] == "front5")
    line = next(ln for ln in text.splitlines() if ln.startswith("| front5 |"))
    assert line.split(" | ")[2] == f"{front5['iou']['vehicle']:.1f}"


def test_records_of_other_graphs_are_refused(tmp_path, monkeypatch):
    mod = _script()
    model = tmp_path / "model"
    model.mkdir()
    manifest = json.loads((FLOAT / "manifest.json").read_text())
    manifest["files"] = {name: "0" * 64 for name in manifest["files"]}
    (model / "manifest.json").write_text(json.dumps(manifest))
    card = tmp_path / "model-card.md"
    card.write_text(CARD.read_text())
    monkeypatch.setattr(sys, "argv", ["model_card_rigs.py", "--card", str(card), "--model", str(model)])
    with pytest.raises(SystemExit, match="were measured on other files"):
        mod.main()
    assert card.read_text() == CARD.read_text()
