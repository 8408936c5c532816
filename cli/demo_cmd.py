"""`gbev demo`: the product end to end after the base install (no torch).

Generates a few seeded synthetic frames, streams them through the shipped default model, writes per
frame a PNG (predicted BeV | ground truth | cameras, `BevResult.render`) and prints per-class IoU
and fps. Like every verb that runs the default model, it runs the float32 one
(runtime/default_model/) unless `--precision int8` picks its INT8 twin (runtime/default_model_int8/,
`gbev quantize` of the float one; docs/model-card.md); the last lines say which model ran and the
precision of each of its graphs.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from .options import (
    ENGINE_DEFAULT,
    PRECISION_DEFAULT,
    SPLAT_DEFAULT,
    Engine,
    Model,
    Precision,
    Splat,
    Threads,
)

DEMO_SEED = 424242  # never used for training data (docs/model-card.md lists the training seeds)


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def demo(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", "-o",
                                      help="Folder for the scene dir and the PNGs.")] = Path("gbev_demo"),
    frames: Annotated[int, typer.Option("--frames", "-n", min=1, help="Synthetic frames to generate and segment.")] = 4,
    seed: Annotated[int, typer.Option("--seed", "-s", help="Seed of the synthetic frames.")] = DEMO_SEED,
    model: Model = None,
    precision: Precision = PRECISION_DEFAULT,
    splat: Splat = SPLAT_DEFAULT,
    engine: Engine = ENGINE_DEFAULT,
    threads: Threads = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an earlier demo in --out.")] = False,
) -> None:
    """Generate synthetic frames, segment them with the default model and show prediction vs truth."""
    from rich.console import Console
    from rich.table import Table

    from gaussianbev.data.synth import SynthParams, generate_scene_dir
    from gaussianbev.runtime.engine.options import check_choice
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.errors import UserError
    from gaussianbev.runtime.evaluation.evaluator import Evaluator, frames_with_gt
    from gaussianbev.runtime.staging import preflight
    from gaussianbev.runtime.text import plural

    from .options import model_dir_for, progress_bar

    console = Console()
    check_choice("engine", engine)
    model_dir = model_dir_for(ctx, model, precision)  # a --precision that disagrees with --model: before any write
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory (give a folder for the demo)")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise UserError(f"{out}: exists and is not empty (pass --overwrite to replace the demo there)")
    preflight(out / "scene", frames * (3 << 20), "the demo")  # a read-only or full disk before any work
    pipe = Pipeline.open(model_dir, threads=threads, splat=splat, engine=engine)
    scene_dir = out / "scene"
    with console.status(f"generating {plural(frames, 'synthetic frame')} (seed {seed})"):
        # ground truth drawn directly on the model's grid: exact, no crop or resampling
        generate_scene_dir(scene_dir, frames=frames, seed=seed, params=SynthParams(grid=pipe.grid), overwrite=True)
    source = frames_with_gt(scene_dir)
    ev = Evaluator(source, pipe.grid, threshold=pipe.threshold)
    compute = 0.0
    with progress_bar(console=console) as progress:
        task = progress.add_task("segmenting", total=len(source))
        for fr in pipe.stream(source, with_gt=True, keep_images=True):
            gt = ev.add(fr)
            compute += fr.timings.compute
            fr.result.save_png(out / f"{source.refs[fr.index].frame_id}.png", fr.images, gt,
                               title=f"frame {fr.frame_id}")
            progress.advance(task)

    iou = ev.acc.iou()
    table = Table(title=f"IoU over {plural(len(source), 'synthetic frame')} (threshold {pipe.threshold})")
    for name in iou:
        table.add_column(name, justify="right")
    table.add_row(*(f"{v:.1f}" if not math.isnan(v) else "-" for v in iou.values()))
    console.print(table)
    which = (f"the shipped default model ({precision})" if model is None else "model")
    console.print(
        f"ran {which} {pipe.model_dir} ({pipe.manifest.config.get('name', '?')} preset; "
        + ", ".join(f"{g} {p}" for g, p in pipe.manifest.precisions.items())
        + f"; engine {pipe.engine}), splat backend {pipe.splat_backend}: {len(source) / compute:.2f} frames/s "
        f"({1000 * compute / len(source):.0f} ms per frame, decode excluded)",
        highlight=False,
    )
    console.print(f"wrote {plural(len(source), 'PNG')} to {out}/")
