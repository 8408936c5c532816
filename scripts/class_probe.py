"""Why a class scores 0: the model's mean probability on the class's own cells (and elsewhere) and its
IoU over a range of thresholds, for one or more checkpoints on a validation split (torch path).
docs/training.md ("Pedestrians") quotes it.

    python scripts/class_probe.py --data VAL --class pedestrian CKPT [CKPT ...] [--frames 30]
        [--bands 0,10,20,40]

With --bands, the same figures per ring of distance from the ego (metres, cell centres): whether a
class is missed everywhere or only where the cameras give it too few pixels.

With --errors, where the IoU at one threshold is lost instead: predicted and true cells, precision and
recall, the true objects (8-connected components) hit / one cell off / missed, and the size of the
predicted blobs. A small class painted as wide blobs has high recall and low precision.

With --depth, the depth head's error on the feature pixels whose ground-truth depth lands on a vehicle,
on a pedestrian, or on neither (`SceneDataset`'s depth_object): where each class's gaussians are placed
along their rays.

With --oracle-depth T, every class's IoU at threshold T twice: as the model is, and with the disparity
head's output replaced by the ground-truth depth (eq. 1 inverted) wherever that depth is known, the
rest of the model untouched. What perfect depth would buy a model trained on its own.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from gaussianbev.data.dataset import Augmentation, SceneDataset, collate
from gaussianbev.runtime.evaluation.metrics import IoUAccumulator
from gaussianbev.runtime.geometry.bev_grid import CLASSES, OBJECT_CLASSES
from gaussianbev.training.checkpoint import load_model

THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)


def _load(ckpt: str):
    model, cfg, _ = load_model(ckpt)
    return model.eval(), cfg


class _OracleDisparity(torch.nn.Module):
    """Stands in for the disparity head: the logit of d = 1 / (1 + z ref_focal / f_n) (eq. 1 solved for d)
    at the true depth z where it is known (> 0), the head's own logit elsewhere."""

    def __init__(self, head: torch.nn.Module, ref_focal: float) -> None:
        super().__init__()
        self.head, self.ref_focal = head, ref_focal
        self.depth = self.k = None  # (B*N, H_F, W_F) and (B*N, 3, 3), set per batch

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        own = self.head(feats)
        f_n = 0.5 * (self.k[:, 0, 0] + self.k[:, 1, 1])[:, None, None]
        z = self.depth.clamp(min=1e-3)
        oracle = torch.log(f_n / (self.ref_focal * z))[:, None]  # logit(d) = log(d / (1 - d))
        return torch.where(self.depth[:, None] > 0, oracle.to(own.dtype), own)


def _batches(model, cfg, data: str, frames: int, batch: int = 2, oracle_depth: bool = False):
    """The model's outputs on the split's first `frames` frames, un-augmented: (batch, outputs) pairs."""
    ds = SceneDataset(data, (cfg.input_h, cfg.input_w), cfg.bev, Augmentation.none(), 0)
    n = min(frames, len(ds))
    if oracle_depth:
        if not hasattr(model, "generator"):
            raise SystemExit("--oracle-depth needs the gaussian lift (the projection lift has no disparity head)")
        gen = model.generator
        own_head = gen.disparity_head
        gen.disparity_head = _OracleDisparity(own_head, gen.ref_focal)
    try:
        with torch.no_grad():
            for i in range(0, n, batch):
                b = collate([ds[j] for j in range(i, min(i + batch, n))])
                if oracle_depth:
                    gen.disparity_head.depth = b["depth"].flatten(0, 1)
                    gen.disparity_head.k = b["intrinsics"].flatten(0, 1)
                yield b, model(b["images"], b["intrinsics"], b["cam2ego"])
    finally:
        if oracle_depth:
            gen.disparity_head = own_head


def probe(ckpt: str, data: str, cls: int, frames: int, bands: list[tuple[float, float]]) -> list[dict]:
    """One pass of the model over the split; the figures of each distance band."""
    model, cfg = _load(ckpt)
    n = 0
    xs, ys = cfg.bev.cell_centers()
    dist = np.hypot(xs[:, None], ys[None, :])
    rings = [torch.from_numpy((dist >= lo) & (dist < hi)) for lo, hi in bands]
    accs = [[IoUAccumulator(classes=(CLASSES[cls],), threshold=t) for t in THRESHOLDS] for _ in bands]
    on, off, cells = [[] for _ in bands], [[] for _ in bands], [0] * len(bands)
    for b, out in _batches(model, cfg, data, frames):
        n += len(b["images"])
        p = torch.sigmoid(out["seg"][:, cls].float())
        for k, ring in enumerate(rings):
            valid = (b["valid"][:, cls] > 0.5) & ring
            gt = (b["masks"][:, cls] > 0.5) & valid
            cells[k] += int(gt.sum())
            if gt.any():
                on[k].append(p[gt].mean().item())
            off[k].append(p[valid & ~gt].mean().item())
            for acc in accs[k]:
                acc.update(p[:, None].numpy(), gt[:, None].numpy(), valid[:, None].numpy())
    return [{"band": band, "frames": n, "cells": cells[k],
             "p_on_class": float(np.mean(on[k])) if on[k] else float("nan"),
             "p_elsewhere": float(np.mean(off[k])),
             "iou": {t: acc.result()["iou"][CLASSES[cls]] for t, acc in zip(THRESHOLDS, accs[k])}}
            for k, band in enumerate(bands)]


def _components(mask: np.ndarray) -> list[np.ndarray]:
    n, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return [labels == c for c in range(1, n)]


def _grow(mask: np.ndarray, cells: int) -> np.ndarray:
    k = 2 * cells + 1
    return cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)


def errors(ckpt: str, data: str, cls: int, frames: int, threshold: float) -> dict:
    """Where the IoU at `threshold` goes: cell counts, object hits and the size of the predicted blobs."""
    model, cfg = _load(ckpt)
    r = {"frames": 0, "tp": 0, "fp": 0, "fn": 0, "objects": 0, "hit": 0, "one_off": 0, "blobs": 0, "blob_cells": 0}
    for b, out in _batches(model, cfg, data, frames):
        p = torch.sigmoid(out["seg"][:, cls].float()).numpy()
        valid = b["valid"][:, cls].numpy() > 0.5
        gt = (b["masks"][:, cls].numpy() > 0.5) & valid
        r["frames"] += p.shape[0]
        for k in range(p.shape[0]):
            pred = (p[k] > threshold) & valid[k]
            r["tp"] += int((pred & gt[k]).sum())
            r["fp"] += int((pred & ~gt[k]).sum())
            r["fn"] += int((~pred & gt[k]).sum())
            for obj in _components(gt[k]):
                r["objects"] += 1
                if (pred & obj).any():
                    r["hit"] += 1
                elif (pred & _grow(obj, 1)).any():
                    r["one_off"] += 1
            blobs = _components(pred)
            r["blobs"] += len(blobs)
            r["blob_cells"] += sum(int(m.sum()) for m in blobs)
    return r


def depth_errors(ckpt: str, data: str, frames: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Signed depth error (predicted - true, metres) and true depth of every known feature pixel, by the
    class of the surface it lands on (depth_object: an index into OBJECT_CLASSES, -1 none)."""
    model, cfg = _load(ckpt)
    err, true, obj = [], [], []
    for b, out in _batches(model, cfg, data, frames):
        z, zt, o = out["depth"].float().numpy(), b["depth"].numpy(), b["depth_object"].numpy()
        known = zt > 0
        err.append(z[known] - zt[known]), true.append(zt[known]), obj.append(o[known])
    err, true, obj = map(np.concatenate, (err, true, obj))
    surfaces = {"none": -1, **{name: k for k, name in enumerate(OBJECT_CLASSES)}}
    return {name: (err[obj == k], true[obj == k]) for name, k in surfaces.items()}


def oracle_iou(ckpt: str, data: str, frames: int, threshold: float) -> dict[str, dict[str, float]]:
    """Per-class IoU at `threshold` with the model's own depth and with the true depth."""
    model, cfg = _load(ckpt)
    out = {}
    for name, oracle in (("own depth", False), ("true depth", True)):
        acc = IoUAccumulator(classes=cfg.classes, threshold=threshold)
        for b, o in _batches(model, cfg, data, frames, oracle_depth=oracle):
            acc.update(o["seg"].float().numpy(), b["masks"].numpy(), b["valid"].numpy() > 0.5, logits=True)
        out[name] = acc.iou()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--data", required=True)
    ap.add_argument("--class", dest="cls", default="pedestrian", choices=CLASSES)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--bands", default=None, help="ring edges in metres, e.g. 0,10,20,40")
    ap.add_argument("--errors", type=float, default=None, metavar="THRESHOLD",
                    help="instead: where the IoU at this threshold is lost (cells, objects, blob sizes)")
    ap.add_argument("--depth", action="store_true",
                    help="instead: the depth head's error on vehicle, pedestrian and other pixels")
    ap.add_argument("--oracle-depth", type=float, default=None, metavar="THRESHOLD",
                    help="instead: every class's IoU at this threshold with the model's depth and with the true depth")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.oracle_depth is not None:
        print("| checkpoint | depth | " + " | ".join(CLASSES) + " |")
        print("|---|---|" + "---|" * len(CLASSES))
        for ckpt in args.ckpts:
            for name, iou in oracle_iou(ckpt, args.data, args.frames, args.oracle_depth).items():
                print(f"| {ckpt} | {name} | " + " | ".join(f"{iou[c]:.1f}" for c in CLASSES) + " |", flush=True)
        return
    if args.depth:
        print("| checkpoint | surface | pixels | median true depth (m) | median abs error (m) | median relative error "
              "| mean signed error (m) |")
        print("|---|---|---|---|---|---|---|")
        for ckpt in args.ckpts:
            for name, (e, t) in depth_errors(ckpt, args.data, args.frames).items():
                if len(e):
                    print(f"| {ckpt} | {name} | {len(e)} | {np.median(t):.1f} | {np.median(np.abs(e)):.2f} | "
                          f"{np.median(np.abs(e) / t):.3f} | {e.mean():+.2f} |", flush=True)
        return
    if args.errors is not None:
        print(f"| checkpoint | IoU @ {args.errors:g} | predicted / true cells | precision | recall | "
              "true objects: hit / one cell off / missed | predicted blobs | mean blob (cells) |")
        print("|---|---|---|---|---|---|---|---|")
        for ckpt in args.ckpts:
            r = errors(ckpt, args.data, CLASSES.index(args.cls), args.frames, args.errors)
            tp, fp, fn = r["tp"], r["fp"], r["fn"]
            missed = r["objects"] - r["hit"] - r["one_off"]
            print(f"| {ckpt} | {100 * tp / max(tp + fp + fn, 1):.1f} | {tp + fp} / {tp + fn} | "
                  f"{tp / max(tp + fp, 1):.2f} | "
                  f"{tp / max(tp + fn, 1):.2f} | {r['hit']} / {r['one_off']} / {missed} | {r['blobs']} | "
                  f"{r['blob_cells'] / max(r['blobs'], 1):.1f} |", flush=True)
        return
    edges = [float(e) for e in args.bands.split(",")] if args.bands else [0.0, float("inf")]
    bands = list(zip(edges[:-1], edges[1:]))
    print(f"| checkpoint | metres | {args.cls} cells | mean p on {args.cls} cells | mean p elsewhere | "
          + " | ".join(f"IoU @ {t}" for t in THRESHOLDS) + " |")
    print("|---|---|---|---|---|" + "---|" * len(THRESHOLDS))
    for ckpt in args.ckpts:
        for r in probe(ckpt, args.data, CLASSES.index(args.cls), args.frames, bands):
            band = r["band"]
            print(f"| {ckpt} | {band[0]:g}-{band[1]:g} | {r['cells']} | {r['p_on_class']:.4f} | "
                  f"{r['p_elsewhere']:.5f} | "
                  + " | ".join(f"{v:.1f}" for v in r["iou"].values()) + " |", flush=True)


if __name__ == "__main__":
    main()
