"""Random-weight model dirs of a preset, exported in a spawned child process.

`gbev bench --preset paper` times the paper-size network without a trained checkpoint; torch and the
exporter are imported only in the child, so the bench's own process (and its peak RSS) stays
torch-free. This module itself imports nothing heavy.
"""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

from gaussianbev.runtime.errors import UserError, install_hint

EXPORT_MODULES = ("torch", "onnx", "onnxscript")
INSTALL_HINT = install_hint("train")


def require_export_tools(what: str) -> None:
    """UserError naming the missing package when torch or the exporter's onnx / onnxscript is absent."""
    for mod in EXPORT_MODULES:
        try:
            found = importlib.util.find_spec(mod) is not None  # finds, does not import (RSS stays torch-free)
        except ImportError:
            found = False
        if not found:
            raise UserError(f"{what} needs {mod}: {INSTALL_HINT}")


def _export_in_child(preset: str, root: str) -> tuple[str, str]:
    from .bench_torch import export_random_preset

    r = export_random_preset(preset, root)
    return str(r.ckpt), str(r.model_dir)


def export_random_in_child(preset: str, root: str | Path, status=None) -> tuple[Path, Path, float]:
    """(checkpoint, model dir, seconds) of a seeded random-weight export of `preset` under `root`.

    `status(text)` may return a context manager shown while the child works (a rich console status).
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    from contextlib import nullcontext

    t0 = time.perf_counter()
    shown = (status(f"exporting a randomly initialised '{preset}' model (no checkpoint needed)") if status
             else nullcontext())
    with shown, ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        ckpt, model_dir = pool.submit(_export_in_child, preset, str(root)).result()
    return Path(ckpt), Path(model_dir), time.perf_counter() - t0
