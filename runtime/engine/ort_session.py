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
  the paper preset. It goes under the user cache dir only (`$XDG_CACHE_HOME/gaussianbev/ort-optimized/
  <key>/generator.ort-opt.onnx` + a `.json` key file, `~/.cache` without XDG_CACHE_HOME), never into
  the model dir or the installed package (which may be read-only, shared, or packaged into a wheel);
  the key (source sha256, onnxruntime version, CPU flags) decides whether a saved copy is meant for
  this process, and the sha256 of the saved bytes (also in the key file) whether it is still what ORT
  wrote: a copy that fails it is rewritten (or, where it cannot be, the source graph runs), with one
  warning per file per process. The verified bytes are what ORT loads (no re-read after the check).
- TensorRT engines are cached under `SessionConfig.cache_dir/<key>/`, the key covering the source
  graph's full sha256, the onnxruntime and TensorRT versions, the provider list and options, so no
  other model, version or option set can pick them up; a record of the engine files' sha256s is
  checked before each session starts, and a file that fails it (or that no session of ours wrote)
  is deleted so TensorRT rebuilds it.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import logging
import operator
import os
import platform
import sys
import tempfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from ..user_cache import cache_home, user_cache_dir


def _user_cache_writable() -> bool:
    """Whether the user cache dir (or the nearest folder that exists on its path) takes writes."""
    p = cache_home()
    while not p.exists() and p.parent != p:
        p = p.parent
    return p.is_dir() and os.access(p, os.W_OK)


# ORT keeps a telemetry device id in the user cache dir; where it cannot (read-only, a file in the way) its
# import prints a coloured `Failed to persist telemetry device ID` line of its own: it is told not to try.
if "onnxruntime" not in sys.modules and not _user_cache_writable():
    os.environ.setdefault("ORT_DISABLE_TELEMETRY", "1")

import onnxruntime as ort  # noqa: E402
from onnxruntime.capi import onnxruntime_pybind11_state as _ort_state  # noqa: E402

from ..errors import ParameterError, UserError, warn  # noqa: E402

log = logging.getLogger(__name__)
_warned: set[tuple[str, str]] = set()


def _warn_once(path: Path, problem: str, action: str) -> None:
    """One line on stderr per file and problem per process (logging, not warnings: no source line, no
    traceback, and an application that configures logging routes it)."""
    if (str(path), problem) not in _warned:
        _warned.add((str(path), problem))
        log.warning("%s: %s; %s", path, problem, action)


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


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
            cores.add((topo.joinpath("physical_package_id").read_text().strip(),
                       topo.joinpath("core_id").read_text().strip()))
        except OSError:
            return max(1, len(cpus))
    return max(1, len(cores))


def logical_cores() -> int:
    """Logical CPUs this process may run on (its affinity; os.cpu_count() elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


THREADS_CAP = 4  # `threads` above this many times the logical cores is refused (4096 on 2 cores: 30 s a frame)
_warned_threads: set[int] = set()


def check_threads(threads, param: str = "threads") -> int | None:
    """`threads` as an int (None stays None: the physical cores), checked where a value enters (the CLI's
    --threads, `SessionConfig`): a ParameterError for a non-integer, a count under 1 or over THREADS_CAP x
    the logical cores; one warning per count above the logical cores (the threads then contend)."""
    if threads is None:
        return None
    try:
        if isinstance(threads, bool):
            raise TypeError
        count = operator.index(threads)  # int, numpy integers; not 1.5, not "2"
    except TypeError:
        raise ParameterError(param, f"{{name}} must be a whole number >= 1, got {threads!r}") from None
    if count < 1:
        raise ParameterError(param, f"{{name}} must be >= 1, got {count}")
    cores = logical_cores()
    if count > THREADS_CAP * cores:
        raise ParameterError(param, f"{{name}} {count} is over {THREADS_CAP}x the {cores} logical cores here (at "
                                    f"most {THREADS_CAP * cores}; the default is the {physical_cores()} physical "
                                   "cores)")
    if count > cores and count not in _warned_threads:
        _warned_threads.add(count)
        warn(f"{count} threads on {cores} logical cores: the threads contend and each frame runs slower (the "
             f"default is the {physical_cores()} physical cores)")
    return count


def resolve_providers(provider: str = "cpu") -> list[str]:
    """ORT provider list for a `--provider` choice, best first, with CPU as the fallback."""
    available = ort.get_available_providers()
    if provider == "auto":
        chosen = next(p for p in AUTO_ORDER if PROVIDER_NAMES[p] in available or p == "cpu")
    elif provider in PROVIDER_NAMES:
        chosen = provider
    else:
        raise UnknownProviderError("provider", f"unknown provider {provider!r} ({{name}}: choose from "
                                               f"{', '.join(PROVIDER_CHOICES)})")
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

    def __post_init__(self):
        object.__setattr__(self, "threads", check_threads(self.threads))

    @property
    def intra_op_threads(self) -> int:
        return self.threads if self.threads else physical_cores()


def session_options(cfg: SessionConfig) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = cfg.intra_op_threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if cfg.allow_spinning else "0")
    so.log_severity_level = 3  # errors only: ORT's warnings about unused initializers are noise here
    return so


def _provider_options(name: str, cfg: SessionConfig, source_sha256: str, providers: list[str]) -> dict:
    if name == "TensorrtExecutionProvider" and cfg.cache_dir:
        return tensorrt_options(cfg.cache_dir, source_sha256, providers)
    return {}


# -- TensorRT engine cache --------------------------------------------------------------------------
TENSORRT_OPTIONS = {"trt_engine_cache_enable": "True"}
ENGINE_RECORD = "gaussianbev-engines.json"  # {name: {size, mtime_ns, sha256}} of the files in one cache dir
ENGINE_RECORD_FORMAT = "gaussianbev-trt-cache/1"


@functools.lru_cache(maxsize=1)
def _tensorrt_version() -> str:
    """The TensorRT that builds the engines: the pip wheel's version, else libnvinfer's own, else unknown."""
    for dist in ("tensorrt", "tensorrt-cu12", "tensorrt-cu11", "tensorrt-libs", "tensorrt-cu12-libs"):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    for lib in ("libnvinfer.so.10", "libnvinfer.so.8", "libnvinfer.so"):
        try:
            return str(ctypes.CDLL(lib).getInferLibVersion())
        except (OSError, AttributeError):
            continue
    return "unknown"


def engine_cache_key(source_sha256: str, options: dict, providers: list[str]) -> str:
    """What TensorRT engines depend on: the graph (full sha256), onnxruntime, TensorRT, the providers and
    their options (less the cache path itself). A change of any gives another cache dir."""
    text = json.dumps({
        "source": source_sha256, "onnxruntime": ort.__version__, "tensorrt": _tensorrt_version(),
        "providers": list(providers),
        "options": {str(k): str(v) for k, v in options.items() if k != "trt_engine_cache_path"},
    }, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def tensorrt_options(cache_dir: str | os.PathLike, source_sha256: str, providers: list[str]) -> dict:
    """TensorRT provider options with the engine cache in `cache_dir/<key>/`, checked first (verify_engine_cache);
    without the cache (engines built in memory) when that dir is unusable or holds a bad file it cannot delete."""
    path = Path(cache_dir) / engine_cache_key(source_sha256, TENSORRT_OPTIONS, providers)[:24]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        _warn_once(path, "TensorRT engine cache dir cannot be created", "building engines without a cache")
        return {}
    if not verify_engine_cache(path):
        return {}
    return {**TENSORRT_OPTIONS, "trt_engine_cache_path": str(path)}


def _engine_files(cache: Path) -> dict[str, os.stat_result]:
    """Every file in an engine cache dir but our record and its temp files: whatever is there, ORT may load."""
    try:
        entries = list(os.scandir(cache))
    except OSError:
        return {}
    return {e.name: e.stat() for e in entries if e.is_file(follow_symlinks=False) and e.name != ENGINE_RECORD
            and not e.name.startswith(f".{ENGINE_RECORD}.")}


def _read_engine_record(cache: Path) -> dict:
    try:
        d = json.loads((cache / ENGINE_RECORD).read_text())
        files = d["files"] if d.get("format") == ENGINE_RECORD_FORMAT else {}
        return {str(k): dict(v) for k, v in files.items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def verify_engine_cache(cache: str | os.PathLike) -> bool:
    """Check every file in an engine cache dir against the record; delete those that fail or are unrecorded.

    A deleted engine is rebuilt by TensorRT (slow, correct). False when a bad file cannot be deleted:
    the caller then runs without the cache, so the bad file is never loaded.
    """
    cache = Path(cache)
    record = _read_engine_record(cache)
    usable = True
    for name, st in sorted(_engine_files(cache).items()):
        f = cache / name
        entry = record.get(name)
        try:
            ok = entry is not None and st.st_size == entry.get("size") and _sha256_file(f) == entry.get("sha256")
        except OSError:
            ok = False
        if ok:
            continue
        why = "not in the engine record" if entry is None else "does not match its sha256 in the engine record"
        try:
            f.unlink(missing_ok=True)
            _warn_once(f, f"TensorRT engine cache file {why} (modified, corrupt or half-written)",
                       "deleted it, TensorRT rebuilds it")
        except OSError:
            usable = False
            _warn_once(f, f"TensorRT engine cache file {why} and cannot be deleted",
                       "building engines without the cache")
    return usable


def record_engine_cache(cache: str | os.PathLike) -> None:
    """Write the sha256 of every file now in an engine cache dir (unchanged files keep their digest); best effort."""
    cache = Path(cache)
    old = _read_engine_record(cache)
    files = {}
    try:
        for name, st in sorted(_engine_files(cache).items()):
            prev = old.get(name)
            if (prev and prev.get("size") == st.st_size and prev.get("mtime_ns") == st.st_mtime_ns
                    and prev.get("sha256")):
                digest = prev["sha256"]
            else:
                digest = _sha256_file(cache / name)
            files[name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": digest}
        text = json.dumps({"format": ENGINE_RECORD_FORMAT, "onnxruntime": ort.__version__, "files": files}, indent=1)
        fd, tmp = tempfile.mkstemp(prefix=f".{ENGINE_RECORD}.", suffix=".tmp", dir=cache)
        with os.fdopen(fd, "w") as f:
            f.write(text + "\n")
        os.replace(tmp, cache / ENGINE_RECORD)
    except OSError:
        pass


def _snapshot(cache: Path) -> tuple:
    return tuple(sorted((n, st.st_size, st.st_mtime_ns) for n, st in _engine_files(cache).items()))


def _record_engines_as_written(session: ort.InferenceSession, cache: Path) -> None:
    """Record the engines ORT writes: after creation (static shapes build then) and after any run that
    changed the dir (dynamic shapes build, or rebuild for a new profile, on a run)."""
    record_engine_cache(cache)
    state = {"seen": _snapshot(cache)}
    run = session.run

    def run_and_record(*args, **kwargs):
        out = run(*args, **kwargs)
        now = _snapshot(cache)
        if now != state["seen"]:
            record_engine_cache(cache)
            state["seen"] = now
        return out

    session.run = run_and_record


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
    return user_cache_dir("ort-optimized", key[:24])


def _read_saved(opt: Path, key: str) -> tuple[str, bytes | None]:
    """("absent" | "other" (another key) | "damaged" | "ok", the graph's bytes when ok) of a saved copy.

    Only a copy with this process's key is read and hashed; the bytes returned are the ones checked.
    """
    try:
        meta = json.loads(opt.with_suffix(".json").read_text())
        saved_key, size, digest = meta["key"], meta["size"], meta["sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return "absent", None  # no key file, an incomplete one, or one from before sha256s were recorded
    if saved_key != key:
        return "other", None
    try:
        data = opt.read_bytes()
    except OSError:
        return "absent", None
    if len(data) != size or _sha256_bytes(data) != digest:
        return "damaged", None
    return "ok", data


def _optimized_paths(path: Path, key: str) -> tuple[bytes | None, Path | None]:
    """(a verified saved optimized graph's bytes, or None; where to save one, or None when the user cache
    dir is not writable). Only the user cache dir is used: nothing is written beside the model."""
    cached = optimized_user_cache(key) / (path.stem + OPTIMIZED_SUFFIX)
    state, data = _read_saved(cached, key)
    if data is not None:
        return data, None
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        target = cached if os.access(cached.parent, os.W_OK) else None
    except OSError:
        target = None
    if state == "damaged":
        _warn_once(cached, "saved optimized graph does not match the sha256 in its key file (modified or corrupt)",
                   "rewriting it" if target is not None else f"running {path.name} (nowhere writable to regenerate it)")
    return None, target


def _new_session(model, so, providers, provider_options):
    return ort.InferenceSession(model, sess_options=so, providers=providers, provider_options=provider_options)


def create_session(path: str | os.PathLike, cfg: SessionConfig = SessionConfig(),
                   source_sha256: str | None = None) -> ort.InferenceSession:
    """An InferenceSession for one ONNX file; UserError when the file or the provider is unusable.

    With the file's sha256 (as a verified manifest records it), CPU sessions reuse or save the
    optimized graph, loading a saved one only after its own sha256 checked out; a saved graph that
    still fails to load is ignored and the source graph used. TensorRT sessions get an engine cache
    keyed by that sha256 (hashed here when not given) and checked against its record.
    """
    providers = resolve_providers(cfg.provider)
    path = Path(path)
    so = session_options(cfg)
    trt_cache = None
    if PROVIDER_NAMES["tensorrt"] in providers and cfg.cache_dir:
        if source_sha256 is None:
            try:
                source_sha256 = _sha256_file(path)
            except OSError:
                source_sha256 = ""  # ORT names the missing file below
        options = [_provider_options(p, cfg, source_sha256, providers) for p in providers]
        trt_cache = next((Path(o["trt_engine_cache_path"]) for o in options if "trt_engine_cache_path" in o), None)
    else:
        options = [{} for _ in providers]
    cache = cfg.save_optimized and source_sha256 and providers == [PROVIDER_NAMES["cpu"]]
    key = optimized_key(source_sha256) if cache else ""
    saved, target = _optimized_paths(path, key) if cache else (None, None)
    if saved is not None:
        so_saved = session_options(cfg)
        so_saved.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        try:
            return _new_session(saved, so_saved, providers, options)
        except _LOAD_ERRORS:
            target = None  # verified bytes ORT cannot load: run the source graph, leave the entry for a later fix
    tmp = None
    if target is not None and not _cache_unwritable:
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
            os.close(fd)
            so.optimized_model_filepath = tmp
        except OSError as e:
            _cache_write_failed(target, e.strerror or str(e))
            tmp = None
    try:
        session = _new_session(str(path), so, providers, options)
    except _LOAD_ERRORS as e:
        if tmp is None:
            raise _cannot_load(path, e) from None
        # ORT could not write the optimized graph into the cache (a full disk comes back as INVALID_PROTOBUF,
        # "Protobuf serialization failed"): the cache is at fault, not the model, unless it fails without it
        why = _write_probe(Path(tmp), path) or _first_line(e)
        Path(tmp).unlink(missing_ok=True)
        try:
            session = _new_session(str(path), session_options(cfg), providers, options)
        except _LOAD_ERRORS as e2:
            raise _cannot_load(path, e2) from None
        _cache_write_failed(target, why)
        tmp = None
    if tmp is not None:
        _commit_optimized(Path(tmp), target, key)
    if trt_cache is not None:
        _record_engines_as_written(session, trt_cache)
    return session


def _first_line(e: BaseException) -> str:
    return str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__


def _cannot_load(path: Path, e: BaseException) -> UserError:
    return UserError(f"{path}: ONNX Runtime cannot load this model ({_first_line(e)})")


_cache_unwritable = False  # set by the first failed cache write: the process runs without the cache from then


def _cache_write_failed(target: Path, why: str) -> None:
    """One warning per process for a user cache that takes no write (full disk, quota, I/O error); later
    sessions no longer try it. The model runs from its source graph, as without a cache."""
    global _cache_unwritable
    _cache_unwritable = True
    _warn_once(target.parent.parent, f"cannot save optimized graphs in the user cache ({why})",
               "running without the cache (set XDG_CACHE_HOME to a writable place with room to use one)")


def _write_probe(tmp: Path, source: Path) -> str | None:
    """Why the cache dir takes no write of a graph's size (`No space left on device`), or None if it does."""
    try:
        size = min(source.stat().st_size, 64 << 20)
        with open(tmp, "wb") as f:
            for _ in range(0, size, 1 << 20):
                f.write(bytes(1 << 20))
            f.flush()
            os.fsync(f.fileno())
        return None
    except OSError as e:
        return e.strerror or str(e)


def _commit_optimized(tmp: Path, target: Path, key: str) -> None:
    """Hash the graph ORT just wrote, rename it into place, then its key file (the commit marker); a write that
    fails (no room, quota, I/O error) is one warning and the next sessions run without the cache."""
    try:
        data = tmp.read_bytes()
        if data:
            target.with_suffix(".json").unlink(missing_ok=True)  # a reader in between sees no copy, not a bad one
            os.replace(tmp, target)
            meta = json.dumps({"key": key, "size": len(data), "sha256": _sha256_bytes(data),
                               "onnxruntime": ort.__version__})
            fd, tmp_meta = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=".tmp", dir=target.parent)
            with os.fdopen(fd, "w") as f:
                f.write(meta + "\n")
            os.replace(tmp_meta, target.with_suffix(".json"))
    except OSError as e:
        if not target.with_suffix(".json").exists():  # without its key file (the commit marker) a copy is unused
            try:
                target.unlink(missing_ok=True)
            except OSError:
                pass
        _cache_write_failed(target, e.strerror or str(e))
    finally:
        tmp.unlink(missing_ok=True)
