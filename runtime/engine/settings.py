"""One inference run's settings, checked once: what `gbev infer` builds from its flags and hands whole to
`Pipeline.open`, `BatchRun`, the run record (`provenance.run_record`) and the Ray workers.

The shape of ultralytics' `get_cfg` / `check_cfg`: one namespace, each key's type and range checked in
`__post_init__` with a one-line `ParameterError` naming it (the CLI renders its flag); later code reads
it and never re-checks or re-spells a setting. Frozen, so a Ray actor gets the driver's settings by
value, and `dataclasses.replace` (which checks again) is the one way to change one.

Which model runs (a model dir, or the shipped one of a precision) is not a setting: it is the thing
the settings run.
"""

from __future__ import annotations

import difflib
import numbers
from dataclasses import dataclass, fields

from ..errors import ParameterError
from ..geometry.bev_grid import check_threshold
from .options import DEFAULTS, check_choice
from .ort_session import check_threads

__all__ = ["InferSettings", "settings_from"]


def _check_bool(name: str, value) -> bool:
    if type(value).__name__ not in ("bool", "bool_"):  # numpy's bool too, never 0 / 1 or "yes"
        raise ParameterError(name, f"{{name}} must be True or False, got {value!r}")
    return bool(value)


@dataclass(frozen=True)
class InferSettings:
    """How a model runs and what a batch run writes.

    provider: ONNX Runtime execution provider (cpu, cuda, tensorrt, auto); threads: ONNX Runtime and
    compiled-splatter threads, None = the physical cores; splat: numpy, numba, graph or auto;
    threshold: the probability at which a cell is the class; engine: onnxruntime or openvino;
    allow_spinning / save_optimized: ONNX Runtime session knobs (`ort_session`). For batch runs:
    mosaic (the camera mosaic beside the BeV map), save_npz (an .npz beside each PNG), decode_workers
    (threads decoding upcoming frames, 0 = inline) and verify_inputs (a rerun skips a done frame only
    when its input files hash to the same bytes, rather than having the same size and mtime).
    """

    provider: str = DEFAULTS["provider"]
    threads: int | None = None
    splat: str = DEFAULTS["splat"]
    threshold: float = DEFAULTS["threshold"]
    engine: str = DEFAULTS["engine"]
    mosaic: bool = True
    save_npz: bool = False
    decode_workers: int = 2
    verify_inputs: bool = False
    allow_spinning: bool = False
    save_optimized: bool = True

    def __post_init__(self):
        for name in ("provider", "splat", "engine"):
            check_choice(name, getattr(self, name))
        if self.engine != "onnxruntime" and self.splat == "graph":
            raise ParameterError("engine", f"{{name}} {self.engine}: splat 'graph' runs model.onnx in ONNX Runtime "
                                           "(engine onnxruntime)")
        assign = object.__setattr__  # frozen: the checked values replace the given ones once, here
        assign(self, "threads", check_threads(self.threads))
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, numbers.Real):
            raise ParameterError("threshold", f"{{name}} must be a number in (0, 1), got {self.threshold!r}")
        assign(self, "threshold", check_threshold(self.threshold))
        for name in ("mosaic", "save_npz", "verify_inputs", "allow_spinning", "save_optimized"):
            assign(self, name, _check_bool(name, getattr(self, name)))
        workers = self.decode_workers
        if isinstance(workers, bool) or not isinstance(workers, numbers.Integral) or workers < 0:
            raise ParameterError("decode_workers", f"{{name}} must be >= 0, got {workers!r}")
        assign(self, "decode_workers", int(workers))


FIELDS = tuple(f.name for f in fields(InferSettings))


def settings_from(settings: InferSettings | None = None, **options) -> InferSettings:
    """`settings` as given, or `InferSettings(**options)` from the keyword arguments of `Pipeline.open` /
    `BatchRun` (one or the other: with both, which would win?); an unknown keyword names the closest setting."""
    if settings is None:
        unknown = [k for k in options if k not in FIELDS]
        if unknown:
            close = difflib.get_close_matches(unknown[0], FIELDS, n=1)
            hint = f"did you mean {close[0]}?" if close else f"the settings are {', '.join(FIELDS)}"
            raise ParameterError(unknown[0], f"{{name}} is not a setting of an inference run ({hint})")
        return InferSettings(**options)
    if not isinstance(settings, InferSettings):
        raise ParameterError("settings", f"{{name}} must be an InferSettings, got {type(settings).__name__}")
    if options:
        raise ParameterError("settings", f"{{name}} holds every setting: give it alone or keyword arguments "
                                         f"({next(iter(options))}=...), not both")
    return settings
