"""`gbev infer`: run an exported model over a scene dir, torch-free, and write BeV PNGs (and npz).

A thin shell over `Pipeline.stream` and `runtime.outputs`: one frame selected and `--out x.png`
writes that file, otherwise `--out` is a directory with `<frame_id>.png` (and `.npz`) per frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.options import CHOICES, DEFAULTS


def infer(
    scene_dir: Annotated[Path, typer.Option("--scene-dir", help="Scene dir with calib.json and one folder per camera.")],
    out: Annotated[Path, typer.Option("--out", help="Output .png (one frame) or directory (one PNG per frame).")],
    model: Annotated[Path | None, typer.Option("--model", help="Model directory written by `gbev export` "
                                               "(default: the shipped model).")] = None,
    frames: Annotated[str | None, typer.Option("--frames", help="Frames A:B by index in sorted frame-id order.")] = None,
    save_npz: Annotated[bool, typer.Option("--save-npz", metavar="", help="Also write probabilities and masks as .npz.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", metavar="", help="Recompute frames whose outputs exist. "
                                            "Without it, frames whose files exist, decode and were made by the same "
                                            "model and settings are skipped, and outputs made by other settings are "
                                            "refused (nothing is computed).")] = False,
    provider: Annotated[str, typer.Option("--provider", help="ONNX Runtime execution provider: "
                                          f"{', '.join(CHOICES['provider'])}.")] = DEFAULTS["provider"],
    threads: Annotated[int | None, typer.Option("--threads", min=1, help="ONNX Runtime threads "
                                                "(default: the physical cores).")] = None,
    splat: Annotated[str, typer.Option("--splat", help=f"BeV splatter: {', '.join(CHOICES['splat'])} "
                                       "(auto = numba when installed).")] = DEFAULTS["splat"],
    mosaic: Annotated[bool, typer.Option("--mosaic/--no-mosaic", metavar="", help="Put the camera mosaic beside the BeV map.")] = True,
    threshold: Annotated[float, typer.Option("--threshold", help="Probability at which a cell counts as the "
                                             "class.")] = DEFAULTS["threshold"],
    workers: Annotated[int, typer.Option("--decode-workers", min=0, help="Threads decoding upcoming frames "
                                         "(0 = inline).")] = 2,
) -> None:
    """Predict BeV vehicle / pedestrian / drivable-area / lane-boundary maps for a scene dir."""
    from rich.console import Console
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from gaussianbev.runtime.errors import ParameterError, UserError
    from gaussianbev.runtime.frames import select_frames
    from gaussianbev.runtime.options import check_choice, resolve_model_dir
    from gaussianbev.runtime.outputs import OutputPlan, RunSummary, plan_frames, run_record, write_results
    from gaussianbev.runtime.pipeline import Pipeline
    from gaussianbev.runtime.scene_format import SceneDir

    check_choice("provider", provider)
    check_choice("splat", splat)
    model = resolve_model_dir(model)
    scene = SceneDir(scene_dir, strict=False)
    if not scene.frame_ids:
        raise UserError(f"{scene_dir}: scene dir has no frames (no images in the camera folders)")
    selected = list(select_frames(frames, len(scene.frame_ids)))
    if not selected:
        raise ParameterError("frames", f"{{name}} {frames}: selects no frame of the {len(scene.frame_ids)} in {scene_dir}")
    ids = [scene.frame_ids[i] for i in selected]
    plan = OutputPlan(out, ids, save_npz)
    pipe = Pipeline.open(model, provider=provider, threads=threads, splat=splat, threshold=threshold)
    record = run_record(pipe, mosaic)
    todo_pos, skipped = plan_frames(plan, ids, record, overwrite)
    todo = [selected[i] for i in todo_pos]
    if todo:
        plan.preflight(len(todo))
    summary = RunSummary(skipped=skipped)
    err = Console(stderr=True)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=err, transient=True, disable=len(todo) <= 1) as progress:
        task = progress.add_task("infer", total=len(todo))
        results = pipe.stream(scene, frames=todo, workers=workers, keep_images=mosaic)
        for fr in write_results(results, plan, mosaic=mosaic, record=record):
            summary.add(fr)
            if not fr.ok:
                progress.console.print(f"[red]frame {fr.frame_id}: {escape(fr.error)}[/red]", highlight=False, soft_wrap=True)
            progress.update(task, advance=1, description=f"frame {fr.frame_id}")
    typer.echo(summary.line(redo="--overwrite to redo"))
    if summary.failed:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("infer")(infer)
