"""Training speed as users read it: the rate from the steps alone, start-up and validation apart.

A short run used to report 0.05 step/s, its start-up (data index, model, first step) and its validations
divided among a handful of steps."""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("torch", reason="needs torch (the train extra)")
sys.path.insert(0, str(Path(__file__).parent))
from test_train import _opts, toy  # noqa: F401 - the fixture

from gaussianbev.cli.train_cmd import timing_text
from gaussianbev.training.run import Run, open_run

VALIDATION_DELAY_S = 0.5


def test_rate_is_from_the_steps_alone_with_startup_and_validation_apart(toy, tmp_path, monkeypatch):  # noqa: F811
    original = Run.validate

    def slow_validate(self):  # a validation that costs far more than a step
        time.sleep(VALIDATION_DELAY_S)
        return original(self)

    monkeypatch.setattr(Run, "validate", slow_validate)
    t0 = time.perf_counter()
    with open_run(_opts(toy, tmp_path / "run", steps=6, val_every=2)) as run:
        records = list(run.steps())
        summary = run.finish()
    wall = time.perf_counter() - t0
    own = [r.timings["step"] for r in records]
    # the steps after the first, by their own stopwatches: validations and the first step's warm-up excluded
    assert summary["steps_per_s"] == pytest.approx(5 / sum(own[1:]), rel=1e-6)
    assert summary["validation_s"] >= 3 * VALIDATION_DELAY_S  # three validations (steps 2, 4, 6)
    assert 0 < summary["startup_s"] < wall
    # the wall-clock rate the old report gave is far below the steps' own
    assert summary["steps_per_s"] > 1.5 * 6 / wall
    assert records[-1].steps_per_s == summary["steps_per_s"]
    assert statistics.median(own[1:]) > 0


def test_the_cli_line_names_each_part():
    text = timing_text({"steps_per_s": 1.523, "startup_s": 4.06, "validation_s": 3.21})
    assert text == "1.52 step/s (steps alone; start-up 4.1 s, validation and checkpoints 3.2 s)"
