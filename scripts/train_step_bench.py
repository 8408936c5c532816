"""Seconds per training step of set-ups interleaved step by step in one process (the machine is shared:
only same-run ratios mean anything). Each set-up is a `gbev train` run (`gaussianbev.training.run.Run`)
whose `steps()` this script drains, so data loading, the step and the optimizer are timed exactly as
training runs them. Needs the training extras.

    python scripts/train_step_bench.py --data DIR [--rounds 8] [--threads 2] [--runs fp32,fp32:fused:cache]
    python scripts/train_step_bench.py --data DIR --runs bf16:nhwc:torch,bf16:nhwc:numba

A run is colon-separated tokens, each from one group (unset = `gbev train`'s default):
autocast fp32 | bf16 | fp16 (CUDA); layout nhwc (channels-last, the default) | nchw | mixed (image
encoder NHWC, BeV side NCHW); compositing
auto | torch | numba; AdamW loop (the default) | foreach | fused; `cache` (decoded frames from a
memory-mapped uint8 cache, `--frame-cache`); `compile` (torch.compile, inductor, of the image encoder
and the BeV head: the parts without the rasterizer's custom autograd). Prints medians of the whole step (data included)
and of its compute (forward + backward + optimizer), and the ratios to the first run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

import torch

from gaussianbev.training.distributed import DistInfo
from gaussianbev.training.recipe import ADAMW_IMPLS, LAYOUTS, TrainOptions
from gaussianbev.training.run import Run

GROUPS = {"autocast": ("fp32", "bf16", "fp16"), "layout": LAYOUTS,
          "rasterizer": ("auto", "torch", "numba"), "adamw": ADAMW_IMPLS, "cache": ("cache",),
          "compile": ("compile",)}


def run_options(spec: str, base: dict, tmp: Path) -> TrainOptions:
    kw = dict(base, out=str(tmp / spec.replace(":", "_")))
    for token in spec.split(":"):
        group = next((g for g, vocab in GROUPS.items() if token in vocab), None)
        if group is None:
            raise SystemExit(f"unknown run token {token!r} in {spec!r}")
        if group == "compile":
            continue  # applied to the built run (compiled)
        if group == "cache":
            kw["frame_cache"] = str(tmp / "frame_cache")  # shared by the runs that use it: filled once
        else:
            kw[group] = token
    return TrainOptions(**kw)


def compiled(run: Run) -> Run:
    """The run with its image encoder and BeV head under torch.compile (the first steps compile)."""
    model = run.module.model
    parts = [model.generator, "backbone"], [model.generator, "neck"], [model, "bev_head"]
    for owner, name in parts:
        if hasattr(owner, name):
            setattr(owner, name, torch.compile(getattr(owner, name)))
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a scene dir with gt/ (gbev synth)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--runs", default="fp32,fp32:foreach,fp32:fused")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    steps = args.rounds + args.warmup
    base = dict(data=args.data, preset=args.preset, batch_size=args.batch_size, steps=steps + 1, workers=args.workers,
                log_every=10**9, val_every=10**9, progress=False, device=args.device)
    info = DistInfo(device=args.device)
    with tempfile.TemporaryDirectory() as tmp:
        runs = {spec: Run.fresh(run_options(spec, base, Path(tmp)), info) for spec in args.runs.split(",")}
        runs = {spec: compiled(run) if "compile" in spec.split(":") else run for spec, run in runs.items()}
        gens = {spec: run.steps() for spec, run in runs.items()}
        times: dict[str, list[dict]] = {spec: [] for spec in runs}
        for i in range(steps):
            for spec, gen in gens.items():  # interleaved: every set-up sees the same load
                record = next(gen)
                if i >= args.warmup:
                    times[spec].append(record.timings)
    med = {spec: {part: statistics.median(t[part] for t in ts) for part in ts[0]} for spec, ts in times.items()}
    for m in med.values():
        m["compute"] = m["forward"] + m["backward"] + m["optimizer"]
    first = next(iter(med))
    print(json.dumps({
        "threads": args.threads, "batch_size": args.batch_size, "rounds": args.rounds, "device": args.device,
        "sec_per_step": {s: round(m["step"], 3) for s, m in med.items()},
        "sec_compute": {s: round(m["compute"], 3) for s, m in med.items()},
        "sec_parts": {s: {k: round(v, 4) for k, v in m.items()} for s, m in med.items()},
        f"speedup_vs_{first}": {s: round(med[first]["step"] / m["step"], 2) for s, m in med.items()},
    }))


if __name__ == "__main__":
    main()
