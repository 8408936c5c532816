"""Seconds per training step in float32 vs bfloat16 autocast (and NHWC vs NCHW), interleaved in one
process (the machine is shared: only same-run ratios mean anything). Needs the training extras.

    python scripts/train_step_bench.py --data DIR [--rounds 8] [--threads 2] [--runs fp32:nchw,fp32,bf16:nchw,bf16]
    python scripts/train_step_bench.py --data DIR --runs bf16:nhwc:torch,bf16:nhwc:numba

A run is PRECISION[:LAYOUT[:SPLAT]]: fp32 or bf16; nhwc (channels-last, what `gbev train` uses) or
nchw; the rasterizer's compositing backend, auto (the default: numba when installed), torch or numba.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from gaussianbev.data import Augmentation, SceneDataset, collate
from gaussianbev.losses import GaussianBeVLoss
from gaussianbev.model import build_model
from gaussianbev.train import TrainOptions, TrainStep, model_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a scene dir with gt/ (gbev synth)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", default="fp32:nchw,fp32,bf16:nchw,bf16")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = model_config(TrainOptions(data=args.data, out="", preset=args.preset))
    ds = SceneDataset(args.data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation(), 0, 0)
    bs = args.batch_size
    batches = [collate([ds[(i * bs + j) % len(ds)] for j in range(bs)]) for i in range(args.rounds + 2)]
    runs = {}
    for run in args.runs.split(","):
        prec, layout, splat = (run.split(":") + ["", ""])[:3]
        torch.manual_seed(0)
        model = build_model(cfg)
        model.rasterizer_backend = splat or "auto"
        if (layout or "nhwc") == "nhwc":
            model = model.to(memory_format=torch.channels_last)
        step = TrainStep(model, GaussianBeVLoss.from_config(cfg), prec)
        runs[f"{prec}:{layout or 'nhwc'}:{splat or 'auto'}"] = (step, torch.optim.AdamW(step.parameters(), 1e-3), [])

    def one(prec: str, batch: dict) -> float:
        step, opt, _ = runs[prec]
        t = time.perf_counter()
        loss, _ = step(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - t

    for i, batch in enumerate(batches):
        for prec, (_, _, times) in runs.items():  # interleaved: both see the same load
            dt = one(prec, batch)
            if i >= 2:  # two warm-up steps
                times.append(dt)
    med = {p: statistics.median(t) for p, (_, _, t) in runs.items()}
    base_name = next(iter(med))
    print(json.dumps({"threads": args.threads, "batch_size": bs, "rounds": args.rounds,
                      "sec_per_step": {p: round(v, 3) for p, v in med.items()},
                      f"speedup_vs_{base_name}": {p: round(med[base_name] / v, 2) for p, v in med.items()}}))


if __name__ == "__main__":
    main()
