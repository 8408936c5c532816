"""Where the gaussian lift puts its mass: the share of BeV cells that receive any, gaussian centres per
cell and footprint size by ring of distance from the ego car, at initialisation or for a checkpoint.
docs/ablation.md ("Levers") quotes it: the cold start and the thin far field of the paper's gaussian lift
in numbers.

    python scripts/lift_coverage.py --data VAL [--frames 10] [--ckpt CKPT | --preset tiny
        [--depth-init ground] [--scale-mode pixel] [--gaussians-per-pixel K] [--seed 0]]

A cell "receives mass" when the opacity the gaussians composite onto it, 1 - T (the BeV map of unit
features), exceeds --mass. Footprints are the 1-sigma semi-axes of each gaussian's BeV ellipse (the
rasterizer's Sigma2, without its low-pass), medians per ring of the gaussians' centres.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from gaussianbev.config import get_preset
from gaussianbev.data.dataset import Augmentation, SceneDataset, collate
from gaussianbev.nn.rasterizer import rasterize_bev

RINGS = ((0, 10), (10, 15), (15, 20), (20, 25), (25, 1e9))  # metres; the last ring is the grid's corners


def _model(args):
    if args.ckpt:
        from gaussianbev.training.checkpoint import load_model

        model, cfg, _ = load_model(args.ckpt)
        return model.eval(), cfg
    from gaussianbev.nn.model import build_model

    torch.manual_seed(args.seed)
    over = {k: v for k, v in (("depth_init", args.depth_init), ("scale_mode", args.scale_mode),
                              ("gaussians_per_pixel", args.gaussians_per_pixel)) if v}
    cfg = get_preset(args.preset).with_(**over)
    return build_model(cfg).eval(), cfg


def _footprint_axes(scales: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """(M, 2) major and minor 1-sigma semi-axes (metres) of the x-y block of R S S^T R^T."""
    from gaussianbev.nn.quaternion import quat_to_matrix

    r = quat_to_matrix(rotations / rotations.norm(dim=-1, keepdim=True))[:, :2, :]  # (M, 2, 3)
    cov = torch.einsum("mij,mj,mkj->mik", r, scales * scales, r)
    return torch.linalg.eigvalsh(cov).clamp(min=0).sqrt().flip(-1)


def coverage(args) -> dict:
    model, cfg = _model(args)
    grid = cfg.bev
    xs, ys = grid.cell_centers()
    dist = np.hypot(xs[:, None], ys[None, :])
    ds = SceneDataset(args.data, (cfg.input_h, cfg.input_w), grid, Augmentation.none(), 0)
    n = min(args.frames, len(ds))
    mass, centres, axes, g_dist = [], np.zeros(dist.shape), [], []
    with torch.no_grad():
        for i in range(n):
            b = collate([ds[i]])
            g, _ = model.generator(b["images"][0], b["intrinsics"][0], b["cam2ego"][0])
            ones = torch.ones(g.positions.shape[0], 1)
            mass.append(rasterize_bev(g.positions, g.scales, g.rotations, g.opacities, ones, grid, backend="torch")
                        [0].numpy())
            p = g.positions[:, :2].numpy()
            row = np.floor((grid.x_max - p[:, 0]) / grid.resolution).astype(int)
            col = np.floor((grid.y_max - p[:, 1]) / grid.resolution).astype(int)
            inside = (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width)
            np.add.at(centres, (row[inside], col[inside]), 1.0)
            axes.append(_footprint_axes(g.scales.double(), g.rotations.double()).numpy())
            g_dist.append(np.hypot(p[:, 0], p[:, 1]))
    mass_map = np.mean([m > args.mass for m in mass], axis=0)
    axes, g_dist = np.concatenate(axes), np.concatenate(g_dist)
    rings = []
    for lo, hi in RINGS:
        cells = (dist >= lo) & (dist < hi)
        own = (g_dist >= lo) & (g_dist < hi)
        rings.append({"ring": f"{lo}-{hi if hi < 1e8 else 'corner'} m",
                      "cells_with_mass": float(mass_map[cells].mean()),
                      "centres_per_cell": float(centres[cells].sum() / (cells.sum() * n)),
                      "major_m": float(np.median(axes[own, 0])) if own.any() else float("nan"),
                      "minor_m": float(np.median(axes[own, 1])) if own.any() else float("nan")})
    return {"cells_with_mass": float(mass_map.mean()), "frames": n,
            "in_grid": float(centres.sum() / axes.shape[0]), "rings": rings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--ckpt", default=None)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--depth-init", default=None)
    ap.add_argument("--scale-mode", default=None)
    ap.add_argument("--gaussians-per-pixel", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mass", type=float, default=0.05, help="1 - T above which a cell receives mass")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    r = coverage(args)
    print(f"cells with mass {100 * r['cells_with_mass']:.1f} %, gaussian centres inside the grid "
          f"{100 * r['in_grid']:.1f} % ({r['frames']} frames)")
    print("| ring | cells with mass | centres per cell | footprint major (m) | minor (m) |")
    print("|---|---|---|---|---|")
    for x in r["rings"]:
        print(f"| {x['ring']} | {100 * x['cells_with_mass']:.1f} % | {x['centres_per_cell']:.3f} | "
              f"{x['major_m']:.2f} | {x['minor_m']:.2f} |")


if __name__ == "__main__":
    main()
