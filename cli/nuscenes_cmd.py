"""`gbev nuscenes-to-scene-dir`: nuScenes keyframes -> scene dirs (one per scene) with BeV ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def nuscenes_to_scene_dir(
    dataroot: str = typer.Option(..., "--dataroot", "--data", help="nuScenes data root (also accepted as nuscenes:/path)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder to receive one scene dir per nuScenes scene."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Version folder: v1.0-trainval, v1.0-mini, ..."),
    split: Optional[str] = typer.Option(None, "--split", help="train, val (mini_train / mini_val on v1.0-mini), a name in <version>/splits.json, or all [default: all]."),
    scenes: Optional[str] = typer.Option(None, "--scenes", help="Comma-separated scene names (overrides --split)."),
    scale: float = typer.Option(1.0, "--scale", help="Image scale in (0, 1]: 0.25 gives 400x225 like the synthetic world; K follows exactly."),
    grid_extent: float = typer.Option(50.0, "--grid-extent", help="BeV ground truth covers x, y in [-E, E] metres."),
    grid_res: float = typer.Option(0.5, "--grid-res", help="BeV cell size in metres."),
    ref_channel: str = typer.Option("LIDAR_TOP", "--ref-channel", help="Sensor whose keyframe ego pose is the BeV frame."),
    map_layers: bool = typer.Option(True, "--map/--no-map", help="Drivable area and lane boundaries from the map expansion."),
    road_edges: bool = typer.Option(True, "--road-edges/--no-road-edges", help="Lane boundaries include the drivable area's edge."),
    depth: bool = typer.Option(True, "--depth/--no-depth", help="Sparse LIDAR_TOP depth maps in the ground truth."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace scene dirs that already exist under OUT."),
) -> None:
    """Convert nuScenes keyframe samples into scene dirs, so `gbev infer`, `train` and `eval` can read them."""
    from gaussianbev.runtime.bev_grid import BevGrid
    from gaussianbev.runtime.errors import UserError
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from gaussianbev.nuscenes.adapter import NuScenesFrames
    from gaussianbev.nuscenes.convert import convert_to_scene_dirs

    try:
        grid = BevGrid(-grid_extent, grid_extent, -grid_extent, grid_extent, grid_res)
    except ValueError as e:
        raise UserError(f"--grid-extent/--grid-res: {e}") from None
    names = [s.strip() for s in scenes.split(",") if s.strip()] if scenes else None
    frames = NuScenesFrames(dataroot, version, split, names, grid, ref_channel=ref_channel, map_layers=map_layers,
                            road_edges=road_edges, depth=depth, image_scale=scale)
    with Progress(TextColumn("nuscenes"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), transient=True) as bar:
        task = bar.add_task("samples", total=len(frames))
        stats = convert_to_scene_dirs(frames, out, overwrite=overwrite, on_frame=lambda _i: bar.advance(task))
    typer.echo(f"wrote {stats['frames']} samples as {stats['scenes']} scene dirs under {out} in {stats['seconds']:.1f} s")


def register(app: typer.Typer) -> None:
    app.command("nuscenes-to-scene-dir")(nuscenes_to_scene_dir)
