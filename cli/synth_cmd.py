"""`gbev synth`: write a procedurally generated scene dir (images, calibration, ground truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


# Boolean flags get metavar="": typer's rich help would otherwise give them a <bool> type column.
def synth(
    out: Annotated[Path, typer.Option("--out", "-o",
        help="Scene dir to create (must not exist or be empty).")],
    frames: Annotated[int, typer.Option("--frames", "-n", help="Number of frames to generate.")] = 200,
    seed: Annotated[int, typer.Option("--seed", "-s",
        help="Random seed: the same seed gives byte-identical output.")] = 0,
    width: Annotated[int, typer.Option("--width", help="Image width in pixels (K scales with it).")] = 400,
    height: Annotated[int, typer.Option("--height", help="Image height in pixels.")] = 225,
    grid_extent: Annotated[float, typer.Option("--grid-extent",
        help="BeV ground truth covers x, y in [-E, E] metres.")] = 50.0,
    grid_res: Annotated[float, typer.Option("--grid-res", help="BeV cell size in metres.")] = 0.5,
    preview: Annotated[bool, typer.Option("--preview", metavar="",
        help="Also write OUT/preview.png: frame 0's cameras beside its BeV ground truth.")] = False,
    boxes: Annotated[bool, typer.Option("--boxes", metavar="",
        help="Draw the ground-truth boxes on the preview's camera images.")] = False,
    workers: Annotated[int, typer.Option("--workers", "-j",
        help="Worker processes (output does not depend on it).")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", metavar="",
        help="Replace an existing scene dir at OUT.")] = False,
) -> None:
    """Generate synthetic multi-camera driving frames with BeV ground truth."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

    from gaussianbev.runtime.errors import UserError
    from gaussianbev.runtime.geometry.bev_grid import BevGrid
    from gaussianbev.runtime.text import plural
    from gaussianbev.synth import SynthParams, generate_scene_dir
    from gaussianbev.synth.preview import write_preview

    from .options import progress_bar

    if width < 16 or height < 16:
        raise UserError(f"--width/--height must be at least 16, got {width}x{height}")
    try:
        grid = BevGrid(-grid_extent, grid_extent, -grid_extent, grid_extent, grid_res)
    except ValueError as e:
        raise UserError(f"--grid-extent/--grid-res: {e}") from None
    params = SynthParams(width=width, height=height, grid=grid)
    columns = TextColumn("synth"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()
    with progress_bar(*columns) as bar:
        task = bar.add_task("frames", total=frames)
        stats = generate_scene_dir(out, frames, seed, params, workers=workers, overwrite=overwrite,
                                   on_frame=lambda _i: bar.advance(task))
    typer.echo(f"wrote {plural(stats['frames'], 'frame')} to {out} in {stats['seconds']:.1f} s "
               f"({stats['fps']:.2f} frames/s)")
    if preview:
        path = write_preview(out, Path(out) / "preview.png", boxes=boxes)
        typer.echo(f"preview: {path}")


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)
