"""`gbev train`: train GaussianBeV on scene dirs (also under `torchrun --nproc_per_node=K` for DDP)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaussianbev.runtime.errors import UserError, install_hint

TORCH_MISSING = "gbev train needs torch: " + install_hint("train")


def _input_size(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        h, w = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise UserError(f"--input-size must look like 112x240 (height x width), got {value!r}") from None
    if h <= 0 or w <= 0 or h % 8 or w % 8:
        raise UserError(f"--input-size {value}: height and width must be positive multiples of 8")
    return h, w


def _class_weights(value: str, n_classes: int, flag: str = "--pos-weight", allow_zero: bool = False) -> list[float]:
    try:
        weights = [float(v) for v in value.split(",")]
    except ValueError:
        raise UserError(f"{flag} must be numbers separated by commas, got {value!r}") from None
    if len(weights) == 1:
        weights *= n_classes
    kind = "non-negative" if allow_zero else "positive"
    if len(weights) != n_classes or min(weights) < 0 or (min(weights) == 0 and not allow_zero):
        raise UserError(f"{flag} {value}: give one {kind} weight or {n_classes} (one per class)")
    return weights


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
        help="Checkpoint whose model weights (and learned loss weights) start this run (fine-tuning; same architecture, --bev-fine-skip may be added).")] = None,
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
    precision: Annotated[str, typer.Option("--precision",
        help="auto (bf16 where the CPU or GPU has native bfloat16, else fp32), fp32, bf16 (autocast: convs "
             "and matmuls in bfloat16) or fp16 (CUDA, with a gradient scaler). Decoding, rasterizer and "
             "losses stay float32.")] = "auto",
    progress: Annotated[bool, typer.Option("--progress/--no-progress", metavar="",
        help="Show a progress bar.")] = True,
    version: Annotated[str, typer.Option("--nuscenes-version",
        help="nuScenes version, for --data nuscenes:/root (v1.0-trainval, v1.0-mini).")] = "v1.0-trainval",
    split: Annotated[str, typer.Option("--split",
        help="nuScenes split of --data (train, val, all, ...); --val-data uses 'val'.")] = "train",
) -> None:
    """Train a model; the same command runs data-parallel under torchrun (gloo on CPU, nccl on GPU)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UserError(TORCH_MISSING) from None
    from gaussianbev.config import DEPTH_INITS, LIFTS, SCALE_MODES, get_preset
    from gaussianbev.engine import ProgressBar
    from gaussianbev.runtime.bev_grid import BevGrid
    from gaussianbev.train import TrainOptions, open_run

    try:
        base = get_preset(preset)
    except ValueError as e:
        raise UserError(str(e)) from None
    if lift is not None and lift not in LIFTS:
        raise UserError(f"--lift must be one of {', '.join(LIFTS)}, got {lift!r}")
    for flag, value, choices in (("--depth-init", depth_init, DEPTH_INITS), ("--scale-mode", scale_mode, SCALE_MODES)):
        if value is not None and value not in choices:
            raise UserError(f"{flag} must be one of {', '.join(choices)}, got {value!r}")
    over: dict = {}
    hw = _input_size(input_size)
    if hw is not None:
        over["input_h"], over["input_w"] = hw
    if bev_range is not None:
        try:
            res = base.bev.resolution
            over["bev"] = BevGrid(-bev_range, bev_range, -bev_range, bev_range, res).to_dict()
        except ValueError as e:
            raise UserError(f"--bev-range {bev_range}: {e}") from None
    for key, value in (("bev_backbone", bev_backbone), ("bev_fine_skip", bev_fine_skip),
                       ("rotation_head", rotation_head), ("offset_head", offset_head),
                       ("depth_supervision", depth_supervision), ("early_supervision", early_supervision),
                       ("lambda_depth", lambda_depth), ("lift", lift), ("depth_init", depth_init),
                       ("scale_mode", scale_mode), ("head_hidden", head_hidden),
                       ("gaussians_per_pixel", gaussians_per_pixel)):
        if value is not None:
            over[key] = value
    if pos_weight is not None:
        over["pos_weight"] = _class_weights(pos_weight, len(base.classes))
    if dice_weight is not None:
        over["dice_weight"] = _class_weights(dice_weight, len(base.classes), "--dice-weight", allow_zero=True)
    if depth_object_weight is not None:
        over["depth_object_weight"] = _class_weights(depth_object_weight, 2, "--depth-object-weight")
    if init is not None and not init.is_file():
        raise UserError(f"{init}: checkpoint not found")
    if backbone_weights is not None and not backbone_weights.is_file():
        raise UserError(f"{backbone_weights}: backbone weights not found")
    opts = TrainOptions(
        data=str(data), out=str(out), preset=preset, val_data=str(val_data) if val_data else None,
        steps=steps, epochs=epochs, batch_size=batch_size, lr=lr, weight_decay=weight_decay, workers=workers,
        seed=seed, resume=resume, overwrite=overwrite, val_every=val_every, log_every=log_every,
        backbone_weights=str(backbone_weights) if backbone_weights else None, init=str(init) if init else None,
        threads=threads, frame_cache=str(frame_cache) if frame_cache else None,
        augment=augment, min_visibility=min_visibility, device=device, stop_after=stop_after,
        progress=progress, precision=precision, config_overrides=over, nuscenes_version=version, split=split,
    )
    for name, value in (("--batch-size", batch_size), ("--val-every", val_every), ("--log-every", log_every)):
        if value < 1:
            raise UserError(f"{name} must be at least 1, got {value}")
    with open_run(opts) as run:  # drain the engine: one record per step (gaussianbev/train.py)
        with ProgressBar(opts.progress and run.info.is_main, run.total, run.step) as bar:
            for record in run.steps():
                bar.update(record)
        summary = run.finish()
    if summary.get("is_main", True):
        val = summary.get("val")
        shown = ", ".join(f"{k} {v:.1f}" for k, v in val.items()) if val else "no validation data"
        typer.echo(f"{out}: {summary['step']}/{summary['total_steps']} steps, "
                   f"{summary['steps_per_s']:.2f} step/s; IoU {shown}")


def register(app: typer.Typer) -> None:
    app.command("train")(train)
