"""The runtime's choices in one table (execution providers, splat backends) and the default model's place.

Front ends build their options from here: the CLI's `--provider` / `--splat` help and checks, the
Python API's defaults. `check_choice` raises a `ParameterError` naming the API parameter; the CLI
renders it with its flag.
"""

from __future__ import annotations

from pathlib import Path

from .errors import ParameterError
from .ort_session import PROVIDER_CHOICES
from .splat import SPLAT_CHOICES

CHOICES: dict[str, tuple[str, ...]] = {
    "provider": PROVIDER_CHOICES,  # cpu, cuda, tensorrt, auto (the best available)
    "splat": SPLAT_CHOICES,  # numpy, numba, auto (numba when installed)
}
DEFAULTS = {"provider": "cpu", "splat": "auto", "threshold": 0.5}
DEFAULT_MODEL_DIR = Path(__file__).parent / "default_model"


def check_choice(param: str, value: str) -> str:
    """`value` if it is one of CHOICES[param], else a ParameterError listing them."""
    if value not in CHOICES[param]:
        raise ParameterError(param, f"{{name}} {value!r}: choose from {', '.join(CHOICES[param])}")
    return value


def default_model_dir() -> Path | None:
    """The model shipped inside the package (runtime/default_model/), when this install has one."""
    return DEFAULT_MODEL_DIR if (DEFAULT_MODEL_DIR / "manifest.json").is_file() else None


def resolve_model_dir(model) -> Path:
    """`model` as a Path, or the shipped default model for None; ParameterError when there is none."""
    if model is not None:
        return Path(model)
    d = default_model_dir()
    if d is None:
        raise ParameterError("model", "{name} is required: no default model is shipped with this installation "
                                      "(see `gbev export`)")
    return d
