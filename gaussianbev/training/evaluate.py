"""Validation IoU of a torch model over a scene-dir split (the PointBeV / Simple-BEV protocol).

The counting lives in `runtime/evaluation/metrics.py` (NumPy) so the torch-free runtime's evaluation shares it;
here only the forward pass and, under DDP, the sum of the counts over processes.
"""

from __future__ import annotations

import os
from contextlib import nullcontext

import torch

from ..data.dataset import Augmentation, SceneDataset, collate
from ..runtime.evaluation.metrics import IoUAccumulator
from .distributed import DistInfo, all_reduce_sum


def _batches(n: int, batch_size: int, rank: int, world: int) -> list[list[int]]:
    mine = list(range(rank, n, world))  # every frame exactly once over all processes
    return [mine[i:i + batch_size] for i in range(0, len(mine), batch_size)]


@torch.no_grad()
def evaluate_model(model: torch.nn.Module, dataset: SceneDataset, batch_size: int = 4, threshold: float = 0.5,
                   workers: int = 0, device: str = "cpu", dist: DistInfo | None = None,
                   progress=None, true_depth: bool = False) -> IoUAccumulator:
    """Accumulate IoU counts of `model` over `dataset` (deterministic preprocessing, no augmentation).

    `progress` is an optional callable(n_frames_done) for a progress bar.
    """
    dist = dist or DistInfo(device=device)
    acc = IoUAccumulator(threshold=threshold)
    was_training = model.training
    model.eval()
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=_batches(len(dataset), batch_size, dist.rank, dist.world_size),
        num_workers=workers, collate_fn=collate, generator=torch.Generator().manual_seed(0),  # keep the global RNG
    )
    try:
        for batch in loader:
            extra = {"true_depth": batch["depth"].to(device)} if true_depth else {}  # TrainOptions.true_depth
            out = model(batch["images"].to(device), batch["intrinsics"].to(device), batch["cam2ego"].to(device),
                        **extra)
            acc.update(out["seg"].float().cpu().numpy(), batch["masks"].numpy(), batch["valid"].numpy(), logits=True)
            if progress is not None:
                progress(len(batch["index"]))
    finally:
        model.train(was_training)
    if dist.enabled:
        counts = torch.from_numpy(acc.counts_array()).to(device)
        acc.load_counts_array(all_reduce_sum(dist, counts).cpu().numpy())
    return acc


def evaluate_checkpoint(ckpt: str | os.PathLike, data: str | os.PathLike, min_visibility: int = 0,
                        threshold: float = 0.5, batch_size: int = 4, workers: int = 0, device: str | None = None,
                        progress_factory=None, nuscenes_version: str = "v1.0-trainval",
                        split: str | None = "val") -> dict:
    """Load a checkpoint and evaluate it on a scene dir; returns `IoUAccumulator.result()` plus context.

    `progress_factory(total)` may return a callable(advance) (e.g. a rich progress task) or a context.
    """
    from .checkpoint import load_model

    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    model, cfg, rest = load_model(ckpt)
    model.to(device)
    dataset = SceneDataset(data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation.none(), min_visibility,
                           nuscenes_version=nuscenes_version, nuscenes_split=split)
    dataset.check_grid()
    ctx = progress_factory(len(dataset)) if progress_factory is not None else nullcontext(None)
    with ctx as advance:
        acc = evaluate_model(model, dataset, batch_size, threshold, workers, device, progress=advance)
    res = acc.result()
    res.update({
        "checkpoint": str(ckpt),
        "data": str(data),
        "min_visibility": int(min_visibility),
        "step": int(rest["step"]) if isinstance(rest.get("step"), int) else None,
        "preset": cfg.name,
    })
    return res
