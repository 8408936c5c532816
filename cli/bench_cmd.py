"""`gbev bench`: latency of the torch-free pipeline per stage, optionally against torch eager, or of the
splatter alone on the canonical workload.

The reports are built by `runtime/bench.py` (the pipeline bench drains `Pipeline.stream`); this module
picks the model (a model dir, the default model, or a random-weight export of a preset made in a
child process so torch never inflates the bench's RSS), prints the tables and writes the JSON.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.errors import UserError

from .options import (
    ENGINE_DEFAULT,
    PRECISION_DEFAULT,
    PROVIDER_DEFAULT,
    SPLAT_DEFAULT,
    Engine,
    Model,
    Precision,
    Provider,
    Splat,
    Threads,
)


def _export_random(preset: str, root: Path, console) -> tuple[Path, Path]:
    """A random-weight export of `preset` made in a child process (torch never enters this one)."""
    from gaussianbev.export.random_export import export_random_in_child

    ckpt, model_dir, seconds = export_random_in_child(preset, root, console.status)
    console.print(f"exported random-weight '{preset}' model in {seconds:.0f} s", highlight=False)
    return ckpt, model_dir


def source_checkpoint(model_dir: Path, manifest) -> Path | None:
    """The checkpoint a model dir was exported from, as its manifest names it (`versions.source.checkpoint`):
    relative to the dir's parent (a `gbev export` beside its checkpoint, a `gbev quantize` output) or inside
    the dir (the shipped default model keeps its model.pt there); None when neither is a file."""
    name = (manifest.versions.get("source") or {}).get("checkpoint")
    if not name:
        return None
    return next((p for p in (model_dir.parent / name, model_dir / name) if p.is_file()), None)


def same_config(cfg, manifest_config: dict) -> bool:
    """Whether a checkpoint's ModelConfig is the manifest's, compared as ModelConfigs: keys added to
    ModelConfig after the export (bev_fine_skip, dice_weight, ...) take their defaults on both sides."""
    from gaussianbev.config import ModelConfig  # torch-free

    try:
        return ModelConfig.from_dict(manifest_config) == cfg
    except (ValueError, TypeError, KeyError):
        return False


def _torch_eager(pipe, ckpt: Path | None):
    """The checkpoint the model dir was exported from (--ckpt, else the manifest's source checkpoint), in torch."""
    from gaussianbev.export.bench_torch import TorchEager

    if ckpt is None:
        ckpt = source_checkpoint(pipe.model_dir, pipe.manifest)
        if ckpt is None:
            raise UserError(f"--compare-torch needs the checkpoint {pipe.model_dir} was exported from: pass --ckpt")
    fn = TorchEager(ckpt, pipe.threads)
    if not same_config(fn.cfg, pipe.manifest.config):
        raise UserError(f"{ckpt}: its model config differs from the one {pipe.model_dir} was exported from")
    return fn, {"threads": fn.threads, "checkpoint": str(ckpt),
                "measures": "decode + preprocess + torch eager (generator, torch rasterizer, BeV head, "
                            "sigmoid) in inference_mode, interleaved with the runtime"}


def _torch_bf16(fn) -> tuple:
    """The same torch model under bfloat16 autocast (generator and BeV head; rasterizer in float32)."""
    import torch

    bf = fn.with_bf16()
    cpu_bf16 = getattr(torch.backends.mkldnn, "is_available", lambda: False)()
    return bf, {"threads": bf.threads, "autocast": "torch.autocast('cpu', dtype=torch.bfloat16)",
                "onednn": bool(cpu_bf16),
                "measures": "decode + preprocess + torch eager under bfloat16 autocast (generator and BeV head; "
                            "the rasterizer and the sigmoid in float32), interleaved with the runtime and torch "
                            "float32"}


def _write_json(path: Path, rep: dict) -> None:
    import json

    from gaussianbev.runtime.fileio import atomic_write_bytes

    try:
        atomic_write_bytes(path, (json.dumps(rep, indent=2) + "\n").encode())
    except OSError as e:
        raise UserError(f"{path}: cannot write ({e.strerror or e})") from None


def bench(
    model: Model = None,
    precision: Precision = PRECISION_DEFAULT,
    preset: Annotated[str | None, typer.Option("--preset", help="paper or tiny: export a random-weight model of it "
                                               "first.")] = None,
    ckpt: Annotated[Path | None, typer.Option("--ckpt", help="Checkpoint of --model for --compare-torch "
                                              "(default: the export's source checkpoint, beside or inside the model dir).")] = None,
    scene_dir: Annotated[Path | None, typer.Option("--scene-dir", help="Frames to run (default: one synthetic "
                                                   "frame).")] = None,
    warmup: Annotated[int, typer.Option("--warmup", help="Unmeasured iterations first.")] = 2,
    iters: Annotated[int | None, typer.Option("--iters", help="Measured iterations (default 10).")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Measure for this many seconds instead of "
                                                   "--iters.")] = None,
    threads: Threads = None,
    splat: Splat = SPLAT_DEFAULT,
    provider: Provider = PROVIDER_DEFAULT,
    engine: Engine = ENGINE_DEFAULT,
    spin: Annotated[bool | None, typer.Option("--spin/--no-spin", help="ONNX Runtime worker spinning "
                                              "(default: the pipeline's default).")] = None,
    compare_torch: Annotated[bool, typer.Option("--compare-torch", help="Also time torch eager on the same weights "
                                                "and inputs, in float32 and under bfloat16 autocast.")] = False,
    torch_bf16: Annotated[bool | None, typer.Option("--torch-bf16/--no-torch-bf16", help="With --compare-torch, "
                                                    "also time torch under bfloat16 autocast (default: where "
                                                    "bfloat16 is native, AVX-512-BF16 / AMX; elsewhere it is "
                                                    "emulated and no baseline anyone would ship).")] = None,
    splat_only: Annotated[bool, typer.Option("--splat-only", help="Time the splatter alone on the canonical "
                                             "workload.")] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the --splat-only workload.")] = 0,
    json_out: Annotated[Path | None, typer.Option("--json", help="Write every figure to this JSON file.")] = None,
) -> None:
    """Time the runtime per stage (decode .. postprocess), optionally against torch eager."""
    from rich.console import Console

    from gaussianbev.runtime import bench as rb
    from gaussianbev.runtime.options import check_choice, resolve_model_dir

    from .bench_print import pipeline_line, print_pipeline, print_splat, splat_line

    check_choice("splat", splat)
    check_choice("provider", provider)
    check_choice("engine", engine)
    check_choice("precision", precision)
    loop = rb.Loop(warmup=warmup, iters=iters, duration=duration)
    console = Console()
    command = ["gbev", *sys.argv[1:]]
    if splat_only:
        if model or preset or compare_torch:
            raise UserError("--splat-only times the splatter alone: drop --model / --preset / --compare-torch")
        backends = ["numpy", "numba"] if splat == "auto" and rb.numba_available() else [rb.resolve_splat(splat)]
        with console.status("timing the splatter (numba compiles on first use)"):
            rep = rb.splat_bench_report(backends, loop, command, seed=seed, threads=threads)
        print_splat(console, rep)
        console.print(splat_line(rep), highlight=False)
    else:
        if compare_torch and torch_bf16 is None:
            from gaussianbev.runtime import cpu_features

            torch_bf16 = cpu_features.native_bf16()
            if not torch_bf16:
                console.print("torch bf16 autocast not timed: bfloat16 is not native on this CPU (emulated, it ran "
                              "8x slower than float32 in training here); --torch-bf16 times it anyway",
                              highlight=False)
        if model is None and preset is None:
            model = resolve_model_dir(None, precision)
        rep = _bench_pipeline(console, rb, command, model, preset, ckpt, scene_dir, loop, threads, splat, provider,
                              spin, compare_torch, torch_bf16, engine)
        print_pipeline(console, rep)
        console.print(pipeline_line(rep), highlight=False)
    if json_out:
        _write_json(json_out, rep)


def _bench_pipeline(console, rb, command, model, preset, ckpt, scene_dir, loop, threads, splat, provider, spin,
                    compare_torch, torch_bf16=True, engine="onnxruntime") -> dict:
    from gaussianbev.export.random_export import require_export_tools
    from gaussianbev.runtime.pipeline import Pipeline
    from gaussianbev.runtime.scene_format import SceneDir

    if model is not None and preset is not None:
        raise UserError("give --model or --preset, not both")
    if preset is not None:
        from gaussianbev.config import PRESETS  # torch-free

        if preset not in PRESETS:
            raise UserError(f"--preset {preset!r}: choose from {', '.join(PRESETS)}")
    if compare_torch or (preset is not None and model is None):
        require_export_tools("--compare-torch" if compare_torch else "--preset (exporting a model)")
    with tempfile.TemporaryDirectory(prefix="gbev-bench-") as tmp:
        weights = "checkpoint"
        if model is None and preset is not None:
            ckpt, model = _export_random(preset, Path(tmp), console)
            weights = "random"
        session = {} if spin is None else {"allow_spinning": spin}
        pipe = Pipeline.open(model, provider=provider, threads=threads, splat=splat, engine=engine, **session)
        label = str(scene_dir)
        if scene_dir is None:
            from gaussianbev.synth import generate_scene_dir

            scene_dir = Path(tmp) / "synthetic_scene"
            with console.status("generating a synthetic frame"):
                generate_scene_dir(scene_dir, frames=1, seed=0)
            label = "synthetic (gaussianbev.synth, 1 frame, seed 0)"
        scene = SceneDir(scene_dir)
        if not scene.frame_ids:
            raise UserError(f"{scene_dir}: scene dir has no frames")
        torch_fn, meta = _torch_eager(pipe, ckpt) if compare_torch else (None, None)
        bf16_fn, bf16_meta = _torch_bf16(torch_fn) if compare_torch and torch_bf16 else (None, None)
        what = ("runtime, torch eager float32" + (" and torch bf16 autocast" if bf16_fn else "") + ", interleaved"
                if torch_fn else "the runtime")
        with console.status(f"timing {what}"):
            return rb.pipeline_bench_report(pipe, scene, loop, command, weights, label, torch_fn, meta,
                                            torch_bf16_fn=bf16_fn, torch_bf16_meta=bf16_meta)


def register(app: typer.Typer) -> None:
    app.command("bench")(bench)
