"""OpenVINO as an optional engine for the two graphs (`Pipeline.open(..., engine="openvino")`).

Measured on this project's 2-core AMX CPU (docs/performance.md, "Low precision"): OpenVINO's CPU
plugin runs the float ONNX graphs in bfloat16 on AMX (its default inference precision there) with an
IoU within 0.02 points of float32 on the shipped model, faster than ONNX Runtime's float32 and INT8
paths on both graphs, provided the model is compiled for static input shapes (the camera axis is
dynamic in the export; compiled dynamic, OpenVINO was 3-4x slower than ONNX Runtime). So a session here
compiles one model per input shape it is fed (one per camera count, in practice one), on first use.

`OpenVinoSession` answers the part of ONNX Runtime's `InferenceSession` face the pipeline uses (`run`,
`get_inputs`, `get_outputs`, `get_providers`), so `manifest.check_graphs` checks it the same way.
The `openvino` package is optional (`gaussianbev[openvino]`); ONNX Runtime stays the default engine.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError, install_hint

PRECISIONS = ("bf16", "f32")  # OpenVINO INFERENCE_PRECISION_HINT values offered


def openvino_available() -> bool:
    try:
        return importlib.util.find_spec("openvino") is not None
    except ImportError:
        return False


@dataclass(frozen=True)
class _Arg:
    """An input or output as ONNX Runtime's NodeArg describes it (name, type, shape)."""

    name: str
    type: str
    shape: list


_TYPES = {"f32": "tensor(float)", "f16": "tensor(float16)", "i64": "tensor(int64)", "i32": "tensor(int32)"}


def _arg(port) -> _Arg:
    shape = [int(d.get_length()) if d.is_static else f"d{i}" for i, d in enumerate(port.get_partial_shape())]
    et = port.get_element_type().get_type_name()
    return _Arg(port.get_any_name(), _TYPES.get(et, f"tensor({et})"), shape)


class OpenVinoSession:
    """One ONNX file on OpenVINO's CPU plugin, compiled per static input shape on first use."""

    def __init__(self, path: str | os.PathLike, threads: int, precision: str = "bf16"):
        if not openvino_available():
            raise UserError(f"engine openvino needs the openvino package: {install_hint('openvino')}")
        import openvino as ov

        if precision not in PRECISIONS:
            raise UserError(f"OpenVINO precision {precision!r}: choose from {', '.join(PRECISIONS)}")
        self.path = Path(path)
        self.core = ov.Core()
        try:
            self.model = self.core.read_model(str(self.path))
        except Exception as e:  # OpenVINO raises RuntimeError subclasses with multi-line text
            first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
            raise UserError(f"{self.path}: OpenVINO cannot read this model ({first})") from None
        self.precision = precision
        self.config = {"INFERENCE_NUM_THREADS": int(threads), "PERFORMANCE_HINT": "LATENCY",
                       "INFERENCE_PRECISION_HINT": precision}
        self._compiled: dict[tuple, tuple] = {}

    def get_inputs(self) -> list[_Arg]:
        return [_arg(p) for p in self.model.inputs]

    def get_outputs(self) -> list[_Arg]:
        return [_arg(p) for p in self.model.outputs]

    def get_providers(self) -> list[str]:
        return [f"OpenVINO CPU ({self.precision})"]

    def _request(self, feeds: dict[str, np.ndarray]):
        key = tuple(sorted((k, tuple(v.shape)) for k, v in feeds.items()))
        hit = self._compiled.get(key)
        if hit is None:
            model = self.model.clone()
            model.reshape({k: list(v.shape) for k, v in feeds.items()})
            compiled = self.core.compile_model(model, "CPU", self.config)
            hit = self._compiled[key] = (compiled, compiled.create_infer_request())
        return hit

    def run(self, output_names, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        compiled, request = self._request(feeds)
        res = request.infer(feeds)
        names = output_names or [o.get_any_name() for o in compiled.outputs]
        return [np.array(res[compiled.output(n)], dtype=np.float32, copy=True) for n in names]
