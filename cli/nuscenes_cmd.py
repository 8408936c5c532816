"""`gbev nuscenes-to-scene-dir`: nuScenes keyframes -> scene dirs (one per scene) with BeV ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


# Boolean flags get metavar="": typer's rich help would otherwise give them a <bool> type column.
def nuscenes_to_scene_dir(
    dataroot: Annotated[str, typer.Option("--dataroot", "--data",
        help="nuScenes data root (also accepted as nuscenes:/path).")],
    out: Annotated[Path, typer.Option("--out", "-o",
        help="Folder to receive one scene dir per nuScenes scene.")],
    version: Annotated[str, typer.Option("--nuscenes-version",
        help="Version folder: v1.0-trainval, v1.0-mini, ...")] = "v1.0-trainval",
    split: Annotated[str | None, typer.Option("--split", help="train, val (mini_train / mini_val on "
        "v1.0-mini), a name in <version>/splits.json, or all (default: all).")] = None,
    scenes: Annotated[str | None, typer.Option("--scenes",
        help="Comma-separated scene names (overrides --split).")] = None,
    scale: Annotated[float, typer.Option("--scale",
        help="Image scale in (0, 1]: 0.25 gives 400x225 like the synthetic world; K follows exactly.")] = 1.0,
    grid_extent: Annotated[float, typer.Option("--grid-extent",
        help="BeV ground truth covers x, y in [-E, E] metres.")] = 50.0,
    grid_res: Annotated[float, typer.Option("--grid-res", help="BeV cell size in metres.")] = 0.5,
    ref_channel: Annotated[str, typer.Option("--ref-channel",
        help="Sensor whose keyframe ego pose is the BeV frame.")] = "LIDAR_TOP",
    map_layers: Annotated[bool, typer.Option("--map/--no-map", metavar="",
        help="Drivable area and lane boundaries from the map expansion.")] = True,
    road_edges: Annotated[bool, typer.Option("--road-edges/--no-road-edges", metavar="",
        help="Lane boundaries include the drivable area's edge.")] = True,
    depth: Annotated[bool, typer.Option("--depth/--no-depth", metavar="",
        help="Sparse LIDAR_TOP depth maps in the ground truth.")] = True,
    overwrite: Annotated[bool, typer.Option("--overwrite", metavar="",
        help="Replace scene dirs that already exist under OUT.")] = False,
) -> None:
    """Convert nuScenes keyframe samples into scene dirs, so `gbev infer`, `train` and `eval` can read them."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

    from gaussianbev.data.nuscenes.adapter import NuScenesFrames
    from gaussianbev.data.nuscenes.convert import convert_to_scene_dirs
    from gaussianbev.runtime.errors import UserError
    from gaussianbev.runtime.geometry.bev_grid import BevGrid
    from gaussianbev.runtime.text import plural

    from .options import progress_bar

    try:
        grid = BevGrid(-grid_extent, grid_extent, -grid_extent, grid_extent, grid_res)
    except ValueError as e:
        raise UserError(f"--grid-extent/--grid-res: {e}") from None
    names = [s.strip() for s in scenes.split(",") if s.strip()] if scenes else None
    frames = NuScenesFrames(dataroot, version, split, names, grid, ref_channel=ref_channel,
                            map_layers=map_layers, road_edges=road_edges, depth=depth, image_scale=scale)
    columns = TextColumn("nuscenes"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()
    with progress_bar(*columns) as bar:
        task = bar.add_task("samples", total=len(frames))
        stats = convert_to_scene_dirs(frames, out, overwrite=overwrite, on_frame=lambda _i: bar.advance(task))
    typer.echo(f"wrote {plural(stats['frames'], 'sample')} as {plural(stats['scenes'], 'scene dir')} under {out} "
               f"in {stats['seconds']:.1f} s")


def register(app: typer.Typer) -> None:
    app.command("nuscenes-to-scene-dir")(nuscenes_to_scene_dir)
