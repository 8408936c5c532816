"""A training run: its state, fresh / resume / save, and the loop, shaped like the runtime's
`Pipeline.open` / `Pipeline.stream`. Periodic validation IoU, resumable checkpoints, DDP under torchrun
(gloo on CPU, NCCL on CUDA).

`open_run(opts)` gives a `Run` (started `fresh` or `resume`d from OUT/last.pt); `Run.steps()` yields
one `step.StepRecord` per optimizer step (losses, lr, timings, validation when due) and writes
metrics.jsonl and the checkpoints as it goes; `Run.finish()` writes the final summary. `train(opts)`
drains it; so do `gbev train`, `scripts/train_step_bench.py` and the tests. A resumed run continues
bit for bit (the determinism rules are recipe.py's).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn

from ..config import ModelConfig
from ..nn.precision import check_autocast, grad_scaler
from ..runtime.errors import UserError
from ..runtime.fileio import atomic_write_bytes
from .checkpoint import CheckpointError, load_checkpoint, load_weights, save_checkpoint
from .distributed import DistInfo, barrier, init_distributed, replica_max_abs_diff, shutdown
from .evaluate import evaluate_model
from .recipe import (
    TrainOptions,
    build_data,
    build_module,
    build_optimizer,
    build_schedule,
    epoch_loader,
    model_config,
    resolve_layout,
    resumed_options,
)
from .run_log import segment_record
from .step import (
    MetricsWindow,
    ProgressBar,
    RunClock,
    StepRecord,
    Stopwatch,
    append_jsonl,
    check_finite,
    optimizer_step,
    scaler_for,
    to_device,
)


class Run:
    """One training run's state: options, data, model + loss, optimizer, schedule, step and best score.

    `Run.fresh` starts one, `Run.resume` continues OUT/last.pt, `save` writes a checkpoint, `steps()`
    trains (yielding a `StepRecord` per step) and `finish()` writes the final summary.
    """

    def __init__(self, opts: TrainOptions, cfg: ModelConfig, info: DistInfo, fresh: bool) -> None:
        self.clock = RunClock()
        mode = check_autocast(opts.autocast, info.device)  # "auto"s resolved, recorded as run
        opts = replace(opts, autocast=mode, layout=resolve_layout(opts.layout, info.device))
        if info.device.startswith("cuda"):
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # deterministic cuBLAS
        torch.manual_seed(opts.seed)
        torch.use_deterministic_algorithms(True, warn_only=True)
        # Deterministic mode also NaN-fills every new tensor (a debugging aid for reads of uninitialised
        # memory): 4 % of a CPU step's time in a profile of training, and the weights are the same without it.
        torch.utils.deterministic.fill_uninitialized_memory = False
        self.opts, self.cfg, self.info, self.out = opts, cfg, info, Path(opts.out)
        self.data = build_data(opts, cfg, info)
        self.module = build_module(opts, cfg, info.device, fresh)
        self.scaler = scaler_for(grad_scaler(opts.autocast, info.device), info.device)
        self.optimizer = build_optimizer(opts, self.module)
        self.scheduler = build_schedule(opts, self.optimizer, self.data.total)
        self.step, self.best, self.last_val = 0, -math.inf, None
        self.metrics_path = self.out / "metrics.jsonl"

    @property
    def total(self) -> int:
        return self.data.total

    @property
    def end(self) -> int:
        """The step this session stops at: the end of the run, or --stop-after."""
        return self.total if self.opts.stop_after is None else min(self.total, int(self.opts.stop_after))

    @classmethod
    def fresh(cls, opts: TrainOptions, info: DistInfo) -> Run:
        run = cls(opts, model_config(opts), info, fresh=True)
        run._start_dir()
        return run

    @classmethod
    def resume(cls, opts: TrainOptions, info: DistInfo) -> Run:
        last = Path(opts.out) / "last.pt"
        cfg, state, rest = load_checkpoint(last)
        if not isinstance(rest.get("train_options"), dict):
            raise CheckpointError(f"{last}: checkpoint has no training state to resume")
        run = cls(resumed_options(opts, rest["train_options"]), cfg, info, fresh=False)
        load_weights(run.module.model, state, last)
        run.module.criterion.load_state_dict(rest["loss"])
        run.optimizer.load_state_dict(rest["optimizer"])
        run.scheduler.load_state_dict(rest["scheduler"])
        torch.set_rng_state(rest["rng"])
        if "cuda_rng" in rest and info.device.startswith("cuda"):
            torch.cuda.set_rng_state(rest["cuda_rng"], info.device)
        run.step, run.best = int(rest["step"]), float(rest.get("best", -math.inf))
        if run.scaler.is_enabled() and "scaler" in rest:
            run.scaler.load_state_dict(rest["scaler"])
        run._start_dir()
        return run

    def _start_dir(self) -> None:
        if self.info.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            if not self.opts.resume:  # --overwrite: a fresh log, and no earlier run's checkpoint for a restart
                for old in (self.metrics_path, self.out / "last.pt", self.out / "best.pt"):
                    old.unlink(missing_ok=True)
            atomic_write_bytes(self.out / "config.json", (json.dumps(
                {"model": self.cfg.to_dict(), "train": self.opts.to_dict(), "world_size": self.info.world_size},
                indent=2) + "\n").encode())
            # where this stretch of the run trains (a run resumed elsewhere gets another line): run_log.py
            append_jsonl(self.metrics_path, {"segment": segment_record(
                self.step, self.info.device, self.opts.autocast, self.info.world_size)})
        barrier(self.info)
        self.runner: nn.Module = self.module
        if self.info.enabled:
            cuda = self.info.device.startswith("cuda")
            self.runner = nn.parallel.DistributedDataParallel(
                self.module, device_ids=[self.info.local_rank] if cuda else None)

    def save(self, path: Path) -> None:
        """A checkpoint that `resume` continues bit for bit (and `--init` / `gbev eval` read)."""
        extra = {"scaler": self.scaler.state_dict()} if self.scaler.is_enabled() else {}
        if self.info.device.startswith("cuda"):
            extra["cuda_rng"] = torch.cuda.get_rng_state(self.info.device)
        save_checkpoint(
            path, self.module.model.state_dict(), self.cfg, step=self.step, best=self.best,
            optimizer=self.optimizer.state_dict(), scheduler=self.scheduler.state_dict(),
            loss=self.module.criterion.state_dict(), rng=torch.get_rng_state(), train_options=self.opts.to_dict(),
            **extra,
        )

    def validate(self) -> dict | None:
        """Validation IoU (counts summed over processes); best.pt when the mean IoU improved."""
        if self.data.val is None:
            return None
        res = evaluate_model(self.module.model, self.data.val, self.opts.batch_size, device=self.info.device,
                             dist=self.info, true_depth=self.opts.true_depth).result()
        score = res["mean_iou"] if not math.isnan(res["mean_iou"]) else -math.inf
        improved = score > self.best
        self.best = max(self.best, score)
        if self.info.is_main:
            append_jsonl(self.metrics_path, {"step": self.step, "val": res["iou"], "val_mean_iou": res["mean_iou"]})
            if improved:
                self.save(self.out / "best.pt")
        return res

    def steps(self) -> Iterator[StepRecord]:
        """Train to `end`, one record per optimizer step; logs, validates and checkpoints when due."""
        window = MetricsWindow(self.metrics_path, self.info)
        self.module.train()
        while self.step < self.end:
            epoch, offset = divmod(self.step, self.data.steps_per_epoch)
            batches = iter(epoch_loader(self.data, self.opts, self.info, epoch, offset))
            while self.step < self.end:
                watch = Stopwatch(self.info.device)
                batch = next(batches, None)
                if batch is None:
                    break
                record = self._train_step(to_device(batch, self.info.device), epoch, watch)
                self.clock.step_done(record.timings["step"])
                record.steps_per_s = self.clock.rate
                self._bookkeeping(record, window)
                yield record

    def _train_step(self, batch: dict, epoch: int, watch: Stopwatch) -> StepRecord:
        watch.lap("data")
        if self.opts.depth_teacher:
            self.module.teacher_share = max(0.0, 1.0 - self.step / self.opts.depth_teacher)
        lr = self.optimizer.param_groups[0]["lr"]
        logs = optimizer_step(self.runner, batch, self.optimizer, self.scaler, list(self.module.parameters()),
                              self.opts.grad_clip, watch)
        if self.scheduler.last_epoch < self.scheduler.total_steps - 1:  # past the end it extrapolates the line
            self.scheduler.step()
        watch.lap("optimizer")
        self.step += 1
        check_finite(logs, self.step)
        timings = dict(watch.laps, step=sum(watch.laps.values()))
        return StepRecord(step=self.step, epoch=epoch, lr=lr, losses=logs, timings=timings, steps_per_s=math.nan)

    def _bookkeeping(self, record: StepRecord, window: MetricsWindow) -> None:
        """metrics.jsonl every --log-every steps; validation every --val-every (and at the run's end);
        last.pt with each validation and where this session stops."""
        window.add(record.losses)
        step = self.step
        if step % self.opts.log_every == 0 or step == self.end:
            window.flush(step, record.epoch, record.lr, record.steps_per_s)
            record.logged = True
        if step % self.opts.val_every == 0 or step == self.end:
            t0 = time.perf_counter()
            if step == self.total or step % self.opts.val_every == 0:
                record.val = self.last_val = self.validate()
            if self.info.is_main:
                self.save(self.out / "last.pt")
            barrier(self.info)
            record.checkpointed = True
            self.clock.validation_s += time.perf_counter() - t0

    def finish(self) -> dict:
        """The final summary (metrics.jsonl's "final" line); best.pt is only written by validations."""
        diff = replica_max_abs_diff(self.info, self.module)
        digest = hashlib.sha256()
        for p in self.module.parameters():
            digest.update(p.detach().cpu().contiguous().numpy().tobytes())
        best = self.best if math.isfinite(self.best) else None
        summary = {"step": self.step, "total_steps": self.total, **self.clock.summary(),
                   "world_size": self.info.world_size, "is_main": self.info.is_main, "replica_max_abs_diff": diff,
                   "params_sha256": digest.hexdigest(), "val": self.last_val["iou"] if self.last_val else None,
                   "best_mean_iou": best}
        if self.info.is_main:  # without validation data there is no best.pt: last.pt is the model
            append_jsonl(self.metrics_path, {"final": summary})
        barrier(self.info)
        return summary


@contextlib.contextmanager
def open_run(opts: TrainOptions) -> Iterator[Run]:
    """The run of `opts` (resumed with --resume, or after a torchrun restart), inside its process group."""
    out = Path(opts.out)
    if torchrun_restarted(out, opts.resume):
        opts = replace(opts, resume=True)
    check_out_dir(out, opts.resume, opts.overwrite)
    if opts.threads:
        torch.set_num_threads(int(opts.threads))
    info = init_distributed(opts.device)
    try:
        yield Run.resume(opts, info) if opts.resume else Run.fresh(opts, info)
    finally:
        shutdown(info)


def train(opts: TrainOptions) -> dict:
    """Run (or resume) a training; returns the summary dict. Works alone and under torchrun."""
    with open_run(opts) as run:
        with ProgressBar(opts.progress and run.info.is_main, run.total, run.step) as bar:
            for record in run.steps():
                bar.update(record)
        return run.finish()


def check_out_dir(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse an output path a run cannot use: not a directory, nothing to resume, or a finished
    run's checkpoint that neither --resume nor --overwrite allows to touch."""
    last = out / "last.pt"
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: output path exists and is not a directory")
    if resume:
        if not last.is_file():
            raise UserError(f"{last}: no checkpoint to resume from")
    elif last.exists() and not overwrite:
        raise UserError(f"{out}: already holds a checkpoint (last.pt); pass --resume to continue or --overwrite")


def torchrun_restarted(out: Path, resume: bool) -> bool:
    """`torchrun --max-restarts N` restarts the workers with the same command line: a restarted worker
    resumes from the last.pt its run wrote (the one before it with --overwrite is removed at start)."""
    restarts = int(os.environ.get("TORCHELASTIC_RESTART_COUNT") or 0)
    if restarts > 0 and not resume and (out / "last.pt").is_file():
        print(f"torchrun restart {restarts}: resuming from {out / 'last.pt'}", file=sys.stderr, flush=True)
        return True
    return False
