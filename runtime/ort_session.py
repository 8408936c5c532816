"""ONNX Runtime sessions created with deliberate options rather than ORT's defaults.

Why each option:
- intra_op_num_threads = physical cores by default: the convs scale with cores, hyperthreads only
  contend for the same FMA units; an explicit count also drops ORT's thread pinning, so the NumPy /
  numba splatter running between the two graphs gets cores too.
- inter_op_num_threads = 1 with ORT_SEQUENTIAL: both graphs are chains of convs, no branch parallelism.
- ORT_ENABLE_ALL: constant folding, conv+BN+activation fusion, NCHWc layout transforms.
- session.intra_op.allow_spinning off by default: between the generator and the head the CPU is busy
  with splatting, and spinning workers would steal it (turn it on for back-to-back ORT work).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as _ort_state

from .errors import UserError

PROVIDER_NAMES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
}
# `auto` picks the first available of these (CPU is always the last fallback).
AUTO_ORDER = ("tensorrt", "cuda", "cpu")
PROVIDER_CHOICES = tuple(PROVIDER_NAMES) + ("auto",)


# What InferenceSession raises for a file it cannot load (corrupt protobuf, invalid graph, missing file).
_LOAD_ERRORS = (_ort_state.Fail, _ort_state.InvalidGraph, _ort_state.InvalidProtobuf, _ort_state.NoSuchFile,
                _ort_state.InvalidArgument, _ort_state.RuntimeException)


class ProviderError(UserError):
    """A requested execution provider that this onnxruntime build does not ship."""


def physical_cores() -> int:
    """Physical cores usable by this process (Linux topology; os.cpu_count() elsewhere)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        return max(1, os.cpu_count() or 1)
    cores = set()
    for cpu in cpus:
        topo = Path(f"/sys/devices/system/cpu/cpu{cpu}/topology")
        try:
            cores.add((topo.joinpath("physical_package_id").read_text().strip(), topo.joinpath("core_id").read_text().strip()))
        except OSError:
            return max(1, len(cpus))
    return max(1, len(cores))


def resolve_providers(provider: str = "cpu") -> list[str]:
    """ORT provider list for a `--provider` choice, best first, with CPU as the fallback."""
    available = ort.get_available_providers()
    if provider == "auto":
        chosen = next(p for p in AUTO_ORDER if PROVIDER_NAMES[p] in available or p == "cpu")
    elif provider in PROVIDER_NAMES:
        chosen = provider
    else:
        raise ProviderError(f"unknown provider {provider!r} (choose from {', '.join(PROVIDER_CHOICES)})")
    name = PROVIDER_NAMES[chosen]
    if name not in available:
        hint = "install onnxruntime-gpu (with CUDA/cuDNN, and TensorRT for tensorrt)" if chosen != "cpu" else ""
        raise ProviderError(
            f"execution provider '{chosen}' ({name}) is not available in this onnxruntime "
            f"(available: {', '.join(available)}){'; ' + hint if hint else ''}"
        )
    providers = [name]
    if chosen == "tensorrt" and PROVIDER_NAMES["cuda"] in available:
        providers.append(PROVIDER_NAMES["cuda"])  # nodes TensorRT rejects run on CUDA, not the CPU
    if name != PROVIDER_NAMES["cpu"]:
        providers.append(PROVIDER_NAMES["cpu"])
    return providers


@dataclass(frozen=True)
class SessionConfig:
    provider: str = "cpu"
    threads: int | None = None  # None = physical cores
    allow_spinning: bool = False
    cache_dir: str | None = None  # TensorRT engine cache (engines are slow to build)

    @property
    def intra_op_threads(self) -> int:
        return self.threads if self.threads else physical_cores()


def session_options(cfg: SessionConfig) -> ort.SessionOptions:
    if cfg.threads is not None and cfg.threads < 1:
        raise UserError(f"--threads must be >= 1, got {cfg.threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = cfg.intra_op_threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if cfg.allow_spinning else "0")
    so.log_severity_level = 3  # errors only: ORT's warnings about unused initializers are noise here
    return so


def _provider_options(name: str, cfg: SessionConfig) -> dict:
    if name == "TensorrtExecutionProvider" and cfg.cache_dir:
        Path(cfg.cache_dir).mkdir(parents=True, exist_ok=True)
        return {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(cfg.cache_dir)}
    return {}


def create_session(path: str | os.PathLike, cfg: SessionConfig = SessionConfig()) -> ort.InferenceSession:
    """An InferenceSession for one ONNX file; UserError when the file or the provider is unusable."""
    providers = resolve_providers(cfg.provider)
    try:
        return ort.InferenceSession(
            str(path),
            sess_options=session_options(cfg),
            providers=providers,
            provider_options=[_provider_options(p, cfg) for p in providers],
        )
    except _LOAD_ERRORS as e:
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise UserError(f"{path}: ONNX Runtime cannot load this model ({first})") from None
