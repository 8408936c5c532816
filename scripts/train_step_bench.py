"""Seconds per training step of the tiny preset in float32 vs bfloat16 autocast, interleaved in one
process (the machine is shared: only same-run ratios mean anything). Needs the training extras.

    python scripts/train_step_bench.py --data DIR [--rounds 8] [--threads 2] [--channels-last]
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
    ap.add_argument("--precisions", default="fp32,bf16")
    ap.add_argument("--channels-last", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = model_config(TrainOptions(data=args.data, out="", preset=args.preset))
    ds = SceneDataset(args.data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation(), 0, 0)
    bs = args.batch_size
    batches = [collate([ds[(i * bs + j) % len(ds)] for j in range(bs)]) for i in range(args.rounds + 2)]
    runs = {}
    for prec in args.precisions.split(","):
        torch.manual_seed(0)
        model = build_model(cfg)
        if args.channels_last:
            model = model.to(memory_format=torch.channels_last)
        step = TrainStep(model, GaussianBeVLoss.from_config(cfg), prec)
        runs[prec] = (step, torch.optim.AdamW(step.parameters(), 1e-3), [])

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
    base = med.get("fp32", next(iter(med.values())))
    print(json.dumps({"threads": args.threads, "batch_size": bs, "rounds": args.rounds,
                      "channels_last": args.channels_last,
                      "sec_per_step": {p: round(v, 3) for p, v in med.items()},
                      "speedup_vs_fp32": {p: round(base / v, 2) for p, v in med.items()}}))


if __name__ == "__main__":
    main()
