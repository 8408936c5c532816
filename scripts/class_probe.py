"""Why a class scores 0: the model's mean probability on the class's own cells (and elsewhere) and its
IoU over a range of thresholds, for one or more checkpoints on a validation split (torch path).
docs/training.md ("Pedestrians") quotes it.

    python scripts/class_probe.py --data VAL --class pedestrian CKPT [CKPT ...] [--frames 30]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from gaussianbev.checkpoint import load_model
from gaussianbev.data import Augmentation, SceneDataset, collate
from gaussianbev.runtime.bev_grid import CLASSES
from gaussianbev.runtime.metrics import IoUAccumulator

THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5)


def probe(ckpt: str, data: str, cls: int, frames: int, batch: int = 2) -> dict:
    model, cfg, _ = load_model(ckpt)
    model.eval()
    ds = SceneDataset(data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation.none(), 0)
    n = min(frames, len(ds))
    accs = [IoUAccumulator(classes=(CLASSES[cls],), threshold=t) for t in THRESHOLDS]
    on, off = [], []
    with torch.no_grad():
        for i in range(0, n, batch):
            b = collate([ds[j] for j in range(i, min(i + batch, n))])
            p = torch.sigmoid(model(b["images"], b["intrinsics"], b["cam2ego"])["seg"][:, cls].float())
            gt = b["masks"][:, cls] > 0.5
            valid = b["valid"][:, cls] > 0.5
            if gt.any():
                on.append(p[gt].mean().item())
            off.append(p[valid & ~gt].mean().item())
            for acc in accs:
                acc.update(p[:, None].numpy(), gt[:, None].numpy(), ~valid[:, None].numpy())
    return {"ckpt": ckpt, "frames": n, "p_on_class": float(np.mean(on)) if on else float("nan"),
            "p_elsewhere": float(np.mean(off)), "iou": {t: acc.result()["iou"][CLASSES[cls]] for t, acc in zip(THRESHOLDS, accs)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--data", required=True)
    ap.add_argument("--class", dest="cls", default="pedestrian", choices=CLASSES)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"| checkpoint | mean p on {args.cls} cells | mean p elsewhere | "
          + " | ".join(f"IoU @ {t}" for t in THRESHOLDS) + " |")
    print("|---|---|---|" + "---|" * len(THRESHOLDS))
    for ckpt in args.ckpts:
        r = probe(ckpt, args.data, CLASSES.index(args.cls), args.frames)
        print(f"| {ckpt} | {r['p_on_class']:.4f} | {r['p_elsewhere']:.5f} | "
              + " | ".join(f"{v:.1f}" for v in r["iou"].values()) + " |")


if __name__ == "__main__":
    main()
