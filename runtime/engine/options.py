"""The runtime's choices in one table (execution providers, splat backends) and the default model's place.

Front ends build their options from here: the CLI's `--provider` / `--splat` help and checks, the
Python API's defaults. `check_choice` raises a `ParameterError` naming the API parameter; the CLI
renders it with its flag.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ParameterError
from ..splat import SPLAT_CHOICES
from .ort_session import PROVIDER_CHOICES

CHOICES: dict[str, tuple[str, ...]] = {
    "provider": PROVIDER_CHOICES,  # cpu, cuda, tensorrt, auto (the best available)
    "splat": SPLAT_CHOICES,  # numpy, numba, graph (model.onnx), auto (numba when installed)
    "precision": ("float32", "int8"),  # which shipped default model (int8: `gbev quantize` of the float one)
    "engine": ("onnxruntime", "openvino"),  # what runs the graphs (openvino: optional extra, bf16 on AMX)
}
DEFAULTS = {"provider": "cpu", "splat": "auto", "threshold": 0.5, "precision": "float32", "engine": "onnxruntime"}
_RUNTIME = Path(__file__).parent.parent  # the shipped models sit at the top of runtime/ (package-data)
DEFAULT_MODEL_DIR = _RUNTIME / "default_model"
DEFAULT_MODEL_DIRS = {"float32": DEFAULT_MODEL_DIR, "int8": _RUNTIME / "default_model_int8"}


def check_choice(param: str, value: str) -> str:
    """`value` if it is one of CHOICES[param], else a ParameterError listing them."""
    if value not in CHOICES[param]:
        raise ParameterError(param, f"{{name}} {value!r}: choose from {', '.join(CHOICES[param])}")
    return value


def default_model_dir(precision: str = "float32") -> Path | None:
    """The model shipped inside the package (runtime/default_model/, or its INT8 twin
    runtime/default_model_int8/ for precision "int8"), when this install has it."""
    d = DEFAULT_MODEL_DIRS[check_choice("precision", precision)]
    return d if (d / "manifest.json").is_file() else None


def resolve_model_dir(model, precision: str | None = "float32") -> Path:
    """`model` as a Path, or the shipped default model of `precision` (None: float32) for None; ParameterError
    when there is none."""
    if model is not None:
        return Path(model)
    precision = precision or "float32"
    d = default_model_dir() if precision == "float32" else default_model_dir(precision)
    if d is None:
        if precision != "float32":
            raise ParameterError("precision", f"{{name}} {precision}: no {precision} default model is shipped with "
                                              "this installation (see `gbev quantize`)")
        raise ParameterError("model", "{name} is required: no default model is shipped with this installation "
                                      "(see `gbev export`)")
    return d


def check_model_precision(model_dir: Path, precision: str) -> None:
    """A ParameterError when a `precision` given with a model dir disagrees with its graphs: int8 asks for a
    quantized model (some graph INT8, as `gbev quantize` writes), float32 for one whose graphs are all float32.
    Given alone, `precision` picks the shipped model; given with a model, it is a claim about it, checked."""
    from .manifest import MANIFEST_NAME, read_manifest

    check_choice("precision", precision)
    graphs = read_manifest(model_dir).precisions
    kinds = set(graphs.values())
    if ("int8" in kinds) == (precision == "int8"):
        return
    has = kinds.pop() if len(kinds) == 1 else ", ".join(f"{g} {p}" for g, p in graphs.items())
    raise ParameterError("precision", f"{{name}} {precision} disagrees with the model {model_dir}, whose graphs are "
                                      f"{has} ({model_dir / MANIFEST_NAME}); leave out {{name}} (a model dir runs as "
                                      f"it is), or give a {precision} model")
