"""One user-cache dir for every cache the runtime keeps: $XDG_CACHE_HOME/gaussianbev/<part>, else
~/.cache/gaussianbev/<part>, read at each call."""

from __future__ import annotations

from pathlib import Path

import pytest

from gaussianbev.runtime.engine import ort_session, pipeline, single_graph
from gaussianbev.runtime.engine.manifest import read_manifest
from gaussianbev.runtime.engine.options import default_model_dir
from gaussianbev.runtime.user_cache import cache_home, user_cache_dir


def test_xdg_cache_home_then_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_home() == tmp_path / "xdg"
    assert user_cache_dir("numba") == tmp_path / "xdg" / "gaussianbev" / "numba"
    monkeypatch.setenv("XDG_CACHE_HOME", "")  # empty means unset (XDG base-dir spec)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert user_cache_dir() == tmp_path / "home" / ".cache" / "gaussianbev"


def test_every_cache_lives_under_it(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    m = read_manifest(default_model_dir(), verify=False)
    root = tmp_path / "gaussianbev"
    assert ort_session.optimized_user_cache("ab" * 20) == root / "ort-optimized" / ("ab" * 12)
    assert single_graph.cache_dir(m) == root / "single-graph" / single_graph.cache_key(m)[:24]
    assert pipeline.tensorrt_cache_dir(m) == root / "tensorrt" / m.files["generator.onnx"][:16]


def test_the_numba_cache_too(tmp_path, monkeypatch):
    nb = pytest.importorskip("gaussianbev.runtime.splat.numba_backend")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert Path(nb._default_cache_dir()) == tmp_path / "gaussianbev" / "numba"
