"""One training step and its bookkeeping, independent of what is trained: the one optimizer step
(every precision), its timings and record, the metrics log and the progress bar.

`run.Run` yields one `StepRecord` per step; `gbev train`, `scripts/train_step_bench.py` and the tests
drain that generator.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .distributed import DistInfo, all_reduce_sum


@dataclass
class StepRecord:
    """What one optimizer step did. `timings` are seconds: data (waiting for the batch and moving it
    to the device), forward (model + loss), backward, optimizer (unscale, clip, step, schedule) and
    step (all of them); on CUDA each part ends with a device synchronisation, so they add up."""

    step: int
    epoch: int
    lr: float
    losses: dict[str, float]
    timings: dict[str, float]
    steps_per_s: float  # this session's steps / their own time (RunClock: start-up and validation apart)
    logged: bool = False  # a metrics.jsonl line was written at this step
    val: dict | None = None  # IoU result (`IoUAccumulator.result()`) when a validation ran here
    checkpointed: bool = False  # last.pt written at this step


class Stopwatch:
    """Laps of one step; `lap(name)` ends the named part (synchronising CUDA first)."""

    def __init__(self, device: str) -> None:
        self.cuda = device.startswith("cuda")
        self.t = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self.t
        self.t = now


@dataclass
class RunClock:
    """Where a session's wall time goes, so that a short run is not reported slow for what is not steps.

    Start-up runs from building the run to the end of its first step (data index, model, optimizer, a
    resumed checkpoint, the first batch, the first step's one-off allocations); the steps after it count by
    their own stopwatches; validations and checkpoint writes count apart. The rate is from the steps alone."""

    t0: float = field(default_factory=time.perf_counter)
    startup_s: float | None = None
    first_step_s: float = math.nan
    steps_s: float = 0.0
    timed_steps: int = 0
    validation_s: float = 0.0

    def step_done(self, seconds: float) -> None:
        """One step ended; `seconds` is its own time (its Stopwatch's laps)."""
        if self.startup_s is None:
            self.startup_s, self.first_step_s = time.perf_counter() - self.t0, seconds
        else:
            self.steps_s += seconds
            self.timed_steps += 1

    @property
    def rate(self) -> float:
        """Steps per second from the steps after the first (the first alone when there is no other)."""
        if self.timed_steps:
            return self.timed_steps / self.steps_s
        return 1.0 / self.first_step_s if self.first_step_s > 0 else math.nan

    def summary(self) -> dict[str, float | None]:
        return {"steps_per_s": self.rate, "startup_s": self.startup_s, "validation_s": self.validation_s}


class ProgressBar:
    """A rich progress bar with loss, steps/s and the last validation (rank 0 only; a no-op elsewhere)."""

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

    def update(self, record: StepRecord) -> None:
        if not self.enabled:
            return
        val = {"val": f"val mIoU {record.val['mean_iou']:.1f}"} if record.val is not None else {}
        self.bar.update(self.task, completed=record.step, loss=f"{record.losses['total']:.3f}",
                        rate=f"{record.steps_per_s:.2f}", **val)


def scaler_for(scaler: torch.amp.GradScaler | None, device: str) -> torch.amp.GradScaler:
    """The gradient scaler of a run: fp16's, or a disabled one (its scale / unscale_ / step / update
    are the plain backward and optimizer.step()), so one step function serves every precision."""
    return scaler if scaler is not None else torch.amp.GradScaler(torch.device(device).type, enabled=False)


def optimizer_step(runner: torch.nn.Module, batch: dict, optimizer: torch.optim.Optimizer,
                   scaler: torch.amp.GradScaler, params: list[torch.nn.Parameter], grad_clip: float,
                   watch: Stopwatch) -> dict[str, float]:
    """Forward, (scaled) backward, unscale, clip and step; the loss components for logging.
    With fp16 the scaler skips a step whose gradients are not finite; otherwise it is a no-op."""
    loss, logs = runner(batch)
    watch.lap("forward")
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    watch.lap("backward")
    scaler.unscale_(optimizer)
    if grad_clip:
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    scaler.step(optimizer)
    scaler.update()
    return logs


def to_device(batch: dict, device: str) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


@dataclass
class MetricsWindow:
    """Loss components of the steps since the last metrics.jsonl line, averaged over processes."""

    path: Path
    info: DistInfo
    t_last: float = field(default_factory=time.perf_counter)
    rows: list[dict] = field(default_factory=list)

    def add(self, logs: dict[str, float]) -> None:
        self.rows.append(logs)

    def flush(self, step: int, epoch: int, lr: float, rate: float) -> None:
        """One line {step, epoch, lr, steps_per_s, sec_per_step, <component>: mean, ...} (rank 0 writes;
        every rank must call it, for the all-reduce)."""
        now = time.perf_counter()
        keys = sorted(self.rows[0])
        vec = torch.tensor([[w[k] for k in keys] for w in self.rows], dtype=torch.float64).mean(0)
        vec = all_reduce_sum(self.info, vec.to(self.info.device)).cpu() / self.info.world_size
        if self.info.is_main:
            append_jsonl(self.path, {"step": step, "epoch": epoch, "lr": lr, "steps_per_s": rate,
                                     "sec_per_step": (now - self.t_last) / len(self.rows),
                                     **{k: float(v) for k, v in zip(keys, vec)}})
        self.rows, self.t_last = [], now


def check_finite(logs: dict[str, float], step: int) -> None:
    if not math.isfinite(logs["total"]):
        raise RuntimeError(f"loss became {logs['total']} at step {step}")
