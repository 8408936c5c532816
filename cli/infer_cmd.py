"""`gbev infer`: run an exported model over a scene dir (or a root of many) or a ROS 2 bag, torch-free, and write
BeV PNGs (and npz), a results bag (.mcap) and / or a Rerun recording.

A thin shell over `runtime.outputs.batch.BatchRun` (where each frame goes, skip-done, the local stream or Ray
Data, the summary): this module parses the flags into one `InferSettings`, draws the progress bar and prints
the summary line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.engine.options import DEFAULTS

from .options import Model, Precision, Provider, Splat, Threads, precision_given


def infer(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .png (one frame), directory (one PNG per "
                                      "frame), or .mcap (a ROS 2 bag of results for Foxglove: BeV grid, picture, "
                                      "TF; the ros extra).")],
    scene_dir: Annotated[Path | None, typer.Option("--scene-dir", help="Scene dir with calib.json and one folder per "
                                                   "camera, or a root holding scene dirs at any depth (outputs go to "
                                                   "OUT/<scene path below the root>/<frame>.png).")] = None,
    bag: Annotated[Path | None, typer.Option("--bag", help="A ROS 2 bag (.mcap, or a rosbag2 dir holding one) "
                                             "instead of --scene-dir: its synchronised camera sets are the frames "
                                             "(the ros extra; docs/robotics.md).")] = None,
    cameras: Annotated[str | None, typer.Option("--cameras", help="With --bag: image topics, comma-separated, "
                                                "globs allowed ('/cam*/image_raw/compressed'); default: the image "
                                                "topic beside each CameraInfo topic.")] = None,
    sync_tolerance: Annotated[float, typer.Option("--sync-tolerance", metavar="MS", help="With --bag: the most a "
                                                  "camera set may spread in time; sets missing a camera within it "
                                                  "are skipped (and counted).")] = 50.0,
    ego_frame: Annotated[str, typer.Option("--ego-frame", help="With --bag: the TF frame of the ego vehicle (x "
                                           "forward, y left, z up, on the ground).")] = "base_link",
    ignore_distortion: Annotated[bool, typer.Option("--ignore-distortion", metavar="", help="With --bag: run "
                                                    "cameras whose CameraInfo has lens distortion as pinholes "
                                                    "(gbev does not undistort).")] = False,
    rerun: Annotated[Path | None, typer.Option("--rerun", help="Also write a Rerun recording (.rrd): cameras, BeV "
                                               "map, lifted gaussians, stage timings (the rerun extra).")] = None,
    model: Model = None,
    precision: Precision = DEFAULTS["precision"],
    frames: Annotated[str | None, typer.Option("--frame-range", help="Frames A:B by index in sorted frame-id order; "
                                               "under a root of many scene dirs, within each scene dir "
                                               "(0:10 = the first 10 frames of every scene).")] = None,
    save_npz: Annotated[bool, typer.Option("--save-npz", metavar="",
                                           help="Also write probabilities and masks as .npz.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", metavar="", help="Recompute frames whose outputs exist. "
                                            "Without it, frames whose files exist, decode and were made by the same "
                                            "model and settings are skipped, and outputs made by other settings are "
                                            "refused (nothing is computed).")] = False,
    verify_inputs: Annotated[bool, typer.Option("--verify-inputs", metavar="", help="Skip a done frame only when "
                                                "its images and calib.json hash to the bytes it was made from "
                                                "(default: when they have the same size and mtime; this reads "
                                                "every input: docs/reliability.md).")] = False,
    provider: Provider = DEFAULTS["provider"],
    threads: Threads = None,
    splat: Splat = DEFAULTS["splat"],
    mosaic: Annotated[bool, typer.Option("--mosaic/--no-mosaic", metavar="",
                                         help="Put the camera mosaic beside the BeV map.")] = True,
    threshold: Annotated[float, typer.Option("--threshold", help="Probability at which a cell counts as the "
                                             "class.")] = DEFAULTS["threshold"],
    decode_workers: Annotated[int, typer.Option("--decode-workers", min=0, help="Threads decoding upcoming frames "
                                                "(0 = inline; per Ray worker with --ray).")] = 2,
    ray: Annotated[bool, typer.Option("--ray", metavar="", help="Run on Ray Data actors (needs the ray extra); each "
                                      "writes its frames to --out, which every Ray node must mount at the same "
                                      "path, as the scene dirs. Same outputs, skip-done and summary.")] = False,
    ray_address: Annotated[str | None, typer.Option("--ray-address", help="Ray cluster to join, e.g. HEAD:6379 "
                                                    "(default: $RAY_ADDRESS, as `ray job submit` sets it; else a "
                                                    "new local Ray instance with this machine's cores).")] = None,
    workers: Annotated[int | None, typer.Option("--ray-workers", min=1, help="Ray actors, each with its own model "
                                                "(default: the cluster's CPUs / --threads-per-worker).")] = None,
    threads_per_worker: Annotated[int | None, typer.Option("--threads-per-worker", min=1, help="CPUs each Ray actor "
                                                           "reserves and ONNX Runtime threads it runs "
                                                           "(default 1).")] = None,
) -> None:
    """Predict BeV vehicle / pedestrian / drivable-area / lane-boundary maps for a scene dir or a root of many."""
    from rich.console import Console
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

    from gaussianbev.runtime.engine.settings import InferSettings
    from gaussianbev.runtime.errors import UserError
    from gaussianbev.runtime.outputs.batch import BatchRun, RayOptions

    from .options import progress_bar

    if not ray:
        given = [f for f, v in (("--ray-address", ray_address), ("--ray-workers", workers),
                                ("--threads-per-worker", threads_per_worker)) if v is not None]
        if given:
            raise UserError(f"{given[0]} needs --ray")
    elif threads is not None:
        raise UserError("--threads sets the local run's threads; with --ray give --threads-per-worker")
    settings = InferSettings(provider=provider, threads=threads, splat=splat, threshold=threshold, mosaic=mosaic,
                             save_npz=save_npz, decode_workers=decode_workers, verify_inputs=verify_inputs)
    source = _source(scene_dir, bag, cameras, sync_tolerance, ego_frame, ignore_distortion)
    # given on the command line (not typer's default): then it is a claim about --model, checked against it
    run = BatchRun(source, out, model, settings, precision=precision if precision_given(ctx) else None,
                   frame_range=frames, overwrite=overwrite,
                   ray=RayOptions(ray_address, workers, threads_per_worker or 1) if ray else None, rerun=rerun)
    with run:  # holds the output's lock; planned: run.todo is what is left to compute
        with progress_bar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                          console=Console(stderr=True), disable=len(run.todo) <= 1) as progress:
            task = progress.add_task("infer", total=len(run.todo))
            for fr in run:
                if not fr.ok:
                    progress.console.print(f"[red]frame {fr.frame_id}: {escape(fr.error)}[/red]", highlight=False,
                                           soft_wrap=True)
                progress.update(task, advance=1, description=f"frame {fr.frame_id}")
        how = "their bytes" if verify_inputs else "size and mtime, --verify-inputs to match their bytes"
        typer.echo(run.summary.line(redo=f"inputs matched by {how}; --overwrite to redo"))
    if run.summary.failed or run.summary.bad_sources:
        raise typer.Exit(1)


def _source(scene_dir, bag, cameras, sync_tolerance, ego_frame, ignore_distortion):
    """--scene-dir as it is, or the bag's frame source; exactly one of the two."""
    from gaussianbev.runtime.errors import UserError

    if (scene_dir is None) == (bag is None):
        raise UserError("give --scene-dir (a scene dir or a root of them) or --bag (a ROS 2 bag), one of the two")
    if bag is None:
        given = [f for f, v in (("--cameras", cameras), ("--ignore-distortion", ignore_distortion or None),
                                ("--sync-tolerance", None if sync_tolerance == 50.0 else sync_tolerance),
                                ("--ego-frame", None if ego_frame == "base_link" else ego_frame)) if v is not None]
        if given:
            raise UserError(f"{given[0]} needs --bag")
        return scene_dir
    from gaussianbev.runtime.scene.bag import BagFrames

    return BagFrames(bag, cameras=cameras, sync_tolerance=sync_tolerance, ego_frame=ego_frame,
                     ignore_distortion=ignore_distortion)


def register(app: typer.Typer) -> None:
    app.command("infer")(infer)
