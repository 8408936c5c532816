"""Every verb's --help: plain boolean flags (no `<bool>` type column), exit 0."""

from __future__ import annotations

import pytest

VERBS = ["", "synth", "train", "eval", "export", "infer", "bench", "demo", "quantize", "nuscenes-to-scene-dir",
         "scene-to-bag"]


@pytest.mark.parametrize("verb", VERBS)
def test_help_shows_boolean_flags_plainly(verb, run_cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", "160")
    code, out, err = run_cli([verb, "--help"] if verb else ["--help"])
    assert code == 0, err
    assert "--help" in out and "<bool>" not in out and "BOOLEAN" not in out
