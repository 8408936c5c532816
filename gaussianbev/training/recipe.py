"""The training recipe: the options of a run and how its parts are built from them (data, model +
loss, optimiser, schedule). AdamW + one-cycle linear schedule (paper sec. 4, after PointBeV),
deterministic data order, DDP-sharded batches; `run.Run` drives what these build.

Determinism: weights come from torch.manual_seed(seed); the data order of epoch e is a permutation
drawn from (seed, e); each sample's augmentation from (seed, e, index). A resumed run therefore
sees exactly the batches the uninterrupted run would have seen, and restores model, optimizer,
scheduler and the torch RNG, so it continues with the same next step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..config import ModelConfig, get_preset
from ..data.dataset import Augmentation, SceneDataset, collate
from ..nn.bev_head import zero_started
from ..nn.losses import GaussianBeVLoss
from ..nn.precision import autocast, native_bf16
from ..runtime.errors import UserError
from ..runtime.geometry.bev_grid import BevGrid
from .checkpoint import load_checkpoint, load_weights
from .distributed import DistInfo

DEFAULT_EPOCHS = 20
ONE_CYCLE_PCT_START = 0.05  # warm-up fraction of PointBeV's / Simple-BEV's one-cycle schedule
GRAD_CLIP = 5.0  # Simple-BEV clips the gradient norm at 5
ADAMW_IMPLS = ("loop", "foreach", "fused")  # torch's three AdamW implementations (same update, rounding aside)
# Memory layout of the weights (and so of the activations): channels-last (NHWC) everywhere, NCHW
# everywhere, or mixed (the image encoder NHWC, the BeV side NCHW; see docs/training.md for where each wins).
LAYOUTS = ("auto", "nhwc", "nchw", "mixed")  # auto: nhwc where bfloat16 is native (AMX Xeon, GPUs), else mixed

# Options that define the optimisation trajectory: a resumed run takes them from its checkpoint.
_TRAJECTORY = ("preset", "config_overrides", "steps", "epochs", "batch_size", "lr", "weight_decay", "seed", "init",
               "augment", "min_visibility", "grad_clip", "autocast", "adamw", "layout", "true_depth",
               "depth_teacher", "rig_augment")
# ... and what a checkpoint from before an option existed trained with (layout and AdamW change the
# rounding, so a resumed run keeps its own to stay bit for bit)
_TRAJECTORY_BEFORE = {"autocast": "fp32", "adamw": "loop", "layout": "nhwc", "true_depth": False,
                      "depth_teacher": 0, "rig_augment": {}}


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
    autocast: str = "auto"  # auto (bf16 where native, else fp32), fp32, bf16 or fp16 (CUDA); nn/precision.py
    progress: bool = True
    config_overrides: dict = field(default_factory=dict)  # ModelConfig fields (bev as a dict)
    nuscenes_version: str = "v1.0-trainval"  # only for --data nuscenes:/root
    split: str | None = "train"  # nuScenes split of --data ...
    val_split: str | None = "val"  # ... and of --val-data
    # How, not what (same maps / same update to rounding): the rasterizer's compositing backend
    # (auto, torch, numba), the memory layout (LAYOUTS) and the AdamW implementation.
    rasterizer: str = "auto"
    layout: str = "auto"
    adamw: str = "foreach"  # bit for bit the loop's update here, fewer kernel calls; fused rounds differently
    frame_cache: str | None = None  # a directory for decoded frames (data/frame_cache.py); the same samples
    # A probe, not a model: the ground-truth depth replaces the decoded one where known, in training and
    # validation (docs/ablation.md, "Locating the gap"); the gaussian lift with one gaussian per pixel only.
    true_depth: bool = False
    # A lever, not a probe: depth teacher forcing. For the first `depth_teacher` steps the ground-truth depth
    # replaces the decoded one where known, for a random share of the pixels that falls linearly from 1 at
    # step 0 to 0 at that step (scheduled sampling); validation, and the model that is shipped, use the
    # decoded depth only. 0 = off (the paper's training).
    depth_teacher: int = 0
    # Rig augmentation (gaussianbev/data/rig_augment.py): `data.dataset.Augmentation` fields on top of the
    # image / BeV augmentation (turn_deg, shift_m, focal, principal, min_cameras); empty = off, the recipe
    # of the shipped model.
    rig_augment: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainOptions:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in current_names(d).items() if k in known})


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

    def __init__(self, model: nn.Module, criterion: GaussianBeVLoss, autocast_mode: str = "fp32",
                 true_depth: bool = False) -> None:
        super().__init__()
        self.model = model
        self.criterion = criterion
        self.autocast_mode = autocast_mode
        self.true_depth = true_depth  # TrainOptions.true_depth: the ground-truth depth probe
        self.teacher_share = 0.0  # TrainOptions.depth_teacher: share of pixels given the true depth this step

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        device = str(batch["images"].device)
        extra = {"true_depth": batch["depth"]} if self.true_depth else {}
        if self.teacher_share > 0 and self.training:
            depth = batch["depth"]  # 0 = unknown; the pixels not drawn this step keep their decoded depth
            drawn = torch.rand(depth.shape, device=depth.device) < self.teacher_share
            extra = {"true_depth": depth * drawn, "keep_decoded_depth": True}
        with autocast(self.autocast_mode, device):
            out = self.model(batch["images"], batch["intrinsics"], batch["cam2ego"], **extra)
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


# ---- the recipe: data, model, optimiser, schedule ----------------------------------------------------

@dataclass
class TrainData:
    train: SceneDataset
    val: SceneDataset | None
    steps_per_epoch: int
    total: int  # optimizer steps of the whole run


def build_data(opts: TrainOptions, cfg: ModelConfig, info: DistInfo) -> TrainData:
    """The training split (augmented, seeded) and the optional validation split, on the model grid."""
    try:
        augment = replace(Augmentation() if opts.augment else Augmentation.none(), **opts.rig_augment)
    except (TypeError, ValueError) as e:
        raise UserError(f"rig augmentation {opts.rig_augment}: {e}") from None
    cache = Path(opts.frame_cache) if opts.frame_cache else None
    train_set = SceneDataset(opts.data, (cfg.input_h, cfg.input_w), cfg.bev, augment, opts.min_visibility, opts.seed,
                             nuscenes_version=opts.nuscenes_version, nuscenes_split=opts.split,
                             frame_cache=cache / "train" if cache else None)
    train_set.check_grid()
    val_set = None
    if opts.val_data:
        val_set = SceneDataset(opts.val_data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation.none(),
                               opts.min_visibility, nuscenes_version=opts.nuscenes_version,
                               nuscenes_split=opts.val_split, frame_cache=cache / "val" if cache else None)
        val_set.check_grid()
    steps_per_epoch = len(train_set) // (opts.batch_size * info.world_size)
    if steps_per_epoch < 1:
        raise UserError(f"{opts.data}: {len(train_set)} frames cannot fill one step of {opts.batch_size} x "
                        f"{info.world_size} process(es); lower --batch-size")
    return TrainData(train_set, val_set, steps_per_epoch, _total_steps(opts, steps_per_epoch))


def _total_steps(opts: TrainOptions, steps_per_epoch: int) -> int:
    if opts.steps is not None:
        if opts.steps < 1:
            raise UserError(f"--steps must be positive, got {opts.steps}")
        return int(opts.steps)
    epochs = DEFAULT_EPOCHS if opts.epochs is None else opts.epochs
    if epochs < 1:
        raise UserError(f"--epochs must be positive, got {epochs}")
    return int(epochs) * steps_per_epoch


def epoch_loader(data: TrainData, opts: TrainOptions, info: DistInfo, epoch: int, offset: int):
    """This process's batches of `epoch` from step `offset` on."""
    data.train.set_epoch(epoch)
    batches = EpochBatches(len(data.train), opts.batch_size, opts.seed, epoch, info.rank, info.world_size, offset)
    # own generator: creating a loader must not draw from the global RNG (dropout / stochastic
    # depth use it), or a resumed run, which creates one mid-epoch, would drift from the original
    return torch.utils.data.DataLoader(data.train, batch_sampler=batches, num_workers=opts.workers, collate_fn=collate,
                                       pin_memory=info.device.startswith("cuda"),
                                       generator=torch.Generator().manual_seed(opts.seed * 100003 + epoch))


def build_module(opts: TrainOptions, cfg: ModelConfig, device: str, fresh: bool) -> TrainStep:
    """Model + loss on `device`: a fresh run starts from the seed (or --backbone-weights / --init)."""
    from ..nn.model import build_model

    for flag, on in (("--true-depth", opts.true_depth), ("--depth-teacher", opts.depth_teacher)):
        if on and (cfg.lift != "gaussian" or cfg.gaussians_per_pixel != 1):
            raise UserError(f"{flag} needs the gaussian lift with one gaussian per pixel "
                            f"(this run: lift {cfg.lift}, {cfg.gaussians_per_pixel} per pixel)")
    if opts.depth_teacher < 0:
        raise UserError(f"--depth-teacher must be a number of steps >= 0, got {opts.depth_teacher}")
    if opts.true_depth and opts.depth_teacher:
        raise UserError("--true-depth and --depth-teacher exclude each other (the probe gives the true depth always)")
    model = build_model(cfg, opts.backbone_weights if fresh else None, rasterizer_backend=opts.rasterizer)
    criterion = GaussianBeVLoss.from_config(cfg)
    if fresh and opts.init:
        _init_from(model, criterion, opts.init, cfg)
    return TrainStep(_with_layout(model, resolve_layout(opts.layout, device)), criterion, opts.autocast,
                     opts.true_depth).to(device)


def resolve_layout(layout: str, device: str) -> str:
    if layout not in LAYOUTS:
        raise UserError(f"--layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if layout == "auto":
        return "nhwc" if native_bf16(device) else "mixed"
    return layout


def _with_layout(model: nn.Module, layout: str) -> nn.Module:
    """NHWC: oneDNN's convolutions and their backward ran faster in it on the AMX Xeon, in float32 and more
    so in bfloat16 (1.08 vs 1.30 s/step fp32, 0.80 vs 1.04 bf16, tiny preset). On the AVX2 EPYC the BeV
    backbone's full-resolution convs have a 1.5-2x slower NHWC backward: `mixed` keeps that side NCHW."""
    if layout == "nhwc":
        return model.to(memory_format=torch.channels_last)
    if layout == "mixed":  # the image encoder: GaussianBeV's generator, the projection lift's backbone + neck
        for part in [model.generator] if hasattr(model, "generator") else [model.backbone, model.neck]:
            part.to(memory_format=torch.channels_last)
    return model


# How the heads' outputs become gaussians: same weights read under another setting are another model, and
# a fine-tune that forgot a lift flag would train it silently. The flag that sets each, where there is one.
_DECODING = {"lift": "--lift", "depth_init": "--depth-init", "scale_mode": "--scale-mode",
             "gaussians_per_pixel": "--gaussians-per-pixel", "scale_pixel_range": None, "depth_spread": None,
             "ref_focal": None, "disparity_eps": None}


def _init_from(model: nn.Module, criterion: GaussianBeVLoss, ckpt: str, cfg: ModelConfig) -> None:
    """--init: a checkpoint's model weights (zero-started branches may be missing) and its loss weights."""
    init_cfg, state, rest = load_checkpoint(ckpt)
    for key, flag in _DECODING.items():
        theirs, ours = getattr(init_cfg, key), getattr(cfg, key)
        if theirs != ours:
            how = f"pass {flag} {theirs}" if flag else "use the checkpoint's model options"
            raise UserError(f"--init {ckpt}: the checkpoint decodes its gaussians with {key} = {theirs!r}, "
                            f"this run with {ours!r}; {how}")
    load_weights(model, state, ckpt, zero_started(model))
    init_loss = rest.get("loss")
    if init_loss is not None and set(init_loss) == set(criterion.state_dict()):
        # A fine-tune keeps the learned uncertainty weights (eq. 7's lambdas): reset to 0 they take
        # thousands of steps to come back (the default model's centre term sits at -2.2) and
        # meanwhile re-balance the tasks. A weights-only checkpoint (a shipped model.pt) starts them at 0.
        criterion.load_state_dict(init_loss)


def build_optimizer(opts: TrainOptions, module: nn.Module) -> torch.optim.Optimizer:
    """AdamW; `opts.adamw` picks torch's per-parameter loop, its foreach (multi-tensor) or fused kernel."""
    if opts.adamw not in ADAMW_IMPLS:
        raise UserError(f"--adamw must be one of {', '.join(ADAMW_IMPLS)}, got {opts.adamw!r}")
    impl = {"loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}[opts.adamw]
    return torch.optim.AdamW(module.parameters(), lr=opts.lr, weight_decay=opts.weight_decay, **impl)


def build_schedule(opts: TrainOptions, optimizer: torch.optim.Optimizer, total: int):
    """One-cycle, linear warm-up and anneal (PointBeV / Simple-BEV)."""
    sched_steps = max(total, 4)  # OneCycleLR needs >= 2 steps in each phase
    return torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=opts.lr, total_steps=sched_steps, pct_start=max(ONE_CYCLE_PCT_START, 2.0 / sched_steps),
        anneal_strategy="linear", cycle_momentum=False,
    )


def current_names(saved: dict) -> dict:
    """Saved training options under today's names: checkpoints and config.json files written before the
    autocast mode had its own name call it `precision` (the runtime's word for float32 / int8 models)."""
    if "precision" in saved and "autocast" not in saved:
        saved = {("autocast" if k == "precision" else k): v for k, v in saved.items()}
    return saved


def resumed_options(opts: TrainOptions, saved: dict) -> TrainOptions:
    saved = current_names(saved)
    d = opts.to_dict()
    d.update(_TRAJECTORY_BEFORE)  # checkpoints from before an option existed trained without it
    d.update({k: saved[k] for k in _TRAJECTORY if k in saved})
    return TrainOptions.from_dict(d)
