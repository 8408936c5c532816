"""`gbev eval`: per-class IoU on a scene dir (intersection / union over the split).

`--ckpt` evaluates a torch checkpoint; `--model` (or, with neither, the shipped default model)
evaluates an exported model directory through the torch-free runtime. Both paths share the ground
truth handling and the counting (`runtime/scene/gt_utils.py`, `runtime/evaluation/metrics.py`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.errors import UserError, install_hint
from gaussianbev.runtime.geometry.bev_grid import check_threshold
from gaussianbev.runtime.text import plural

from .options import (
    PRECISION_DEFAULT,
    SPLAT_DEFAULT,
    Model,
    NuscenesVersion,
    Precision,
    Splat,
    Threads,
    model_dir_for,
)

TORCH_MISSING = "gbev eval --ckpt needs torch: " + install_hint("train")


def print_iou_table(res: dict, title: str) -> None:
    """A rich table of IoU per class plus the counts behind each number (shared by eval paths)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for col, justify in (("class", "left"), ("IoU %", "right"), ("intersection", "right"), ("union", "right"),
                         ("GT pixels", "right")):
        table.add_column(col, justify=justify)
    for name, iou in res["iou"].items():
        c = res["counts"][name]
        table.add_row(name, "-" if math.isnan(iou) else f"{iou:.2f}", str(c["intersection"]), str(c["union"]),
                      str(c["gt_pixels"]))
    mean = res["mean_iou"]
    table.add_row("[bold]mean", "-" if math.isnan(mean) else f"[bold]{mean:.2f}", "", "", "")
    Console().print(table)


def _json_safe(x):
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    return x


# Keyword-only, so that the required --data can keep its place in the help after --ckpt and --model.
def eval_(
    ctx: typer.Context,
    *,
    ckpt: Annotated[Path | None, typer.Option("--ckpt",
        help="Training checkpoint (.pt) written by `gbev train` (torch path).")] = None,
    model: Model = None,
    precision: Precision = PRECISION_DEFAULT,
    data: Annotated[Path, typer.Option("--data", help="Scene dir (or folder of scene dirs) with gt/.")],
    min_visibility: Annotated[int, typer.Option("--min-visibility", help="Ignore pixels of objects whose "
        "visibility token is below this (2 = 'visibility > 40 %').")] = 0,
    threshold: Annotated[float, typer.Option("--threshold",
        help="Probability above which a pixel is positive.")] = 0.5,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames per forward pass.")] = 4,
    workers: Annotated[int, typer.Option("--workers", help="DataLoader worker processes.")] = 0,
    device: Annotated[str | None, typer.Option("--device",
        help="Torch path: cpu or cuda (default: cuda when available).")] = None,
    splat: Splat = SPLAT_DEFAULT,
    threads: Threads = None,
    json_out: Annotated[Path | None, typer.Option("--json",
        help="Also write the result (IoU, counts, settings) to this JSON file.")] = None,
    version: NuscenesVersion = "v1.0-trainval",
    split: Annotated[str, typer.Option("--split",
        help="nuScenes split, for --data nuscenes:/root (torch path).")] = "val",
) -> None:
    """IoU per class at the threshold, the PointBeV / Simple-BEV protocol."""
    if ckpt is not None and model is not None:
        raise UserError("give either --ckpt (torch) or --model (runtime), not both")
    if ckpt is None:
        if str(data).startswith("nuscenes:"):
            raise UserError("the runtime path reads scene dirs: convert with `gbev nuscenes-to-scene-dir`, "
                            "or evaluate the checkpoint with --ckpt")
        _eval_runtime(model_dir_for(ctx, model, precision), data, min_visibility, threshold, splat, threads, json_out)
        return
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UserError(TORCH_MISSING) from None
    check_threshold(threshold)  # a ParameterError the CLI renders with --threshold
    if batch_size < 1:
        raise UserError(f"--batch-size must be at least 1, got {batch_size}")
    from contextlib import contextmanager

    from gaussianbev.runtime.fileio import atomic_write_bytes
    from gaussianbev.training.evaluate import evaluate_checkpoint

    from .options import progress_bar

    @contextmanager
    def bar(total: int):
        with progress_bar() as p:
            task = p.add_task("evaluating", total=total)
            yield lambda n: p.advance(task, n)

    res = evaluate_checkpoint(ckpt, data, min_visibility, threshold, batch_size, workers, device,
                              progress_factory=bar, nuscenes_version=version, split=split)
    vis = f", visibility >= {min_visibility}" if min_visibility > 1 else ""
    print_iou_table(res, f"{ckpt.name} on {data} ({plural(res['frames'], 'frame')}, threshold {threshold}{vis})")
    if json_out is not None:
        atomic_write_bytes(json_out, (json.dumps(_json_safe(res), indent=2) + "\n").encode())


def _eval_runtime(model: Path | None, data: Path, min_visibility: int, threshold: float, splat: str,
                  threads: int | None, json_out: Path | None) -> None:
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.evaluation.evaluator import evaluate_pipeline, frames_with_gt
    from gaussianbev.runtime.fileio import atomic_write_bytes

    from .options import progress_bar

    pipe = Pipeline.open(model, threads=threads, splat=splat, threshold=threshold)
    source = frames_with_gt(data)
    with progress_bar() as p:
        task = p.add_task("evaluating", total=len(source))
        res = evaluate_pipeline(pipe, source, min_visibility, threshold, progress=lambda n: p.advance(task, n))
    res.update({"data": str(data), "model": str(pipe.model_dir), "preset": pipe.manifest.config.get("name")})
    vis = f", visibility >= {min_visibility}" if min_visibility > 1 else ""
    print_iou_table(res, f"{pipe.model_dir} on {data} ({plural(res['frames'], 'frame')}, "
                         f"threshold {threshold}{vis}, runtime)")
    if json_out is not None:
        atomic_write_bytes(json_out, (json.dumps(_json_safe(res), indent=2) + "\n").encode())


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_)
