"""`gbev bench`: latency of the torch-free pipeline per stage, optionally against torch eager, or of the
splatter alone on the canonical workload.

Option parsing and printing: the set-up and the reports are `runtime/evaluation/bench.py`'s (`run_pipeline_bench`,
`splat_bench_report`); this module picks the model (a model dir, the default model, or a random-weight
export of a preset made in a child process so torch never inflates the bench's RSS) and the torch
contenders (`export/bench_torch.py`), prints the tables (`bench_print.py`) and writes the JSON.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.engine.options import DEFAULTS
from gaussianbev.runtime.errors import UserError

from .options import Engine, Model, Precision, Provider, Splat, Threads, model_dir_for


def _export_random(preset: str, root: Path, console) -> tuple[Path, Path]:
    """A random-weight export of `preset` made in a child process (torch never enters this one)."""
    from gaussianbev.export.random_export import export_random_in_child

    ckpt, model_dir, seconds = export_random_in_child(preset, root, console.status)
    console.print(f"exported random-weight '{preset}' model in {seconds:.0f} s", highlight=False)
    return ckpt, model_dir


def _synthetic_frame(path: Path) -> str:
    """One synthetic frame to time when no --scene-dir is given; its label in the report."""
    from gaussianbev.data.synth import generate_scene_dir

    generate_scene_dir(path, frames=1, seed=0)
    return "synthetic (gaussianbev.synth, 1 frame, seed 0)"


def bench(
    ctx: typer.Context,
    model: Model = None,
    precision: Precision = DEFAULTS["precision"],
    preset: Annotated[str | None, typer.Option("--preset", help="paper or tiny: export a random-weight model of it "
                                               "first.")] = None,
    ckpt: Annotated[Path | None, typer.Option("--ckpt", help="Checkpoint of --model for --compare-torch "
                                              "(default: the export's source checkpoint, beside or inside the "
                                              "model dir).")] = None,
    scene_dir: Annotated[Path | None, typer.Option("--scene-dir", help="Frames to run (default: one synthetic "
                                                   "frame).")] = None,
    warmup: Annotated[int, typer.Option("--warmup", help="Unmeasured iterations first.")] = 2,
    iters: Annotated[int | None, typer.Option("--iters", help="Measured iterations (default 10).")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Measure for this many seconds instead of "
                                                   "--iters.")] = None,
    threads: Threads = None,
    splat: Splat = DEFAULTS["splat"],
    provider: Provider = DEFAULTS["provider"],
    engine: Engine = DEFAULTS["engine"],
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

    from gaussianbev.runtime.engine.options import check_choice
    from gaussianbev.runtime.evaluation import bench as rb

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
        if splat == "auto":  # every backend this install has, the splat graph where onnx can build it
            backends = ["numpy"] + ["numba"] * rb.numba_available() + ["graph"] * rb.onnx_available()
        else:
            backends = [rb.resolve_splat(splat)]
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
        if preset is None:
            model = model_dir_for(ctx, model, precision)
        rep = _bench_pipeline(console, rb, command, model, preset, ckpt, scene_dir, loop, threads, splat, provider,
                              spin, compare_torch, torch_bf16, engine)
        print_pipeline(console, rep)
        console.print(pipeline_line(rep), highlight=False)
    if json_out:
        rb.write_report(json_out, rep)


def _bench_pipeline(console, rb, command, model, preset, ckpt, scene_dir, loop, threads, splat, provider, spin,
                    compare_torch, torch_bf16=True, engine="onnxruntime") -> dict:
    from gaussianbev.export.random_export import require_export_tools

    if model is not None and preset is not None:
        raise UserError("give --model or --preset, not both")
    if preset is not None:
        from gaussianbev.config import PRESETS  # torch-free

        if preset not in PRESETS:
            raise UserError(f"--preset {preset!r}: choose from {', '.join(PRESETS)}")
    if compare_torch or (preset is not None and model is None):
        require_export_tools("--compare-torch" if compare_torch else "--preset (exporting a model)")

    def torch_contenders(pipe) -> tuple:
        from gaussianbev.export.bench_torch import torch_contenders

        return torch_contenders(pipe, ckpt, torch_bf16)

    with tempfile.TemporaryDirectory(prefix="gbev-bench-") as tmp:
        weights = "checkpoint"
        if model is None and preset is not None:
            ckpt, model = _export_random(preset, Path(tmp), console)
            weights = "random"
        return rb.run_pipeline_bench(model, loop, command, workdir=tmp, scene_dir=scene_dir, weights=weights,
                                     provider=provider, threads=threads, splat=splat, engine=engine, spin=spin,
                                     synthesize=_synthetic_frame, status=console.status,
                                     contenders=torch_contenders if compare_torch else None)


def register(app: typer.Typer) -> None:
    app.command("bench")(bench)
