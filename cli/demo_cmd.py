"""`gbev demo`: the product end to end after the base install (no torch).

Generates a few seeded synthetic frames, runs the shipped default model through the runtime, writes
per frame a PNG (six cameras | predicted BeV | ground truth) and prints per-class IoU and fps.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Optional

import typer

from gaussianbev.runtime.errors import UserError

DEMO_SEED = 424242  # never used for training data (docs/model-card.md lists the training seeds)


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def demo(
    out: Path = typer.Option(Path("gbev_demo"), "--out", "-o", help="Folder for the scene dir and the PNGs."),
    frames: int = typer.Option(4, "--frames", "-n", min=1, help="Synthetic frames to generate and segment."),
    seed: int = typer.Option(DEMO_SEED, "--seed", "-s", help="Seed of the synthetic frames."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model directory (default: the shipped model)."),
    splat: str = typer.Option("auto", "--splat", help="Splatter backend: numpy, numba or auto."),
    threads: Optional[int] = typer.Option(None, "--threads", help="ONNX Runtime threads (default: physical cores)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier demo in --out."),
) -> None:
    """Generate synthetic frames, segment them with the default model and show prediction vs truth."""
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from gaussianbev.cli.infer_cmd import default_model_dir
    from gaussianbev.runtime.fileio import write_image
    from gaussianbev.runtime.gt_utils import crop_gt
    from gaussianbev.runtime.metrics import IoUAccumulator
    from gaussianbev.runtime.pipeline import Pipeline
    from gaussianbev.runtime.splat import numba_available
    from gaussianbev.runtime.visualize import camera_mosaic, colorize_bev, side_by_side
    from gaussianbev.synth import SynthParams, generate_scene_dir

    console = Console()

    def resolve_splat(name: str) -> str:
        return ("numba" if numba_available() else "numpy") if name == "auto" else name

    model_dir = model or default_model_dir()
    if model_dir is None:
        raise UserError("no default model is shipped in this install; pass --model DIR (from gbev export)")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise UserError(f"{out}: exists and is not empty (pass --overwrite to replace the demo there)")
    pipe = Pipeline(model_dir, threads=threads, splat=splat)
    scene_dir = out / "scene"
    with console.status(f"generating {frames} synthetic frames (seed {seed})"):
        # ground truth drawn directly on the model's grid: exact, no crop or resampling
        generate_scene_dir(scene_dir, frames=frames, seed=seed, params=SynthParams(grid=pipe.grid), overwrite=True)
    from gaussianbev.runtime.scene_format import SceneDir

    scene = SceneDir(scene_dir)
    acc = IoUAccumulator(threshold=pipe.threshold)
    compute = 0.0
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("segmenting", total=len(scene))
        for frame_id in scene.frame_ids:
            images = scene.load_images(frame_id)
            t0 = time.perf_counter()
            result = pipe.run(images, scene.calib)
            compute += time.perf_counter() - t0
            gt = crop_gt(scene.load_gt(frame_id), pipe.grid, str(scene.gt_path(frame_id)))
            acc.update(result.probs, gt["masks"])
            scale = max(1, math.ceil(400 / max(pipe.grid.shape)))
            panel = side_by_side(
                [camera_mosaic(images, scene.calib.names), colorize_bev(result.probs, pipe.grid, scale=scale),
                 colorize_bev(gt["masks"], pipe.grid, scale=scale)],
                [f"{scene_dir.name} / {frame_id}", "prediction", "ground truth"],
            )
            write_image(out / f"{frame_id}.png", panel)
            progress.advance(task)

    iou = acc.iou()
    table = Table(title=f"IoU over {len(scene)} synthetic frames (threshold {pipe.threshold})")
    for name in iou:
        table.add_column(name, justify="right")
    table.add_row(*(f"{v:.1f}" if not math.isnan(v) else "-" for v in iou.values()))
    console.print(table)
    console.print(
        f"model {model_dir} ({pipe.manifest.config.get('name', '?')} preset), splat backend "
        f"{resolve_splat(splat)}: {len(scene) / compute:.2f} frames/s "
        f"({1000 * compute / len(scene):.0f} ms per frame, decode excluded)"
    )
    console.print(f"wrote {len(scene)} PNGs to {out}/")
