"""`gbev synth`: write a procedurally generated scene dir (images, calibration, ground truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


# Boolean flags get metavar="": typer's rich help would otherwise give them a <bool> type column.
def synth(
    out: Annotated[Path | None, typer.Option("--out", "-o",
        help="Scene dir to create (must not exist or be empty).")] = None,
    frames: Annotated[int, typer.Option("--frames", "-n", help="Number of frames to generate.")] = 200,
    seed: Annotated[int, typer.Option("--seed", "-s",
        help="Random seed: the same seed gives byte-identical output.")] = 0,
    width: Annotated[int | None, typer.Option("--width",
        help="Image width of the default rig in pixels (K scales with it; default: 400).")] = None,
    height: Annotated[int | None, typer.Option("--height",
        help="Image height of the default rig in pixels (default: 225).")] = None,
    rig: Annotated[str | None, typer.Option("--rig", metavar="NAME|FILE",
        help="Camera rig: a preset (--list-rigs), a rig file or a scene dir's calib.json (docs/rigs.md); "
             "default: nuscenes6 at --width x --height.")] = None,
    rig_jitter: Annotated[int | None, typer.Option("--rig-jitter", metavar="SEED",
        help="Move every camera of the rig by up to +-10 cm and turn it by up to +-3 deg (yaw, pitch, roll), "
             "at random from SEED.")] = None,
    list_rigs: Annotated[bool, typer.Option("--list-rigs", metavar="",
        help="Print the rig presets and exit.")] = False,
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

    from gaussianbev.data.synth import SynthParams, generate_scene_dir
    from gaussianbev.data.synth.preview import write_preview
    from gaussianbev.data.synth.rig import DEFAULT_HEIGHT, DEFAULT_WIDTH, default_rig
    from gaussianbev.data.synth.rig_presets import describe_rigs, resolve_rig
    from gaussianbev.runtime.errors import UserError
    from gaussianbev.runtime.geometry.bev_grid import BevGrid
    from gaussianbev.runtime.text import plural

    from .options import progress_bar

    if list_rigs:
        typer.echo("\n".join(describe_rigs()))
        return
    if out is None:
        raise UserError("--out is required (the scene dir to write)")
    if rig is not None and (width is not None or height is not None):
        raise UserError("--width/--height size the default rig; a --rig gives each camera's image size")
    width, height = width or DEFAULT_WIDTH, height or DEFAULT_HEIGHT
    if width < 16 or height < 16:
        raise UserError(f"--width/--height must be at least 16, got {width}x{height}")
    try:
        grid = BevGrid(-grid_extent, grid_extent, -grid_extent, grid_extent, grid_res)
    except ValueError as e:
        raise UserError(f"--grid-extent/--grid-res: {e}") from None
    chosen = resolve_rig(rig) if rig is not None else None
    if rig_jitter is not None:
        chosen = (chosen or default_rig(width, height)).jittered(rig_jitter)
    if chosen is not None and chosen.key() == default_rig(width, height).key():
        chosen = None  # the default rig itself: the same files as without --rig
    params = SynthParams(width=width, height=height, grid=grid, rig=chosen)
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
