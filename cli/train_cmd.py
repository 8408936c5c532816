"""`gbev train`: train GaussianBeV on scene dirs (also under `torchrun --nproc_per_node=K` for DDP)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from gaussianbev.runtime.errors import UserError

TORCH_MISSING = "gbev train needs torch: pip install 'gaussianbev[train]'"


def _input_size(value: Optional[str]) -> Optional[tuple[int, int]]:
    if value is None:
        return None
    try:
        h, w = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise UserError(f"--input-size must look like 112x240 (height x width), got {value!r}") from None
    if h <= 0 or w <= 0 or h % 8 or w % 8:
        raise UserError(f"--input-size {value}: height and width must be positive multiples of 8")
    return h, w


def train(
    data: Path = typer.Option(..., "--data", help="Training scene dir (or a folder of scene dirs) with gt/."),
    out: Path = typer.Option(..., "--out", help="Run directory: last.pt, best.pt, metrics.jsonl, config.json."),
    preset: str = typer.Option("tiny", "--preset", help="Model preset: tiny (CPU-sized) or paper."),
    val_data: Optional[Path] = typer.Option(None, "--val-data", help="Validation scene dir for periodic IoU and best.pt."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Total optimizer steps (overrides --epochs)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="Epochs over --data [default: 20 when --steps is not given]."),
    batch_size: int = typer.Option(4, "--batch-size", help="Frames per step and process."),
    lr: float = typer.Option(3e-4, "--lr", help="Peak learning rate of the one-cycle schedule (AdamW)."),
    weight_decay: float = typer.Option(1e-7, "--weight-decay", help="AdamW weight decay."),
    workers: int = typer.Option(0, "--workers", help="DataLoader worker processes (0 = load in the main process)."),
    seed: int = typer.Option(0, "--seed", help="Seed of weights, data order and augmentation."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/last.pt (schedule, data order, RNG restored)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Start afresh even if OUT holds a checkpoint."),
    val_every: int = typer.Option(500, "--val-every", help="Steps between validations and checkpoints."),
    log_every: int = typer.Option(10, "--log-every", help="Steps between metrics.jsonl lines."),
    stop_after: Optional[int] = typer.Option(None, "--stop-after", help="Stop (checkpointed) after this many total steps; continue with --resume."),
    backbone_weights: Optional[Path] = typer.Option(None, "--backbone-weights", help="torchvision state dict (.pth) to initialise the image backbone."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads per process."),
    device: Optional[str] = typer.Option(None, "--device", help="cpu or cuda [default: cuda when available]."),
    augment: bool = typer.Option(True, "--augment/--no-augment", help="Image (scale, crop, flip) and BeV (rotation, translation) augmentation."),
    min_visibility: int = typer.Option(0, "--min-visibility", help="Ignore objects with a visibility token below this (2 = 'visibility > 40 %') in loss and validation."),
    input_size: Optional[str] = typer.Option(None, "--input-size", help="Network input HxW, multiples of 8 [default: the preset's]."),
    bev_range: Optional[float] = typer.Option(None, "--bev-range", help="Half-size of the square BeV grid in metres [default: the preset's]."),
    bev_backbone: Optional[bool] = typer.Option(None, "--bev-backbone/--no-bev-backbone", help="Ablation: LSS BeV backbone before the heads."),
    rotation_head: Optional[bool] = typer.Option(None, "--rotation-head/--no-rotation-head", help="Ablation: predicted gaussian rotations."),
    offset_head: Optional[bool] = typer.Option(None, "--offset-head/--no-offset-head", help="Ablation: predicted 3D offsets."),
    depth_supervision: Optional[bool] = typer.Option(None, "--depth-supervision/--no-depth-supervision", help="Ablation: the depth loss."),
    early_supervision: Optional[bool] = typer.Option(None, "--early-supervision/--no-early-supervision", help="Ablation: early BeV heads and their loss."),
    lambda_depth: Optional[float] = typer.Option(None, "--lambda-depth", help="Weight of the depth loss."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    version: str = typer.Option("v1.0-trainval", "--version", help="nuScenes version, for --data nuscenes:/root (v1.0-trainval, v1.0-mini)."),
    split: str = typer.Option("train", "--split", help="nuScenes split of --data (train, val, all, ...); --val-data uses 'val'."),
) -> None:
    """Train a model; the same command runs data-parallel under torchrun (gloo on CPU, nccl on GPU)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise UserError(TORCH_MISSING) from None
    from gaussianbev.config import get_preset
    from gaussianbev.runtime.bev_grid import BevGrid
    from gaussianbev.train import TrainOptions, train as run_training

    over: dict = {}
    hw = _input_size(input_size)
    if hw is not None:
        over["input_h"], over["input_w"] = hw
    if bev_range is not None:
        try:
            res = get_preset(preset).bev.resolution
            over["bev"] = BevGrid(-bev_range, bev_range, -bev_range, bev_range, res).to_dict()
        except ValueError as e:
            raise UserError(f"--bev-range {bev_range}: {e}") from None
    for key, value in (("bev_backbone", bev_backbone), ("rotation_head", rotation_head), ("offset_head", offset_head),
                       ("depth_supervision", depth_supervision), ("early_supervision", early_supervision),
                       ("lambda_depth", lambda_depth)):
        if value is not None:
            over[key] = value
    if backbone_weights is not None and not backbone_weights.is_file():
        raise UserError(f"{backbone_weights}: backbone weights not found")
    opts = TrainOptions(
        data=str(data), out=str(out), preset=preset, val_data=str(val_data) if val_data else None, steps=steps,
        epochs=epochs, batch_size=batch_size, lr=lr, weight_decay=weight_decay, workers=workers, seed=seed,
        resume=resume, overwrite=overwrite, val_every=val_every, log_every=log_every,
        backbone_weights=str(backbone_weights) if backbone_weights else None, threads=threads, augment=augment,
        min_visibility=min_visibility, device=device, stop_after=stop_after, progress=progress,
        config_overrides=over, nuscenes_version=version, split=split,
    )
    for name, value in (("--batch-size", batch_size), ("--val-every", val_every), ("--log-every", log_every)):
        if value < 1:
            raise UserError(f"{name} must be at least 1, got {value}")
    summary = run_training(opts)
    if summary.get("is_main", True):
        val = summary.get("val")
        shown = ", ".join(f"{k} {v:.1f}" for k, v in val.items()) if val else "no validation data"
        typer.echo(f"{out}: {summary['step']}/{summary['total_steps']} steps, {summary['steps_per_s']:.2f} step/s; "
                   f"IoU {shown}")


def register(app: typer.Typer) -> None:
    app.command("train")(train)
