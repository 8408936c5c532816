"""Why a class scores 0: the model's mean probability on the class's own cells (and elsewhere) and its
IoU over a range of thresholds, for one or more checkpoints on a validation split (torch path).
docs/training.md ("Pedestrians") quotes it.

    python scripts/class_probe.py --data VAL --class pedestrian CKPT [CKPT ...] [--frames 30]
        [--bands 0,10,20,40]

With --bands, the same figures per ring of distance from the ego (metres, cell centres): whether a
class is missed everywhere or only where the cameras give it too few pixels.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from gaussianbev.checkpoint import load_model
from gaussianbev.data import Augmentation, SceneDataset, collate
from gaussianbev.runtime.bev_grid import CLASSES
from gaussianbev.runtime.metrics import IoUAccumulator

THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)


def probe(ckpt: str, data: str, cls: int, frames: int, bands: list[tuple[float, float]], batch: int = 2) -> list[dict]:
    """One pass of the model over the split; the figures of each distance band."""
    model, cfg, _ = load_model(ckpt)
    model.eval()
    ds = SceneDataset(data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation.none(), 0)
    n = min(frames, len(ds))
    xs, ys = cfg.bev.cell_centers()
    dist = np.hypot(xs[:, None], ys[None, :])
    rings = [torch.from_numpy((dist >= lo) & (dist < hi)) for lo, hi in bands]
    accs = [[IoUAccumulator(classes=(CLASSES[cls],), threshold=t) for t in THRESHOLDS] for _ in bands]
    on, off, cells = [[] for _ in bands], [[] for _ in bands], [0] * len(bands)
    with torch.no_grad():
        for i in range(0, n, batch):
            b = collate([ds[j] for j in range(i, min(i + batch, n))])
            p = torch.sigmoid(model(b["images"], b["intrinsics"], b["cam2ego"])["seg"][:, cls].float())
            for k, ring in enumerate(rings):
                valid = (b["valid"][:, cls] > 0.5) & ring
                gt = (b["masks"][:, cls] > 0.5) & valid
                cells[k] += int(gt.sum())
                if gt.any():
                    on[k].append(p[gt].mean().item())
                off[k].append(p[valid & ~gt].mean().item())
                for acc in accs[k]:
                    acc.update(p[:, None].numpy(), gt[:, None].numpy(), ~valid[:, None].numpy())
    return [{"band": band, "frames": n, "cells": cells[k], "p_on_class": float(np.mean(on[k])) if on[k] else float("nan"),
             "p_elsewhere": float(np.mean(off[k])),
             "iou": {t: acc.result()["iou"][CLASSES[cls]] for t, acc in zip(THRESHOLDS, accs[k])}}
            for k, band in enumerate(bands)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--data", required=True)
    ap.add_argument("--class", dest="cls", default="pedestrian", choices=CLASSES)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bands", default=None, help="ring edges in metres, e.g. 0,10,20,40")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    edges = [float(e) for e in args.bands.split(",")] if args.bands else [0.0, float("inf")]
    bands = list(zip(edges[:-1], edges[1:]))
    print(f"| checkpoint | metres | {args.cls} cells | mean p on {args.cls} cells | mean p elsewhere | "
          + " | ".join(f"IoU @ {t}" for t in THRESHOLDS) + " |")
    print("|---|---|---|---|---|" + "---|" * len(THRESHOLDS))
    for ckpt in args.ckpts:
        for r in probe(ckpt, args.data, CLASSES.index(args.cls), args.frames, bands):
            band = r["band"]
            print(f"| {ckpt} | {band[0]:g}-{band[1]:g} | {r['cells']} | {r['p_on_class']:.4f} | {r['p_elsewhere']:.5f} | "
                  + " | ".join(f"{v:.1f}" for v in r["iou"].values()) + " |", flush=True)


if __name__ == "__main__":
    main()
