"""BeV splatting backends behind one contract (`contract`): pick one with `get_splatter`.

`numpy_backend` is vectorized NumPy (always there); `numba_backend` is the compiled twin
(`gaussianbev[fast]`), loaded only when asked for, because importing numba costs ~0.3 s and it must
see its cache dir first; `onnx_graph` is the same contract as a standard-op ONNX graph (built with
the `onnx` package of `gaussianbev[graph]`), the splat inside a model dir's single-graph model.onnx
and, run alone, the `graph` backend. `workload` is the canonical benchmark workload, its bound and
the timing harness.

May import: `geometry` and the runtime's base modules (errors, text); nothing else of the runtime.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from ..errors import ParameterError, UserError, install_hint
from .contract import SplatStats

SPLAT_BACKENDS = ("numpy", "numba", "graph")
SPLAT_CHOICES = SPLAT_BACKENDS + ("auto",)  # auto = numba when installed, else numpy (never graph)

Splatter = Callable[..., "tuple[np.ndarray, SplatStats]"]
T = TypeVar("T")


def numba_available() -> bool:
    """Whether numba is installed, without importing it (the numba backend must set its cache dir first)."""
    if "numba" in sys.modules:
        return sys.modules["numba"] is not None
    return importlib.util.find_spec("numba") is not None


def onnx_available() -> bool:
    """Whether the onnx package (which builds the splat graph) is installed, without importing it."""
    return importlib.util.find_spec("onnx") is not None


def load_compiled(name: str, load: Callable[[], T]) -> T | None:
    """The one rule for `auto` and `numba`, of the splatters and of the torch rasterizer's compositing:
    `numba` returns `load()` (its ImportError raised), `auto` returns it when numba is installed and it
    imports, else None (the caller's portable backend)."""
    if name == "auto" and not numba_available():
        return None
    try:
        return load()
    except ImportError:
        if name == "numba":
            raise
        return None


def _check(name: str) -> None:
    if name not in SPLAT_CHOICES:
        raise ParameterError("splat", f"unknown splatter backend {name!r} "
                                      "({name}: choose numpy, numba, graph or auto)")


def select_splatter(name: str = "auto") -> tuple[str, Splatter]:
    """(backend, splatter) for `numpy`, `numba` (compiled, the `fast` extra), `graph` (the ONNX splat graph
    alone in ONNX Runtime; building it needs the `graph` extra) or `auto` (numba when it imports, else
    numpy): the one place a name is checked and `auto` resolved."""
    _check(name)
    from .numpy_backend import splat_bev

    if name == "graph":
        from .onnx_graph import require_onnx, splat_bev_graph

        require_onnx()
        return "graph", splat_bev_graph
    if name == "numpy":
        return "numpy", splat_bev
    try:
        compiled = load_compiled(name, _numba_splatter)
    except ImportError:
        raise UserError("splatter backend 'numba' needs numba: " + install_hint("fast")) from None
    return ("numpy", splat_bev) if compiled is None else ("numba", compiled)


def _numba_splatter() -> Splatter:
    from .numba_backend import splat_bev_numba

    return splat_bev_numba


def resolve_splat(name: str) -> str:
    """The backend `get_splatter(name)` runs: `auto` resolved to numba or numpy."""
    return select_splatter(name)[0]


def get_splatter(name: str = "auto") -> Splatter:
    """The splatter `name` selects (`select_splatter`)."""
    return select_splatter(name)[1]


def set_splat_threads(backend: str, threads: int) -> int | None:
    """Give the compiled splatter `threads` threads (as many as ONNX Runtime); returns numba's count."""
    if backend != "numba":
        return None
    import numba

    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    return numba.get_num_threads()


__all__ = ["SPLAT_BACKENDS", "SPLAT_CHOICES", "SplatStats", "Splatter", "get_splatter", "load_compiled",
           "numba_available", "onnx_available", "resolve_splat", "select_splatter", "set_splat_threads"]
