"""`gbev train`: train GaussianBeV on scene dirs (also under `torchrun --nproc_per_node=K` for DDP)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.errors import UserError, install_hint

TORCH_MISSING = "gbev train needs torch: " + install_hint("train")


# Boolean flags get metavar="": typer's rich help would otherwise give them a <bool> type column.
# Help strings say "(default: ...)": rich help reads "[default: ...]" as markup and drops it.
def train(
    data: Annotated[Path, typer.Option("--data",
        help="Training scene dir (or a folder of scene dirs) with gt/.")],
    out: Annotated[Path, typer.Option("--out", "-o",
        help="Run directory: last.pt, best.pt, metrics.jsonl, config.json.")],
    preset: Annotated[str, typer.Option("--preset",
        help="Model preset: tiny (CPU-sized) or paper.")] = "tiny",
    val_data: Annotated[Path | None, typer.Option("--val-data",
        help="Validation scene dir for periodic IoU and best.pt.")] = None,
    steps: Annotated[int | None, typer.Option("--steps",
        help="Total optimizer steps (overrides --epochs).")] = None,
    epochs: Annotated[int | None, typer.Option("--epochs",
        help="Epochs over --data (default: 20 when --steps is not given).")] = None,
    batch_size: Annotated[int, typer.Option("--batch-size", help="Frames per step and process.")] = 4,
    lr: Annotated[float, typer.Option("--lr",
        help="Peak learning rate of the one-cycle schedule (AdamW).")] = 3e-4,
    weight_decay: Annotated[float, typer.Option("--weight-decay", help="AdamW weight decay.")] = 1e-7,
    workers: Annotated[int, typer.Option("--workers",
        help="DataLoader worker processes (0 = load in the main process).")] = 0,
    frame_cache: Annotated[Path | None, typer.Option("--frame-cache",
        help="Directory for the decoded camera images (a memory-mapped uint8 file per split, filled on first "
             "read; the same samples as decoding each step). Delete it when the images change.")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of weights, data order and augmentation.")] = 0,
    resume: Annotated[bool, typer.Option("--resume", metavar="",
        help="Continue from OUT/last.pt (schedule, data order, RNG restored).")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", metavar="",
        help="Start afresh even if OUT holds a checkpoint.")] = False,
    val_every: Annotated[int, typer.Option("--val-every",
        help="Steps between validations and checkpoints.")] = 500,
    log_every: Annotated[int, typer.Option("--log-every", help="Steps between metrics.jsonl lines.")] = 10,
    stop_after: Annotated[int | None, typer.Option("--stop-after",
        help="Stop (checkpointed) after this many total steps; continue with --resume.")] = None,
    backbone_weights: Annotated[Path | None, typer.Option("--backbone-weights",
        help="torchvision state dict (.pth) to initialise the image backbone.")] = None,
    init: Annotated[Path | None, typer.Option("--init",
        help="Checkpoint whose model weights (and learned loss weights) start this run (fine-tuning; same "
             "architecture, --bev-fine-skip may be added).")] = None,
    pos_weight: Annotated[str | None, typer.Option("--pos-weight",
        help="BCE positive weight: one number, or one per class (vehicle,pedestrian,drivable,lane); "
             "default: the preset's.")] = None,
    dice_weight: Annotated[str | None, typer.Option("--dice-weight",
        help="Soft-Dice loss weight added per class, e.g. 0,1,0,0 for pedestrians only (0 = off, the paper's loss); "
             "default: the preset's.")] = None,
    depth_object_weight: Annotated[str | None, typer.Option("--depth-object-weight",
        help="Depth-loss (eq. 8) weight on pixels whose depth lands on a vehicle,pedestrian box (1 = the paper's "
             "plain mean); default: the preset's.")] = None,
    threads: Annotated[int | None, typer.Option("--threads", help="torch CPU threads per process.")] = None,
    device: Annotated[str | None, typer.Option("--device",
        help="cpu or cuda (default: cuda when available).")] = None,
    augment: Annotated[bool, typer.Option("--augment/--no-augment", metavar="",
        help="Image (scale, crop, flip) and BeV (rotation, translation) augmentation.")] = True,
    rig_turn: Annotated[str | None, typer.Option("--rig-turn", metavar="DEG",
        help="Rig augmentation: turn each camera by up to +-DEG (one number, or YAW,PITCH,ROLL) at random; its "
             "image is warped to match, exactly (docs/rigs.md). Off by default.")] = None,
    rig_shift: Annotated[str | None, typer.Option("--rig-shift", metavar="M",
        help="Rig augmentation: move each camera's pose by up to +-M metres (one number, or X,Y,Z; Z is the "
             "height); the images stay, so this is calibration noise, not a new viewpoint. Off by default.")] = None,
    rig_focal: Annotated[float, typer.Option("--rig-focal", metavar="F",
        help="Rig augmentation: scale each camera's focal length by 1 +- F (the image is resized with it).")] = 0.0,
    rig_principal: Annotated[float, typer.Option("--rig-principal", metavar="F",
        help="Rig augmentation: move each principal point by up to +-F x the input size (the crop window "
             "moves with it).")] = 0.0,
    camera_dropout: Annotated[int, typer.Option("--camera-dropout", metavar="MIN",
        help="Rig augmentation: each batch keeps a random MIN..N of the N cameras (0 = all, the default).")] = 0,
    min_visibility: Annotated[int, typer.Option("--min-visibility", help="Ignore objects with a visibility "
        "token below this (2 = 'visibility > 40 %') in loss and validation.")] = 0,
    input_size: Annotated[str | None, typer.Option("--input-size",
        help="Network input HxW, multiples of 8 (default: the preset's).")] = None,
    bev_range: Annotated[float | None, typer.Option("--bev-range",
        help="Half-size of the square BeV grid in metres (default: the preset's).")] = None,
    bev_backbone: Annotated[bool | None, typer.Option("--bev-backbone/--no-bev-backbone", metavar="",
        help="Ablation: LSS BeV backbone before the heads.")] = None,
    bev_fine_skip: Annotated[bool | None, typer.Option("--bev-fine-skip/--no-bev-fine-skip", metavar="",
        help="A full-resolution branch from the rasterized map into the BeV backbone's output (not in the "
             "paper; starts at zero, so it can be added when fine-tuning with --init).")] = None,
    rotation_head: Annotated[bool | None, typer.Option("--rotation-head/--no-rotation-head", metavar="",
        help="Ablation: predicted gaussian rotations.")] = None,
    offset_head: Annotated[bool | None, typer.Option("--offset-head/--no-offset-head", metavar="",
        help="Ablation: predicted 3D offsets.")] = None,
    depth_supervision: Annotated[bool | None, typer.Option("--depth-supervision/--no-depth-supervision",
        metavar="", help="Ablation: the depth loss.")] = None,
    early_supervision: Annotated[bool | None, typer.Option("--early-supervision/--no-early-supervision",
        metavar="", help="Ablation: early BeV heads and their loss.")] = None,
    depth_init: Annotated[str | None, typer.Option("--depth-init",
        help="Gaussian lift: constant (the paper's, d = 0.5 everywhere at the start) or ground (the disparity "
             "head corrects the depth where each ray meets the ground plane, from the calibration).")] = None,
    scale_mode: Annotated[str | None, typer.Option("--scale-mode",
        help="Gaussian lift: free (|head| in metres, the paper's) or pixel (a bounded multiple of the pixel's "
             "footprint at its depth).")] = None,
    gaussians_per_pixel: Annotated[int | None, typer.Option("--gaussians-per-pixel", min=1,
        help="Gaussian lift: K gaussians per feature pixel along its ray (1 = the paper's).")] = None,
    head_hidden: Annotated[int | None, typer.Option("--head-hidden", min=1,
        help="Width of the gaussian heads (default: the preset's).")] = None,
    lambda_depth: Annotated[float | None, typer.Option("--lambda-depth",
        help="Weight of the depth loss.")] = None,
    lift: Annotated[str | None, typer.Option("--lift",
        help="View transform: gaussian (GaussianBeV) or projection (Simple-BEV-style bilinear baseline, "
             "training and torch evaluation only).")] = None,
    true_depth: Annotated[bool, typer.Option("--true-depth", metavar="",
        help="Probe, not a model: the ground-truth depth replaces the decoded one where known, in training "
             "and validation (gaussian lift, one gaussian per pixel; docs/ablation.md).")] = False,
    depth_teacher: Annotated[int, typer.Option("--depth-teacher", metavar="STEPS",
        help="Depth teacher forcing: for the first STEPS steps the ground-truth depth replaces the decoded one "
             "where known, for a share of pixels falling linearly from 1 to 0; validation and the shipped "
             "model use the decoded depth (gaussian lift, one gaussian per pixel). 0 = off.")] = 0,
    autocast: Annotated[str, typer.Option("--autocast",
        help="Mixed precision of the training forward (was --precision, the runtime's word for which exported "
             "model runs): auto (bf16 where the CPU or GPU has native bfloat16, else fp32), fp32, bf16 "
             "(autocast: convs and matmuls in bfloat16) or fp16 (CUDA, with a gradient scaler). Decoding, "
             "rasterizer and losses stay float32.")] = "auto",
    progress: Annotated[bool, typer.Option("--progress/--no-progress", metavar="",
        help="Show a progress bar.")] = True,
    version: Annotated[str, typer.Option("--nuscenes-version",
        help="nuScenes version, for --data nuscenes:/root (v1.0-trainval, v1.0-mini).")] = "v1.0-trainval",
    split: Annotated[str, typer.Option("--split",
        help="nuScenes split of --data (train, val, all, ...); --val-data uses 'val'.")] = "train",
) -> None:
    """Train a model; the same command runs data-parallel under torchrun (gloo on CPU, nccl on GPU)."""
    params = dict(locals())  # every flag by its parameter name, for cli/train_options.py
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UserError(TORCH_MISSING) from None
    from gaussianbev.training.run import open_run
    from gaussianbev.training.step import ProgressBar

    from .train_options import train_options

    opts = train_options(params)
    with open_run(opts) as run:  # drain the engine: one record per step (gaussianbev/training/run.py)
        with ProgressBar(opts.progress and run.info.is_main, run.total, run.step) as bar:
            for record in run.steps():
                bar.update(record)
        summary = run.finish()
    if summary.get("is_main", True):
        val = summary.get("val")
        shown = ", ".join(f"{k} {v:.1f}" for k, v in val.items()) if val else "no validation data"
        typer.echo(f"{out}: {summary['step']}/{summary['total_steps']} steps, {timing_text(summary)}; IoU {shown}")


def timing_text(summary: dict) -> str:
    """`1.52 step/s (steps alone; start-up 4.1 s, validation and checkpoints 3.2 s)`: a short run's rate is
    not dragged down by what happens once."""
    startup = summary.get("startup_s")
    rest = f"start-up {startup:.1f} s, " if startup is not None else ""
    return (f"{summary['steps_per_s']:.2f} step/s (steps alone; {rest}"
            f"validation and checkpoints {summary.get('validation_s', 0.0):.1f} s)")


def register(app: typer.Typer) -> None:
    app.command("train")(train)
