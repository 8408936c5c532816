"""Where a training step's time goes: one `gbev train` run (the engine, `gaussianbev/training/run.py`) with
timers on the data source and hooks on the model's parts, medians over the steps after a warm-up.

    python scripts/train_profile.py --data DIR [--steps 12] [--threads 2] [--batch-size 2] [--preset tiny]
                                   [--autocast fp32] [--rasterizer auto] [--adamw foreach] [--layout auto]
                                   [--frame-cache DIR]

Parts: data = JPEG read + decode (`FrameSource.load_images`), the rest of the sample (resize / crop /
normalise, ground-truth warp, depth targets), collate; forward = image backbone, neck, gaussian heads
+ decoding (generator minus the two), rasterizer (model minus generator and BeV heads), BeV backbone +
heads, early heads, loss; backward = the same parts, from gradient hooks on the tensors between them
(the loss's own backward is counted with the BeV heads'); optimizer = unscale, clip, AdamW, schedule.
Data loading runs in the main process (--workers 0) so it is timed; `gbev train --workers 1` moves it
to a worker. Prints one JSON object: medians in milliseconds, and the CPU's model and flags.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

from gaussianbev.runtime.cpu_features import cpu_flags, cpu_model
from gaussianbev.training.distributed import DistInfo
from gaussianbev.training.recipe import TrainOptions
from gaussianbev.training.run import Run


class Clock:
    """Named intervals of the current step (seconds), summed when a part runs more than once."""

    def __init__(self) -> None:
        self.marks: dict[str, float] = {}
        self.parts: dict[str, float] = defaultdict(float)

    def reset(self) -> None:
        self.marks.clear()
        self.parts = defaultdict(float)

    def mark(self, name: str) -> None:
        self.marks.setdefault(name, time.perf_counter())  # first firing only (several tensors per boundary)

    def add(self, name: str, seconds: float) -> None:
        self.parts[name] += seconds


def _timed(clock: Clock, name: str, fn):
    def wrapper(*a, **kw):
        t = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            clock.add(name, time.perf_counter() - t)
    return wrapper


def _tensors(out):
    if isinstance(out, torch.Tensor):
        return [out]
    if isinstance(out, (tuple, list)):
        return [t for o in out for t in _tensors(o)]
    if isinstance(out, dict):
        return [t for o in out.values() for t in _tensors(o)]
    return []


def _hook_module(clock: Clock, module: torch.nn.Module, name: str, grad_mark: str | None = None) -> None:
    """Forward time of `module` as fwd/<name>; with `grad_mark`, the time the gradient of its output
    arrives in the backward (the module's backward starts there; `last` = the last of its outputs)."""
    start = {}

    def pre(_m, _inp):
        start["t"] = time.perf_counter()

    def post(_m, _inp, out):
        clock.add(f"fwd/{name}", time.perf_counter() - start["t"])
        if grad_mark is None or not torch.is_grad_enabled():
            return
        for t in _tensors(out):
            if t.requires_grad:
                t.register_hook(lambda g: clock.marks.__setitem__(grad_mark, time.perf_counter()))

    module.register_forward_pre_hook(pre)
    module.register_forward_hook(post)


def instrument(run: Run, clock: Clock) -> None:
    src = run.data.train.source
    src.load_images = _timed(clock, "data/read_decode", src.load_images)
    ds = run.data.train
    ds.__class__ = type("TimedDataset", (ds.__class__,), {
        "__getitem__": lambda self, i: _timed(clock, "data/sample", super(type(self), self).__getitem__)(i)})
    model = run.module.model
    gen = model.generator
    _hook_module(clock, gen.backbone, "backbone", "bwd_in/neck_done")  # backbone out grad = neck's backward done
    _hook_module(clock, gen.neck, "neck", "bwd_in/heads_done")  # neck out grad = heads + decode backward done
    _hook_module(clock, gen, "generator", "bwd_in/raster_done")  # gaussians' grad = rasterizer backward done
    _hook_module(clock, model.bev_head, "bev_head", None)
    if model.early_heads is not None:
        _hook_module(clock, model.early_heads, "early_heads", None)
    _hook_module(clock, model, "model", None)
    # the rasterizer's output (the BeV map) is the BeV head's input: its gradient ends the heads' backward
    def head_input(_m, inp):
        if inp[0].requires_grad:
            inp[0].register_hook(lambda g: clock.marks.__setitem__("bwd_in/head_done", time.perf_counter()))
    model.bev_head.register_forward_pre_hook(head_input)


def step_parts(clock: Clock, timings: dict) -> dict[str, float]:
    p, m = clock.parts, clock.marks
    fwd_gen = p["fwd/generator"]
    parts = {
        "data: JPEG read + decode": p["data/read_decode"],
        "data: resize/crop/normalise, GT warp, depth targets": p["data/sample"] - p["data/read_decode"],
        "data: collate + to device": timings["data"] - p["data/sample"],
        "fwd: image backbone": p["fwd/backbone"],
        "fwd: neck": p["fwd/neck"],
        "fwd: gaussian heads + decoding": fwd_gen - p["fwd/backbone"] - p["fwd/neck"],
        "fwd: rasterizer": p["fwd/model"] - fwd_gen - p["fwd/bev_head"] - p.get("fwd/early_heads", 0.0),
        "fwd: BeV backbone + heads": p["fwd/bev_head"],
        "fwd: early heads": p.get("fwd/early_heads", 0.0),
        "fwd: loss": timings["forward"] - p["fwd/model"],
    }
    bwd_start = m["bwd_start"]
    order = [("bwd: loss + BeV backbone + heads", "bwd_in/head_done"), ("bwd: rasterizer", "bwd_in/raster_done"),
             ("bwd: gaussian heads + decoding", "bwd_in/heads_done"), ("bwd: neck", "bwd_in/neck_done")]
    t = bwd_start
    for name, mark in order:
        parts[name] = m[mark] - t
        t = m[mark]
    parts["bwd: image backbone"] = timings["backward"] - (t - bwd_start)
    parts["optimizer (clip, AdamW, schedule)"] = timings["optimizer"]
    parts["step (all)"] = timings["step"]
    return parts


def cpu_info() -> dict:
    """The processor and the SIMD flags a training step's speed depends on (runtime/cpu_features.py)."""
    flags = cpu_flags()
    simd = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "avx512_vnni", "avx_vnni") if f in flags]
    return {"cpu": cpu_model(), "simd_flags": simd}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--autocast", default="fp32")
    ap.add_argument("--rasterizer", default="auto")
    ap.add_argument("--adamw", default="foreach")
    ap.add_argument("--layout", default="auto")
    ap.add_argument("--frame-cache", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    clock = Clock()
    with tempfile.TemporaryDirectory() as tmp:
        opts = TrainOptions(data=args.data, out=str(Path(tmp) / "run"), preset=args.preset, batch_size=args.batch_size,
                            steps=args.steps + args.warmup + 1, log_every=10**9, val_every=10**9, progress=False,
                            autocast=args.autocast, rasterizer=args.rasterizer, adamw=args.adamw, layout=args.layout,
                            frame_cache=args.frame_cache)
        run = Run.fresh(opts, DistInfo())
        layout = run.opts.layout
        instrument(run, clock)
        # the backward starts when optimizer_step calls it: mark it from the loss's own backward hook
        real = run.runner.forward

        def forward(batch):
            loss, logs = real(batch)
            loss.register_hook(lambda g: clock.marks.__setitem__("bwd_start", time.perf_counter()))
            return loss, logs
        run.runner.forward = forward
        rows = defaultdict(list)
        gen = run.steps()
        for i in range(args.steps + args.warmup):
            clock.reset()
            record = next(gen)
            if i >= args.warmup:
                for k, v in step_parts(clock, record.timings).items():
                    rows[k].append(v)
    med = {k: round(1000 * statistics.median(v), 1) for k, v in rows.items()}
    json.dump({**cpu_info(), "threads": args.threads, "batch_size": args.batch_size, "preset": args.preset,
               "autocast": args.autocast, "rasterizer": args.rasterizer, "adamw": args.adamw, "layout": layout,
               "frame_cache": bool(args.frame_cache), "steps": args.steps, "median_ms": med}, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
