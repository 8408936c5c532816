"""`gbev scene-to-bag`: a scene dir as a ROS 2 bag (MCAP) with the topics a real rig publishes (docs/robotics.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def scene_to_bag(
    scene_dir: Annotated[Path, typer.Argument(help="Scene dir (calib.json and one folder per camera).")],
    out: Annotated[Path, typer.Argument(help="The bag to write (.mcap).")],
    raw: Annotated[bool, typer.Option("--raw", metavar="", help="sensor_msgs/Image (bgr8, the decoded pixels) on "
                                      "/<CAM>/image_raw instead of the scene dir's JPEG / PNG bytes as "
                                      "CompressedImage on /<CAM>/image_raw/compressed.")] = False,
    frames: Annotated[str | None, typer.Option("--frame-range", help="Frames A:B by index in sorted frame-id "
                                               "order.")] = None,
    rate: Annotated[float, typer.Option("--rate", min=0.001, help="Frames per second of the bag's clock (frame k "
                                        "at start + k / rate).")] = 10.0,
    start: Annotated[float, typer.Option("--start", help="Stamp of the first frame, seconds since the epoch.")]
        = 1_700_000_000.0,
    ego_frame: Annotated[str, typer.Option("--ego-frame", help="TF parent of the cameras' optical frames.")]
        = "base_link",
    compression: Annotated[str, typer.Option("--compression", help="Chunk compression: zstd, lz4 or none.")]
        = "zstd",
    overwrite: Annotated[bool, typer.Option("--overwrite", metavar="", help="Replace OUT if it exists.")] = False,
) -> None:
    """Write a scene dir as a ROS 2 bag: CompressedImage (or Image), CameraInfo and /tf_static per camera."""
    from gaussianbev.runtime.scene.bag_write import scene_to_bag as write

    summary = write(scene_dir, out, raw=raw, frame_range=frames, start_ns=int(round(start * 1e9)),
                    period_ns=int(round(1e9 / rate)), ego_frame=ego_frame, overwrite=overwrite,
                    compression=compression)
    typer.echo(summary.line())


def register(app: typer.Typer) -> None:
    app.command("scene-to-bag")(scene_to_bag)
