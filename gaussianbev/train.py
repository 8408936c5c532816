"""The training loop: AdamW + one-cycle linear schedule (paper sec. 4, after PointBeV), periodic
validation IoU, resumable checkpoints, deterministic data order, and DDP under torchrun.

Determinism: weights come from torch.manual_seed(seed); the data order of epoch e is a permutation
drawn from (seed, e); each sample's augmentation from (seed, e, index). A resumed run therefore
sees exactly the batches the uninterrupted run would have seen, and restores model, optimizer,
scheduler and the torch RNG, so it continues with the same next step.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .bev_head import zero_started
from .checkpoint import CheckpointError, load_checkpoint, load_weights, save_checkpoint
from .config import ModelConfig, get_preset
from .data import Augmentation, SceneDataset, collate
from .distributed import DistInfo, all_reduce_sum, barrier, init_distributed, replica_max_abs_diff, shutdown
from .evaluate import evaluate_model
from .losses import GaussianBeVLoss
from .precision import autocast, check_precision, grad_scaler
from .runtime.bev_grid import BevGrid
from .runtime.errors import UserError
from .runtime.fileio import atomic_write_bytes

DEFAULT_EPOCHS = 20
ONE_CYCLE_PCT_START = 0.05  # warm-up fraction of PointBeV's / Simple-BEV's one-cycle schedule
GRAD_CLIP = 5.0  # Simple-BEV clips the gradient norm at 5

# Options that define the optimisation trajectory: a resumed run takes them from its checkpoint.
_TRAJECTORY = ("preset", "config_overrides", "steps", "epochs", "batch_size", "lr", "weight_decay", "seed", "init",
               "augment", "min_visibility", "grad_clip", "precision")


@dataclass
class TrainOptions:
    data: str
    out: str
    preset: str = "tiny"
    val_data: str | None = None
    steps: int | None = None  # total optimizer steps (overrides epochs)
    epochs: int | None = None  # default DEFAULT_EPOCHS when neither is given
    batch_size: int = 4  # per process
    lr: float = 3e-4
    weight_decay: float = 1e-7
    workers: int = 0
    seed: int = 0
    resume: bool = False
    overwrite: bool = False
    val_every: int = 500  # steps between validations (and checkpoints)
    log_every: int = 10
    backbone_weights: str | None = None
    init: str | None = None  # start from this checkpoint's model weights (fine-tuning; same architecture)
    threads: int | None = None
    augment: bool = True
    min_visibility: int = 0  # ignore objects below this visibility token in training and validation
    grad_clip: float = GRAD_CLIP
    device: str | None = None
    stop_after: int | None = None  # leave after this many total steps (checkpointed), resume later
    precision: str = "auto"  # auto (bf16 where native, else fp32), fp32, bf16 or fp16 (CUDA); precision.py
    progress: bool = True
    config_overrides: dict = field(default_factory=dict)  # ModelConfig fields (bev as a dict)
    nuscenes_version: str = "v1.0-trainval"  # only for --data nuscenes:/root
    split: str | None = "train"  # nuScenes split of --data ...
    val_split: str | None = "val"  # ... and of --val-data

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainOptions:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def model_config(opts: TrainOptions) -> ModelConfig:
    """The preset with the command line's overrides (ablation switches, input size, BeV grid)."""
    try:
        cfg = get_preset(opts.preset)
    except ValueError as e:
        raise UserError(str(e)) from None
    over = dict(opts.config_overrides)
    if "bev" in over and isinstance(over["bev"], dict):
        over["bev"] = BevGrid.from_dict(over["bev"])
    for key in ("pos_weight", "dice_weight", "depth_object_weight"):
        if key in over:
            over[key] = tuple(over[key])
    try:
        return cfg.with_(**over)
    except TypeError as e:
        raise UserError(f"bad model option: {e}") from None


class TrainStep(nn.Module):
    """Model + loss as one module, so DDP synchronises the uncertainty weights' gradients too."""

    def __init__(self, model: nn.Module, criterion: GaussianBeVLoss, precision: str = "fp32") -> None:
        super().__init__()
        self.model = model
        self.criterion = criterion
        self.precision = precision

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        device = str(batch["images"].device)
        with autocast(self.precision, device):
            out = self.model(batch["images"], batch["intrinsics"], batch["cam2ego"])
        # losses and uncertainty weights in float32, outside autocast (precision.py)
        return self.criterion({k: v.float() for k, v in out.items()}, batch)


class EpochBatches:
    """Batch indices of one process for one epoch: a (seed, epoch) permutation, split over processes.

    Every step uses `batch_size * world` distinct frames (the tail that does not fill a step is
    dropped, a different one each epoch); `start` skips the steps a resumed run already did.
    """

    def __init__(self, n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1, start: int = 0):
        perm = np.random.default_rng([seed, epoch, 0x5EED]).permutation(n)
        per_step = batch_size * world
        steps = n // per_step
        self.batches = [
            perm[s * per_step + rank * batch_size: s * per_step + (rank + 1) * batch_size].tolist()
            for s in range(start, steps)
        ]

    def __iter__(self):
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def _to(batch: dict, device: str) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class _Progress:
    """A rich progress bar with loss and steps/s (rank 0 only; a no-op elsewhere)."""

    def __init__(self, enabled: bool, total: int, start: int):
        self.enabled = enabled
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(
            TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[rate]} step/s"),
            TextColumn("{task.fields[val]}"), TimeRemainingColumn(),
        )
        self.task = self.bar.add_task("train", total=total, completed=start, loss="-", rate="-", val="")

    def __enter__(self):
        if self.enabled:
            self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)

    def update(self, **kw):
        if self.enabled:
            self.bar.update(self.task, **kw)


def _log(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def _check_out_dir(opts: TrainOptions) -> Path:
    out = Path(opts.out)
    last = out / "last.pt"
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: output path exists and is not a directory")
    if opts.resume:
        if not last.is_file():
            raise UserError(f"{last}: no checkpoint to resume from")
    elif last.exists() and not opts.overwrite:
        raise UserError(f"{out}: already holds a checkpoint (last.pt); pass --resume to continue or --overwrite")
    return out


def _after_torchrun_restart(opts: TrainOptions) -> TrainOptions:
    """`torchrun --max-restarts N` restarts the workers with the same command line: a restarted worker
    resumes from the last.pt its run wrote (the one before it with --overwrite is removed at start)."""
    restarts = int(os.environ.get("TORCHELASTIC_RESTART_COUNT") or 0)
    if restarts > 0 and not opts.resume and (Path(opts.out) / "last.pt").is_file():
        print(f"torchrun restart {restarts}: resuming from {Path(opts.out) / 'last.pt'}", file=sys.stderr, flush=True)
        return replace(opts, resume=True)
    return opts


def _resumed_options(opts: TrainOptions, saved: dict) -> TrainOptions:
    d = opts.to_dict()
    d.update({k: saved[k] for k in _TRAJECTORY if k in saved})
    if "precision" not in saved:
        d["precision"] = "fp32"  # checkpoints from before --precision trained in float32
    return TrainOptions.from_dict(d)


def _total_steps(opts: TrainOptions, steps_per_epoch: int) -> int:
    if opts.steps is not None:
        if opts.steps < 1:
            raise UserError(f"--steps must be positive, got {opts.steps}")
        return int(opts.steps)
    epochs = DEFAULT_EPOCHS if opts.epochs is None else opts.epochs
    if epochs < 1:
        raise UserError(f"--epochs must be positive, got {epochs}")
    return int(epochs) * steps_per_epoch


def train(opts: TrainOptions) -> dict:
    """Run (or resume) a training; returns a summary dict. Works alone and under torchrun."""
    opts = _after_torchrun_restart(opts)
    out = _check_out_dir(opts)
    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    info = init_distributed(opts.device)
    try:
        return _train(opts, out, info)
    finally:
        shutdown(info)


def _train(opts: TrainOptions, out: Path, info: DistInfo) -> dict:
    resume_payload = None
    if opts.resume:
        cfg, state, rest = load_checkpoint(out / "last.pt")
        if not isinstance(rest.get("train_options"), dict):
            raise CheckpointError(f"{out / 'last.pt'}: checkpoint has no training state to resume")
        opts = _resumed_options(opts, rest["train_options"])
        resume_payload = (state, rest)
    else:
        cfg = model_config(opts)

    opts.precision = check_precision(opts.precision, info.device)  # "auto" resolved, recorded as run
    torch.manual_seed(opts.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    augment = Augmentation() if opts.augment else Augmentation.none()
    train_set = SceneDataset(opts.data, (cfg.input_h, cfg.input_w), cfg.bev, augment, opts.min_visibility, opts.seed,
                             nuscenes_version=opts.nuscenes_version, nuscenes_split=opts.split)
    train_set.check_grid()
    val_set = None
    if opts.val_data:
        val_set = SceneDataset(opts.val_data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation.none(),
                               opts.min_visibility, nuscenes_version=opts.nuscenes_version,
                               nuscenes_split=opts.val_split)
        val_set.check_grid()
    per_step = opts.batch_size * info.world_size
    steps_per_epoch = len(train_set) // per_step
    if steps_per_epoch < 1:
        raise UserError(f"{opts.data}: {len(train_set)} frames cannot fill one step of {opts.batch_size} x "
                        f"{info.world_size} process(es); lower --batch-size")
    total = _total_steps(opts, steps_per_epoch)

    from .model import build_model

    model = build_model(cfg, None if resume_payload else opts.backbone_weights)
    init_loss = None
    if opts.init and resume_payload is None:
        _, init_state, init_rest = load_checkpoint(opts.init)
        load_weights(model, init_state, opts.init, zero_started(model))
        init_loss = init_rest.get("loss")
    # NHWC: oneDNN's convolutions and their backward run faster in it here, in float32 and more so in
    # bfloat16 (scripts/train_step_bench.py: 1.08 vs 1.30 s/step fp32, 0.80 vs 1.04 bf16, tiny preset)
    model = model.to(memory_format=torch.channels_last)
    criterion = GaussianBeVLoss.from_config(cfg)
    if init_loss is not None and set(init_loss) == set(criterion.state_dict()):
        # A fine-tune keeps the learned uncertainty weights (eq. 7's lambdas): reset to 0 they take
        # thousands of steps to come back (the default model's centre term sits at -2.2) and
        # meanwhile re-balance the tasks. A weights-only checkpoint (a shipped model.pt) starts them at 0.
        criterion.load_state_dict(init_loss)
    step_module = TrainStep(model, criterion, opts.precision).to(info.device)
    scaler = grad_scaler(opts.precision, info.device)
    optimizer = torch.optim.AdamW(step_module.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    sched_steps = max(total, 4)  # OneCycleLR needs >= 2 steps in each phase
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=opts.lr, total_steps=sched_steps, pct_start=max(ONE_CYCLE_PCT_START, 2.0 / sched_steps),
        anneal_strategy="linear", cycle_momentum=False,
    )
    step, best = 0, -math.inf
    if resume_payload is not None:
        state, rest = resume_payload
        load_weights(model, state, out / "last.pt")
        criterion.load_state_dict(rest["loss"])
        optimizer.load_state_dict(rest["optimizer"])
        scheduler.load_state_dict(rest["scheduler"])
        torch.set_rng_state(rest["rng"])
        step, best = int(rest["step"]), float(rest.get("best", -math.inf))
        if scaler is not None and "scaler" in rest:
            scaler.load_state_dict(rest["scaler"])
    runner: nn.Module = step_module
    if info.enabled:
        runner = nn.parallel.DistributedDataParallel(
            step_module, device_ids=[info.local_rank] if info.device.startswith("cuda") else None)

    metrics_path = out / "metrics.jsonl"
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        if not opts.resume:  # --overwrite: a fresh log, and no earlier run's checkpoint for a restart to resume
            for old in (metrics_path, out / "last.pt", out / "best.pt"):
                old.unlink(missing_ok=True)
        atomic_write_bytes(out / "config.json", (json.dumps(
            {"model": cfg.to_dict(), "train": opts.to_dict(), "world_size": info.world_size}, indent=2) + "\n").encode())
    barrier(info)

    def checkpoint(path: Path) -> None:
        save_checkpoint(
            path, model.state_dict(), cfg, step=step, best=best, optimizer=optimizer.state_dict(),
            scheduler=scheduler.state_dict(), loss=criterion.state_dict(), rng=torch.get_rng_state(),
            train_options=opts.to_dict(), **({"scaler": scaler.state_dict()} if scaler is not None else {}),
        )

    def validate() -> dict | None:
        nonlocal best
        if val_set is None:
            return None
        res = evaluate_model(model, val_set, opts.batch_size, device=info.device, dist=info).result()
        score = res["mean_iou"] if not math.isnan(res["mean_iou"]) else -math.inf
        improved = score > best
        best = max(best, score)
        if info.is_main:
            _log(metrics_path, {"step": step, "val": res["iou"], "val_mean_iou": res["mean_iou"]})
            if improved:
                checkpoint(out / "best.pt")
        return res

    end = total if opts.stop_after is None else min(total, int(opts.stop_after))
    last_val: dict | None = None
    t_start, steps_done = time.perf_counter(), 0
    t_last = t_start
    window: list[dict] = []
    rate = float("nan")
    step_module.train()
    with _Progress(opts.progress and info.is_main, total, step) as bar:
        while step < end:
            epoch, offset = divmod(step, steps_per_epoch)
            train_set.set_epoch(epoch)
            batches = EpochBatches(len(train_set), opts.batch_size, opts.seed, epoch, info.rank, info.world_size, offset)
            # own generator: creating a loader must not draw from the global RNG (dropout / stochastic
            # depth use it), or a resumed run, which creates one mid-epoch, would drift from the original
            loader = torch.utils.data.DataLoader(train_set, batch_sampler=batches, num_workers=opts.workers,
                                                 collate_fn=collate,
                                                 generator=torch.Generator().manual_seed(opts.seed * 100003 + epoch))
            for batch in loader:
                loss, logs = runner(_to(batch, info.device))
                optimizer.zero_grad(set_to_none=True)
                lr = optimizer.param_groups[0]["lr"]
                if scaler is None:
                    loss.backward()
                    if opts.grad_clip:
                        torch.nn.utils.clip_grad_norm_(step_module.parameters(), opts.grad_clip)
                    optimizer.step()
                else:  # fp16: scaled backward, unscale before clipping, skip steps with inf gradients
                    scaler.scale(loss).backward()
                    scaler.unscale_(optimizer)
                    if opts.grad_clip:
                        torch.nn.utils.clip_grad_norm_(step_module.parameters(), opts.grad_clip)
                    scaler.step(optimizer)
                    scaler.update()
                if scheduler.last_epoch < sched_steps - 1:  # stepping past the end extrapolates the line
                    scheduler.step()
                step += 1
                steps_done += 1
                if not math.isfinite(logs["total"]):
                    raise RuntimeError(f"loss became {logs['total']} at step {step}")
                window.append(logs)
                now = time.perf_counter()
                rate = steps_done / (now - t_start)
                bar.update(completed=step, loss=f"{logs['total']:.3f}", rate=f"{rate:.2f}")
                if step % opts.log_every == 0 or step == end:
                    keys = sorted(window[0])
                    vec = torch.tensor([[w[k] for k in keys] for w in window], dtype=torch.float64).mean(0)
                    vec = all_reduce_sum(info, vec.to(info.device)).cpu() / info.world_size
                    if info.is_main:
                        _log(metrics_path, {"step": step, "epoch": epoch, "lr": lr,
                                            "steps_per_s": rate, "sec_per_step": (now - t_last) / len(window),
                                            **{k: float(v) for k, v in zip(keys, vec)}})
                    window, t_last = [], now
                if step % opts.val_every == 0 or step == end:
                    if step == total or step % opts.val_every == 0:
                        last_val = validate()
                        if last_val is not None:
                            bar.update(val=f"val mIoU {last_val['mean_iou']:.1f}")
                    if info.is_main:
                        checkpoint(out / "last.pt")
                    barrier(info)
                if step >= end:
                    break

    diff = replica_max_abs_diff(info, step_module)
    digest = hashlib.sha256()
    for p in step_module.parameters():
        digest.update(p.detach().cpu().contiguous().numpy().tobytes())
    summary = {"step": step, "total_steps": total, "steps_per_s": rate, "world_size": info.world_size, "is_main": info.is_main,
               "replica_max_abs_diff": diff, "params_sha256": digest.hexdigest(), "val": last_val["iou"] if last_val else None,
               "best_mean_iou": best if math.isfinite(best) else None}
    if info.is_main:
        if val_set is None:
            checkpoint(out / "best.pt")  # nothing to select on: the last weights
        _log(metrics_path, {"final": summary})
    barrier(info)
    return summary
