"""`gbev export --model DIR --single-graph`: add model.onnx to a model dir, to a copy of it, or write it alone.

Torch-free (the onnx package only): it composes the dir's own verified graphs (`runtime.engine.single_graph`),
so it serves every model dir, the shipped ones and `gbev quantize`'s INT8 twins included.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from gaussianbev.runtime.engine.manifest import (
    MANIFEST_NAME,
    MODEL_FILE,
    ModelDirError,
    read_manifest,
    write_manifest,
)
from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIRS
from gaussianbev.runtime.engine.single_graph import add_to_dir, compose
from gaussianbev.runtime.errors import ParameterError, UserError
from gaussianbev.runtime.fileio import atomic_write_bytes
from gaussianbev.runtime.staging import preflight, staging_dir


@dataclass
class SingleGraphReport:
    path: Path  # the model.onnx written
    model_dir: Path  # the model dir that lists it (None when written alone)
    size: int


def _is_shipped(model_dir: Path) -> bool:
    return any(model_dir.resolve() == d.resolve() for d in DEFAULT_MODEL_DIRS.values() if d.is_dir())


def write_single_graph(model_dir: str | os.PathLike, out: str | os.PathLike | None = None,
                       force: bool = False) -> SingleGraphReport:
    """model.onnx of `model_dir`: into the dir itself (out None), into a new model dir `out` holding a copy
    of the dir's files, or as the single file `out` when it ends in `.onnx`."""
    model_dir = Path(model_dir)
    manifest = read_manifest(model_dir)  # one-line ModelDirError for a missing, incomplete or modified dir
    if out is None:
        if _is_shipped(model_dir):
            raise UserError(f"{model_dir}: is the model shipped with this package, which stays as installed; "
                            f"write a copy with --out DIR (or the graph alone with --out model.onnx)")
        path = add_to_dir(model_dir)
        return SingleGraphReport(path, model_dir, path.stat().st_size)
    out = Path(out)
    if out.exists() and not force:
        raise ParameterError("force", f"{out}: already exists (pass {{name}} to replace it)", python="force=True")
    if out.suffix == ".onnx":
        if out.is_dir():
            raise UserError(f"{out}: is a directory, not a file name for {MODEL_FILE}")
        data = compose(model_dir, manifest)
        preflight(out, len(data), MODEL_FILE)
        atomic_write_bytes(out, data)
        return SingleGraphReport(out, None, len(data))
    if out.resolve() == model_dir.resolve():
        return write_single_graph(model_dir, None)
    if out.is_dir() and any(out.iterdir()) and not (out / MANIFEST_NAME).is_file():
        raise ModelDirError(f"{out}: not a model directory (no {MANIFEST_NAME}); refusing to replace it")
    files = sorted(set(manifest.files) - {MODEL_FILE})
    preflight(out, 2 * sum((model_dir / f).stat().st_size for f in files) + (8 << 20), "the model dir")
    with staging_dir(out) as tmp:
        for f in files + [MANIFEST_NAME]:
            shutil.copyfile(model_dir / f, tmp / f)
        if MODEL_FILE in manifest.files:  # recomposed from the copied graphs below
            m = read_manifest(tmp, verify=False)
            m.files.pop(MODEL_FILE)
            m.graphs.pop("model", None)
            write_manifest(tmp, m)
        add_to_dir(tmp)
    path = out / MODEL_FILE
    return SingleGraphReport(path, out, path.stat().st_size)
