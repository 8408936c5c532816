"""One rule for `auto` and `numba`, shared by the runtime's splatters and the torch rasterizer's
compositing (`gaussianbev.runtime.splat.load_compiled`): auto is numba when numba is installed and
its backend imports, else the portable one; numba asked for by name reports its ImportError."""

from __future__ import annotations

import pytest

from gaussianbev.runtime import splat


def _never():
    raise AssertionError("loaded although numba is not installed")


def _missing():
    raise ImportError("no numba here")


def test_auto_loads_nothing_without_numba(monkeypatch):
    monkeypatch.setattr(splat, "numba_available", lambda: False)
    assert splat.load_compiled("auto", _never) is None
    assert splat.select_splatter("auto")[0] == "numpy"


def test_auto_falls_back_and_numba_reports_a_failed_import(monkeypatch):
    monkeypatch.setattr(splat, "numba_available", lambda: True)
    assert splat.load_compiled("auto", lambda: "kernel") == "kernel"
    assert splat.load_compiled("auto", _missing) is None
    with pytest.raises(ImportError, match="no numba here"):
        splat.load_compiled("numba", _missing)


def test_the_torch_rasterizer_follows_the_same_rule(monkeypatch):
    torch = pytest.importorskip("torch")
    pytest.importorskip("numba")
    from gaussianbev.nn import rasterizer

    feats = torch.zeros(3, 2)
    monkeypatch.setattr(splat, "numba_available", lambda: False)
    assert rasterizer._compiled_kernel("auto", feats) is None  # numba importable, but the rule says not installed
    monkeypatch.setattr(splat, "numba_available", lambda: True)
    from gaussianbev.nn.composite_kernel import CompositeTilesKernel

    assert rasterizer._compiled_kernel("auto", feats) is CompositeTilesKernel
    assert rasterizer._compiled_kernel("auto", feats.double()) is None  # float64: the torch path
