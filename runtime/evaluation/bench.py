"""Measurement helpers for `gbev bench` (torch-free): timing loops, statistics, machine info, peak RSS.

Latency numbers from a shared or throttled machine drift, so everything here reports distributions
(min / p50 / p90 / p99 / mean / max over n samples) rather than one mean, records the load average
beside them, and a comparison interleaves its two contenders iteration by iteration so drift hits
both alike. `pipeline_bench` drains `Pipeline.stream` (images read from disk and decoded every
iteration); `splat_bench` times splatter backends on the canonical workload against the
matmul-rate bound of `splat.workload`.

`run_pipeline_bench` is the pipeline bench's set-up: open the model, the scene (or one synthetic frame
that the caller's `synthesize` makes: the synthetic world is not the runtime's), the contenders timed
against it (the caller's: torch eager lives on the torch side), then the report. The report's fields,
the torch sections' metadata included, are written here; `write_report` saves it as JSON.
"""

from __future__ import annotations

import itertools
import os
import platform
import resource
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..cpu_features import cpu_model
from ..engine.manifest import sha256_file
from ..engine.ort_session import check_threads, physical_cores
from ..engine.pipeline import Pipeline
from ..engine.result import STAGES
from ..errors import ParameterError, UserError
from ..fileio import atomic_write_bytes
from ..scene.frames import FrameSource, open_source
from ..scene.scene_format import SceneDir
from ..splat import numba_available, onnx_available, resolve_splat, set_splat_threads  # noqa: F401 - re-exported for the CLI
from ..splat.workload import bound_rate, bound_seconds, canonical_workload, time_backend

STAT_KEYS = ("min", "p50", "p90", "p99", "mean", "max")
JSON_FORMAT = "gaussianbev-bench/1"
# Efficiency targets of the canonical splat workload (splat time / matmul bound), per backend.
SPLAT_TARGETS = {"numpy": 10.0, "numba": 4.0}
TORCH_MEASURES = ("decode + preprocess + torch eager (generator, torch rasterizer, BeV head, sigmoid) in "
                  "inference_mode, interleaved with the runtime")
TORCH_BF16_MEASURES = ("decode + preprocess + torch eager under bfloat16 autocast (generator and BeV head; the "
                       "rasterizer and the sigmoid in float32), interleaved with the runtime and torch float32")


def summarize(seconds) -> dict:
    """Statistics of timing samples in milliseconds: min, p50, p90, p99, mean, max and n."""
    a = np.asarray(list(seconds), dtype=np.float64) * 1e3
    if a.size == 0:
        raise ValueError("no samples to summarize")
    out = {"min": float(a.min()), "p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
           "p99": float(np.percentile(a, 99)), "mean": float(a.mean()), "max": float(a.max())}
    out["n"] = int(a.size)
    return out


def peak_rss_mib(status: str = "/proc/self/status") -> float:
    """Peak resident set size of this process so far, MiB: the kernel's VmHWM, this process's own
    high-water mark. Not ru_maxrss, which Linux carries over from the parent through fork and exec (a
    `gbev bench` started from a big process would report that process's peak); ru_maxrss (KiB on
    Linux, bytes on macOS) only where there is no /proc."""
    try:
        with open(status) as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if platform.system() == "Darwin" else rss / 1024.0


def machine_info() -> dict:
    """What a timing depends on: CPU, core counts, load at the start, library versions."""
    import onnxruntime

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    info = {
        "cpu": cpu_model(), "logical_cores": os.cpu_count(), "usable_cores": usable, "physical_cores": physical_cores(),
        "load_avg_1_5_15": load, "platform": platform.platform(), "python": platform.python_version(),
        "numpy": np.__version__, "onnxruntime": onnxruntime.__version__,
    }
    if numba_available():
        import numba

        info["numba"] = numba.__version__
    return info


@dataclass
class Loop:
    """How many measured iterations: exactly `iters`, or as many as fit in `duration` seconds (at least 1)."""

    warmup: int = 2
    iters: int | None = 10
    duration: float | None = None

    def __post_init__(self):
        if self.warmup < 0:
            raise ParameterError("warmup", f"{{name}} must be >= 0, got {self.warmup}")
        if self.iters is not None and self.duration is not None:
            raise ParameterError("iters", "give {name} or a duration, not both")
        if self.iters is None and self.duration is None:
            self.iters = 10
        if self.iters is not None and self.iters < 1:
            raise ParameterError("iters", f"{{name}} must be >= 1, got {self.iters}")
        if self.duration is not None and not self.duration > 0:
            raise ParameterError("duration", f"{{name}} must be > 0 seconds, got {self.duration}")

    def run(self, step: Callable[[int], None]) -> int:
        """Call step(i) for the warm-up (i < 0) and the measured iterations (i >= 0); returns their count."""
        for i in range(-self.warmup, 0):
            step(i)
        t_end = time.perf_counter() + (self.duration or 0.0)
        i = 0
        while (i < self.iters) if self.iters is not None else (i == 0 or time.perf_counter() < t_end):
            step(i)
            i += 1
        return i


@dataclass
class PipelineSamples:
    stages: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STAGES})
    e2e: list[float] = field(default_factory=list)  # wall time of one streamed frame (decode .. postprocess)
    torch: list[float] = field(default_factory=list)  # decode + preprocess + torch eager forward
    torch_bf16: list[float] = field(default_factory=list)  # the same under bfloat16 autocast
    last: object = None  # the last BevResult
    torch_probs: np.ndarray | None = None
    torch_bf16_probs: np.ndarray | None = None


def pipeline_bench(pipe: Pipeline, source: SceneDir | FrameSource, loop: Loop,
                   torch_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
                   torch_bf16_fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
                   ) -> PipelineSamples:
    """Drain `pipe.stream` over the source's frames (cycled, decoded inline so decode is timed each
    iteration); with `torch_fn` (and `torch_bf16_fn`), interleave them: one iteration of each per round.

    The torch side of an iteration decodes the same frame with the same code and preprocesses it
    with the same function, then calls torch_fn(images, K, cam2ego) -> probs: both sides are timed
    end to end from the files on disk.
    """
    src = open_source(source)
    n = len(src)
    if not n:
        raise UserError(f"{getattr(src, 'root', source)}: scene dir has no frames")
    s = PipelineSamples()
    frames = pipe.stream(src, frames=(i % n for i in itertools.count(-loop.warmup)), workers=0)

    def step(i: int) -> None:
        t0 = time.perf_counter()
        fr = next(frames)
        e2e = time.perf_counter() - t0
        if not fr.ok:
            raise UserError(f"frame {fr.frame_id}: {fr.error}")
        torch_runs = []
        for fn in (torch_fn, torch_bf16_fn):
            if fn is not None:
                t1 = time.perf_counter()
                x, k, cam2ego = pipe.preprocess(src.load_images(fr.index), src.calib(fr.index))
                probs = fn(x, k, cam2ego)
                torch_runs.append((time.perf_counter() - t1, probs))
            else:
                torch_runs.append(None)
        if i < 0:
            return
        for name in STAGES:
            s.stages[name].append(fr.timings[name])
        s.e2e.append(e2e)
        s.last = fr.result
        if torch_runs[0] is not None:
            s.torch.append(torch_runs[0][0])
            s.torch_probs = torch_runs[0][1]
        if torch_runs[1] is not None:
            s.torch_bf16.append(torch_runs[1][0])
            s.torch_bf16_probs = torch_runs[1][1]

    loop.run(step)
    return s


def pipeline_report(s: PipelineSamples) -> dict:
    """Stage and end-to-end statistics, fps, the torch comparison when there is one."""
    compute = [e - d for e, d in zip(s.e2e, s.stages["decode"])]
    e2e = summarize(s.e2e)
    out = {
        "stages": {name: summarize(v) for name, v in s.stages.items()},
        "e2e": e2e,
        "compute": summarize(compute),  # e2e without decode
        "fps": 1e3 / e2e["mean"],
        "fps_p50": 1e3 / e2e["p50"],
        "iterations": len(s.e2e),
    }
    if s.torch:
        t = summarize(s.torch)
        out["torch"] = {
            "e2e": t, "speedup_p50": t["p50"] / e2e["p50"], "speedup_mean": t["mean"] / e2e["mean"],
            "max_abs_diff_probs": float(np.max(np.abs(s.torch_probs - s.last.probs))),
        }
    if s.torch_bf16:
        t = summarize(s.torch_bf16)
        out["torch_bf16"] = {
            "e2e": t, "speedup_p50": t["p50"] / e2e["p50"], "speedup_mean": t["mean"] / e2e["mean"],
            "max_abs_diff_probs": float(np.max(np.abs(s.torch_bf16_probs - s.last.probs))),
        }
        if s.torch_probs is not None:
            out["torch_bf16"]["max_abs_diff_probs_vs_torch"] = float(np.max(np.abs(s.torch_bf16_probs - s.torch_probs)))
            out["torch"]["bf16_speedup_p50"] = out["torch"]["e2e"]["p50"] / t["p50"]  # torch fp32 / torch bf16
    return out


def splat_bench(backends: list[str], loop: Loop, seed: int = 0, rate_seconds: float = 0.5, threads: int = 1) -> dict:
    """Each backend on the canonical workload with `threads` threads: wall and CPU time, pairs P,
    matmul rate R on the same number of threads, bound 2 P C / R, ratio p50 / bound.

    R is `splat.workload.bound_rate`: NumPy's float32 matmul with its OpenBLAS switched to `threads`
    threads (fastest of many short repeats), or `threads` x the one-thread rate when that is higher
    (multi-threaded BLAS collapses on busy cores: `matmul_contended`). The CPU-time ratio
    (`cpu_ratio_p50`: process CPU time against the one-thread bound) is the figure least affected by
    other jobs.
    """
    w = canonical_workload(seed)
    br = bound_rate(rate_seconds, threads=threads)
    rate, rate1 = br["rate"], br["one_thread"]
    c = w.features.shape[1]
    out = {"workload": {"seed": seed, "gaussians": int(w.positions.shape[0]), "channels": int(c),
                        "bev_hw": list(w.grid.shape), "resolution_m": w.grid.resolution},
           "threads": threads, "matmul_gflops": rate / 1e9, "matmul_threads": threads,
           "matmul_gflops_per_core": br["per_thread"] / 1e9, "matmul_gflops_measured": br["measured"] / 1e9,
           "matmul_gflops_1_thread": rate1 / 1e9, "matmul_contended": br["contended"], "backends": {}}
    for name in backends:
        timing = time_backend(name, w, loop.run, threads=threads)
        times, cpu, stats = timing.wall, timing.cpu, [timing.stats]
        pairs = stats[-1].pairs_composited
        bound = bound_seconds(pairs, c, rate)
        t, tc = summarize(times), summarize(cpu)
        out["backends"][name] = {
            "time": t, "cpu": tc, "pairs": int(pairs), "bound_ms": bound * 1e3, "ratio_p50": t["p50"] / (bound * 1e3),
            "cpu_ratio_p50": tc["p50"] / (bound_seconds(pairs, c, rate1) * 1e3),
            "target_ratio": SPLAT_TARGETS.get(name),
            "met": t["p50"] / (bound * 1e3) <= SPLAT_TARGETS.get(name, float("inf")),
        }
    return out


def base_report(command: list[str]) -> dict:
    """Fields every bench report starts with: format, the command, the time, the machine."""
    return {"format": JSON_FORMAT, "command": list(command), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "machine": machine_info()}


def pipeline_bench_report(pipe: Pipeline, scene: SceneDir, loop: Loop, command: list[str], weights: str = "checkpoint",
                          scene_label: str | None = None, torch_fn=None, torch_meta: dict | None = None,
                          torch_bf16_fn=None, torch_bf16_meta: dict | None = None) -> dict:
    """The `gaussianbev-bench/1` pipeline report: time the pipeline (and torch_fn, torch_bf16_fn,
    interleaved) on `scene`.

    `weights` says where the model's weights come from ("checkpoint", "random"); `torch_meta` is merged
    into the report's `torch` section (threads, checkpoint, what it measures), `torch_bf16_meta` into
    `torch_bf16` (the same under bfloat16 autocast).
    """
    splat_threads = pipe.splat_threads  # the pipeline gave the compiled splatter its threads
    samples = pipeline_bench(pipe, scene, loop, torch_fn, torch_bf16_fn)
    res = samples.last
    cam = scene.calib.cameras[0]
    m = pipe.manifest
    rep = {
        **base_report(command),
        "kind": "pipeline",
        "model": {"dir": str(pipe.model_dir), "preset": m.config.get("name", "?"), "weights": weights,
                  "input_hw": list(pipe.input_hw), "cameras": len(scene.calib.cameras),
                 "camera_wh": [cam.width, cam.height],
                  "gaussians": res.num_gaussians, "embed_dim": m.embed_dim, "bev_hw": list(m.bev_grid.shape),
                  "backbone": m.config.get("backbone"), "precision": m.precisions},
        "settings": {"provider": pipe.session_config.provider, "providers": list(pipe.providers),
                     "threads": pipe.threads,
                     "engine": getattr(pipe, "engine", "onnxruntime"),
                     "splat_threads": splat_threads, "splat": pipe.splat_backend,
                     "allow_spinning": pipe.session_config.allow_spinning, "warmup": loop.warmup, "iters": loop.iters,
                     "duration": loop.duration,
                     "decode": "images read from disk and decoded every iteration (page-cached reads)",
                     "scene": scene_label or str(scene.root), "frames": len(scene.frame_ids)},
        **pipeline_report(samples),
        "splat_stats": res.splat_stats,
        "peak_rss_mib": peak_rss_mib(),
    }
    if "torch" in rep and torch_meta:
        rep["torch"].update(torch_meta)
    if "torch_bf16" in rep and torch_bf16_meta:
        rep["torch_bf16"].update(torch_bf16_meta)
    return rep


def splat_bench_report(backends: list[str], loop: Loop, command: list[str], seed: int = 0,
                       threads: int | None = None) -> dict:
    """The `gaussianbev-bench/1` splat-only report: `splat_bench` of each backend plus settings and RSS."""
    n_threads = check_threads(threads) or physical_cores()
    splat_threads = set_splat_threads("numba", n_threads) if "numba" in backends else None
    rep = {**base_report(command), "kind": "splat-only",
           "settings": {"warmup": loop.warmup, "iters": loop.iters, "duration": loop.duration,
                        "splat_threads": splat_threads},
           **splat_bench(backends, loop, seed=seed, threads=n_threads)}
    rep["peak_rss_mib"] = peak_rss_mib()
    return rep


def source_checkpoint(model_dir: Path, manifest) -> Path | None:
    """The checkpoint a model dir was exported from, as its manifest names it (`versions.source.checkpoint`):
    relative to the dir's parent (a `gbev export` beside its checkpoint, a `gbev quantize` output) or inside
    the dir (the shipped default model keeps its model.pt there); None when neither is a file.

    Loading a checkpoint unpickles it, so it is used only when a sha256 of the manifest covers it
    (`versions.source.sha256`, which `gbev export` records and `gbev quantize` carries over, or its entry in
    `files`) and its bytes match: otherwise a ParameterError naming `ckpt` (the caller's explicit choice)."""
    source = manifest.versions.get("source") or {}
    name = source.get("checkpoint")
    if not name:
        return None
    path = next((p for p in (model_dir.parent / name, model_dir / name) if p.is_file()), None)
    if path is None:
        return None
    digest = source.get("sha256") or (manifest.files.get(name) if path == model_dir / name else None)
    where = model_dir / "manifest.json"
    if not isinstance(digest, str):
        raise ParameterError("ckpt", f"{path}: {where} holds no sha256 of it (exported before checkpoints were "
                                     "recorded), so it is not loaded unasked; pass {name} to time torch on it")
    if sha256_file(path) != digest:
        raise ParameterError("ckpt", f"{path}: sha256 does not match the one in {where} (modified or corrupt); "
                                     "not loaded; pass {name} to time torch on a checkpoint of your choice")
    return path


def torch_meta(threads: int, checkpoint) -> dict:
    """The report's `torch` section beside its timings: threads, the checkpoint, what was measured."""
    return {"threads": threads, "checkpoint": str(checkpoint), "measures": TORCH_MEASURES}


def torch_bf16_meta(threads: int, onednn: bool) -> dict:
    """The report's `torch_bf16` section beside its timings: threads, the autocast, oneDNN, what was measured."""
    return {"threads": threads, "autocast": "torch.autocast('cpu', dtype=torch.bfloat16)", "onednn": bool(onednn),
            "measures": TORCH_BF16_MEASURES}


@dataclass
class Contender:
    """A function timed against the pipeline, interleaved with it: fn(images, K, cam2ego) -> probs (on the
    pipeline's preprocessed arrays), and the fields its report section gets (`torch_meta`)."""

    fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
    meta: dict


def _no_status(text: str) -> AbstractContextManager:
    return nullcontext()


def bench_scene(scene_dir, workdir, synthesize: Callable[[Path], str] | None = None,
                status: Callable[[str], AbstractContextManager] = _no_status) -> tuple[SceneDir, str]:
    """(the scene dir to time, its label in the report): `scene_dir`, or for None the frame that
    `synthesize(path)` writes under `workdir` (it returns the label); UserError for a scene without frames."""
    label = str(scene_dir)
    if scene_dir is None:
        if synthesize is None:
            raise ParameterError("scene_dir", "{name} is required (no synthesize function to make a frame)")
        scene_dir = Path(workdir) / "synthetic_scene"
        with status("generating a synthetic frame"):
            label = synthesize(scene_dir)
    scene = SceneDir(scene_dir)
    if not scene.frame_ids:
        raise UserError(f"{scene_dir}: scene dir has no frames")
    return scene, label


def run_pipeline_bench(model, loop: Loop, command: list[str], *, workdir=None, scene_dir=None,
                       weights: str = "checkpoint", provider: str = "cpu", threads: int | None = None,
                       splat: str = "auto", engine: str = "onnxruntime", spin: bool | None = None,
                       synthesize: Callable[[Path], str] | None = None,
                       contenders: Callable[[Pipeline], tuple[Contender | None, Contender | None]] | None = None,
                       status: Callable[[str], AbstractContextManager] = _no_status) -> dict:
    """`gbev bench`'s pipeline report, set-up included: open `model` (spin: ONNX Runtime worker
    spinning, None = the pipeline's default), the scene (`bench_scene`), `contenders(pipe)` -> (torch
    eager, torch bf16) or None each, and time them interleaved (`pipeline_bench_report`). `status(text)`
    is a context manager shown while a long step runs (a rich console status)."""
    session = {} if spin is None else {"allow_spinning": spin}
    pipe = Pipeline.open(model, provider=provider, threads=threads, splat=splat, engine=engine, **session)
    scene, label = bench_scene(scene_dir, workdir, synthesize, status)
    eager, bf16 = contenders(pipe) if contenders is not None else (None, None)
    what = ("runtime, torch eager float32" + (" and torch bf16 autocast" if bf16 else "") + ", interleaved"
            if eager else "the runtime")
    with status(f"timing {what}"):
        return pipeline_bench_report(pipe, scene, loop, command, weights, label, eager and eager.fn,
                                     eager and eager.meta, torch_bf16_fn=bf16 and bf16.fn,
                                     torch_bf16_meta=bf16 and bf16.meta)


def write_report(path, rep: dict) -> None:
    """Write a report as indented JSON, atomically; UserError naming the file when it cannot be written."""
    import json

    try:
        atomic_write_bytes(path, (json.dumps(rep, indent=2) + "\n").encode())
    except OSError as e:
        raise UserError(f"{path}: cannot write ({e.strerror or e})") from None
