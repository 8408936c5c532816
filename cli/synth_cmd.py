"""`gbev synth`: write a procedurally generated scene dir (images, calibration, ground truth)."""

from __future__ import annotations

from pathlib import Path

import typer


def synth(
    out: Path = typer.Option(..., "--out", "-o", help="Scene dir to create (must not exist or be empty)."),
    frames: int = typer.Option(200, "--frames", "-n", help="Number of frames to generate."),
    seed: int = typer.Option(0, "--seed", "-s", help="Random seed: the same seed gives byte-identical output."),
    width: int = typer.Option(400, "--width", help="Image width in pixels (K scales with it)."),
    height: int = typer.Option(225, "--height", help="Image height in pixels."),
    grid_extent: float = typer.Option(50.0, "--grid-extent", help="BeV ground truth covers x, y in [-E, E] metres."),
    grid_res: float = typer.Option(0.5, "--grid-res", help="BeV cell size in metres."),
    preview: bool = typer.Option(False, "--preview", help="Also write OUT/preview.png: frame 0's cameras beside its BeV ground truth."),
    boxes: bool = typer.Option(False, "--boxes", help="Draw the ground-truth boxes on the preview's camera images."),
    workers: int = typer.Option(1, "--workers", "-j", help="Worker processes (output does not depend on it)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing scene dir at OUT."),
) -> None:
    """Generate synthetic multi-camera driving frames with BeV ground truth."""
    from gaussianbev.runtime.bev_grid import BevGrid
    from gaussianbev.runtime.errors import UserError
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from gaussianbev.synth import SynthParams, generate_scene_dir
    from gaussianbev.synth.preview import write_preview

    if width < 16 or height < 16:
        raise UserError(f"--width/--height must be at least 16, got {width}x{height}")
    try:
        grid = BevGrid(-grid_extent, grid_extent, -grid_extent, grid_extent, grid_res)
    except ValueError as e:
        raise UserError(f"--grid-extent/--grid-res: {e}") from None
    params = SynthParams(width=width, height=height, grid=grid)
    with Progress(TextColumn("synth"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), transient=True) as bar:
        task = bar.add_task("frames", total=frames)
        stats = generate_scene_dir(out, frames, seed, params, workers=workers, overwrite=overwrite,
                                   on_frame=lambda _i: bar.advance(task))
    typer.echo(f"wrote {stats['frames']} frames to {out} in {stats['seconds']:.1f} s ({stats['fps']:.2f} frames/s)")
    if preview:
        path = write_preview(out, Path(out) / "preview.png", boxes=boxes)
        typer.echo(f"preview: {path}")


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)
