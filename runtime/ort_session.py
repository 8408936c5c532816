"""ONNX Runtime sessions created with deliberate options rather than ORT's defaults.

Why each option:
- intra_op_num_threads = physical cores by default: the convs scale with cores, hyperthreads only
  contend for the same FMA units; an explicit count also drops ORT's thread pinning, so the NumPy /
  numba splatter running between the two graphs gets cores too.
- inter_op_num_threads = 1 with ORT_SEQUENTIAL: both graphs are chains of convs, no branch parallelism.
- ORT_ENABLE_ALL: constant folding, conv+BN+activation fusion, NCHWc layout transforms.
- session.intra_op.allow_spinning off by default: between the generator and the head the CPU is busy
  with splatting, and spinning workers would steal it (turn it on for back-to-back ORT work).
- The optimized graph (ORT_ENABLE_ALL: fusions, NCHWc layout, which depends on the CPU's ISA) is saved
  once and reloaded with optimizations off, which skips ~0.15 s of graph rewriting per process for
  the paper preset. It goes next to the ONNX file (`generator.ort-opt.onnx` + a `.json` key) when that
  dir is writable and holds no copy for another machine, else under the user cache dir; the key
  (source sha256, onnxruntime version, CPU flags) decides whether a saved copy is valid.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
from dataclasses import dataclass
from pathlib import Path

import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as _ort_state

from .errors import ParameterError, UserError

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


class UnknownProviderError(ProviderError, ParameterError):
    """A `provider` value that is no provider at all."""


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
        raise UnknownProviderError("provider", f"unknown provider {provider!r} ({{name}}: choose from {', '.join(PROVIDER_CHOICES)})")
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
    save_optimized: bool = True  # CPU: reuse the saved optimized graph (see the module docstring)

    @property
    def intra_op_threads(self) -> int:
        return self.threads if self.threads else physical_cores()


def session_options(cfg: SessionConfig) -> ort.SessionOptions:
    if cfg.threads is not None and cfg.threads < 1:
        raise ParameterError("threads", f"{{name}} must be >= 1, got {cfg.threads}")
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


OPTIMIZED_SUFFIX = ".ort-opt.onnx"


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line for line in f if line.startswith(("flags", "Features"))), platform.processor())
    except OSError:
        return platform.processor() + platform.machine()


def optimized_key(source_sha256: str) -> str:
    """What a saved optimized graph depends on: the source graph, this onnxruntime, the CPU's ISA."""
    text = "\n".join([source_sha256, ort.__version__, "ORT_ENABLE_ALL", _cpu_flags().strip()])
    return hashlib.sha256(text.encode()).hexdigest()


def optimized_user_cache(key: str) -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "gaussianbev" / "ort-optimized" / key[:24]


def _saved_key(opt: Path) -> str | None:
    """The key of a saved optimized graph, or None when it is absent or incomplete."""
    try:
        meta = json.loads(opt.with_suffix(".json").read_text())
        return meta["key"] if opt.stat().st_size == meta["size"] else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _optimized_paths(path: Path, key: str) -> tuple[Path | None, Path | None]:
    """(a valid saved optimized graph, or None; where to save one, or None when nowhere is writable)."""
    beside = path.with_name(path.stem + OPTIMIZED_SUFFIX)
    cached = optimized_user_cache(key) / beside.name
    beside_key = _saved_key(beside)
    for opt in (beside, cached):
        if _saved_key(opt) == key:
            return opt, None
    if beside_key is None and os.access(path.parent, os.W_OK):
        return None, beside  # never overwrite another machine's copy beside a shared model
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None, None
    return None, cached if os.access(cached.parent, os.W_OK) else None


def _new_session(path, so, providers, cfg):
    return ort.InferenceSession(str(path), sess_options=so, providers=providers,
                                provider_options=[_provider_options(p, cfg) for p in providers])


def create_session(path: str | os.PathLike, cfg: SessionConfig = SessionConfig(),
                   source_sha256: str | None = None) -> ort.InferenceSession:
    """An InferenceSession for one ONNX file; UserError when the file or the provider is unusable.

    With the file's sha256 (as a verified manifest records it), CPU sessions reuse or save the
    optimized graph; a saved graph that fails to load is ignored and the source graph used.
    """
    providers = resolve_providers(cfg.provider)
    path = Path(path)
    so = session_options(cfg)
    cache = cfg.save_optimized and source_sha256 and providers == [PROVIDER_NAMES["cpu"]]
    key = optimized_key(source_sha256) if cache else ""
    saved, target = _optimized_paths(path, key) if cache else (None, None)
    if saved is not None:
        so_saved = session_options(cfg)
        so_saved.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        try:
            return _new_session(saved, so_saved, providers, cfg)
        except _LOAD_ERRORS:
            target = None  # a damaged cache entry: run the source graph, leave the entry for a later fix
    tmp = None
    if target is not None:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        os.close(fd)
        so.optimized_model_filepath = tmp
    try:
        session = _new_session(path, so, providers, cfg)
    except _LOAD_ERRORS as e:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise UserError(f"{path}: ONNX Runtime cannot load this model ({first})") from None
    if tmp is not None:
        _commit_optimized(Path(tmp), target, key)
    return session


def _commit_optimized(tmp: Path, target: Path, key: str) -> None:
    """Rename the graph ORT just wrote into place, then its key file (the commit marker); best effort."""
    try:
        if tmp.stat().st_size > 0:
            os.replace(tmp, target)
            meta = json.dumps({"key": key, "size": target.stat().st_size, "onnxruntime": ort.__version__})
            fd, tmp_meta = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=".tmp", dir=target.parent)
            with os.fdopen(fd, "w") as f:
                f.write(meta + "\n")
            os.replace(tmp_meta, target.with_suffix(".json"))
    except OSError:
        pass
    finally:
        tmp.unlink(missing_ok=True)
