"""`gbev train` without validation data writes last.pt only: a best.pt identical to it would claim a selection
that never happened."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="needs torch (the train extra)")
sys.path.insert(0, str(Path(__file__).parent))
from test_train import _opts, toy  # noqa: F401 - the fixture

from gaussianbev.training.run import train


def test_no_best_checkpoint_without_validation_data(toy, tmp_path):  # noqa: F811
    run = tmp_path / "run"
    summary = train(_opts(toy, run, steps=2, val_data=None))
    assert summary["step"] == 2 and summary["best_mean_iou"] is None
    assert (run / "last.pt").is_file() and not (run / "best.pt").exists()
