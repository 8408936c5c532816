"""`gbev infer`: run an exported model over a scene dir (or a root of many), torch-free, and write BeV PNGs (and npz).

A thin shell over `Pipeline.stream` and `runtime.outputs`: one frame selected and `--out x.png`
writes that file, otherwise `--out` is a directory with `<frame_id>.png` (and `.npz`) per frame,
under `<scene path relative to the root>/` when `--scene-dir` is a root of many scene dirs. With
`--ray` the same planned frames run on Ray Data actors (`runtime.ray_infer`) that write the same files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.options import DEFAULTS

from .options import (
    PRECISION_DEFAULT,
    PROVIDER_DEFAULT,
    SPLAT_DEFAULT,
    Model,
    Precision,
    Provider,
    Splat,
    Threads,
)


def infer(
    scene_dir: Annotated[Path, typer.Option("--scene-dir", help="Scene dir with calib.json and one folder per camera, "
                                            "or a root holding scene dirs at any depth (outputs go to "
                                            "OUT/<scene path below the root>/<frame>.png).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output .png (one frame) or directory (one PNG per "
                                      "frame).")],
    model: Model = None,
    precision: Precision = PRECISION_DEFAULT,
    frames: Annotated[str | None, typer.Option("--frame-range", help="Frames A:B by index in sorted frame-id order; "
                                               "under a root of many scene dirs, within each scene dir "
                                               "(0:10 = the first 10 frames of every scene).")] = None,
    save_npz: Annotated[bool, typer.Option("--save-npz", metavar="", help="Also write probabilities and masks as .npz.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", metavar="", help="Recompute frames whose outputs exist. "
                                            "Without it, frames whose files exist, decode and were made by the same "
                                            "model and settings are skipped, and outputs made by other settings are "
                                            "refused (nothing is computed).")] = False,
    provider: Provider = PROVIDER_DEFAULT,
    threads: Threads = None,
    splat: Splat = SPLAT_DEFAULT,
    mosaic: Annotated[bool, typer.Option("--mosaic/--no-mosaic", metavar="", help="Put the camera mosaic beside the BeV map.")] = True,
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
                                                           "reserves and ONNX Runtime threads it runs (default 1).")] = None,
) -> None:
    """Predict BeV vehicle / pedestrian / drivable-area / lane-boundary maps for a scene dir or a root of many."""
    from gaussianbev.runtime.errors import UserError
    from gaussianbev.runtime.frames import open_scene_or_root
    from gaussianbev.runtime.options import check_choice, resolve_model_dir
    from gaussianbev.runtime.outputs import OutputPlan, planned_record

    if not ray:
        given = [f for f, v in (("--ray-address", ray_address), ("--ray-workers", workers),
                                ("--threads-per-worker", threads_per_worker)) if v is not None]
        if given:
            raise UserError(f"{given[0]} needs --ray")
    elif threads is not None:
        raise UserError("--threads sets the local run's threads; with --ray give --threads-per-worker")
    check_choice("provider", provider)
    check_choice("splat", splat)
    check_choice("precision", precision)
    model = resolve_model_dir(model, precision)
    if ray:
        from gaussianbev.runtime import ray_infer

        ray_infer.import_ray()  # the install hint before any work
    src, selected = open_scene_or_root(scene_dir, frames)
    ids = [src.frame_ids[i] for i in selected]
    plan = OutputPlan(out, ids, save_npz)
    if ray:
        record = planned_record(model, splat, threshold, mosaic)
        pipe = None
    else:
        from gaussianbev.runtime.outputs import run_record
        from gaussianbev.runtime.pipeline import Pipeline

        pipe = Pipeline.open(model, provider=provider, threads=threads, splat=splat, threshold=threshold)
        record = run_record(pipe, mosaic)
    with plan.lock():  # a second run into the same output is refused until this one ends
        _run(src, selected, ids, plan, record, pipe, overwrite, ray, model, provider, splat, threshold, mosaic,
             save_npz, decode_workers, ray_address, workers, threads_per_worker)


def _run(src, selected, ids, plan, record, pipe, overwrite, ray, model, provider, splat, threshold, mosaic, save_npz,
         decode_workers, ray_address, workers, threads_per_worker) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn

    from gaussianbev.runtime.frames import input_of
    from gaussianbev.runtime.outputs import RunSummary, plan_frames, write_results

    from .options import progress_bar

    todo_pos, skipped = plan_frames(plan, ids, record, overwrite, inputs=lambda k: input_of(src, selected[k]))
    todo = [selected[i] for i in todo_pos]
    if todo:
        plan.preflight(len(todo))
    summary = RunSummary(skipped=skipped, bad_sources=[str(p) for p, _ in getattr(src, "bad", [])])
    err = Console(stderr=True)
    stop_ray = None
    with progress_bar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                      console=err, disable=len(todo) <= 1) as progress:
        task = progress.add_task("infer", total=len(todo))
        if ray and not todo:  # nothing to compute: no Ray to start
            results = iter(())
        elif ray:
            from gaussianbev.runtime import ray_infer

            results, stop_ray = ray_infer.results(src, todo, model, plan, record, provider, splat, threshold,
                                                  mosaic, save_npz, decode_workers, ray_address, workers,
                                                  threads_per_worker or 1)
        else:
            results = write_results(pipe.stream(src, frames=todo, workers=decode_workers, keep_images=mosaic), plan,
                                    mosaic=mosaic, record=record)
        try:
            for fr in results:
                summary.add(fr)
                if not fr.ok:
                    progress.console.print(f"[red]frame {fr.frame_id}: {escape(fr.error)}[/red]", highlight=False,
                                           soft_wrap=True)
                progress.update(task, advance=1, description=f"frame {fr.frame_id}")
        finally:
            if stop_ray is not None:
                stop_ray()
    if ray:  # rows come back in completion order: report failures in frame order, as the local run
        position = {src.frame_ids[i]: k for k, i in enumerate(todo)}
        summary.failed.sort(key=lambda f: position.get(f, len(position)))
    typer.echo(summary.line(redo="--overwrite to redo"))
    if summary.failed or summary.bad_sources:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("infer")(infer)
