"""Interleaved: one projection-lift training step (forward + backward, tiny preset, batch 2 x the synthetic
6-camera rig, 1 thread) with the sparse sampling matrix against the grid_sample path it replaced. Medians
of process CPU time over alternating repeats (the machine is shared):

    python scripts/bench_projection_lift.py [REPEATS]
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from gaussianbev.config import get_preset
from gaussianbev.data.synth.rig import make_rig
from gaussianbev.nn import projection_lift as pl
from gaussianbev.nn.model import build_model


def grid_sample_volume(self, feats, k, cam2ego, image_hw):
    """The lift as it was before the sampling matrix: grid_sample per camera, then the camera average."""
    b, n, c = feats.shape[:3]
    h, w = self.grid.shape
    uv, visible = pl.project_points(self.voxels, k.flatten(0, 1), cam2ego.flatten(0, 1), image_hw, self.min_depth)
    ff = feats.flatten(0, 1)
    h_f, w_f = ff.shape[-2:]
    f = pl.feature_coords(uv)
    norm = torch.stack([2 * f[..., 0] / max(w_f - 1, 1) - 1, 2 * f[..., 1] / max(h_f - 1, 1) - 1], dim=-1)
    norm = torch.where(visible[..., None], norm, torch.zeros_like(norm))
    s = F.grid_sample(ff, norm[:, None], mode="bilinear", padding_mode="border", align_corners=True)[:, :, 0]
    s = torch.where(visible[:, None], s, torch.zeros_like(s))
    total = s.reshape(b, n, c, -1).sum(dim=1)
    seen = visible.reshape(b, n, -1).sum(dim=1).clamp_min(1).to(total.dtype)
    return (total / seen[:, None]).reshape(b, c, self.z, h, w)


def main(repeats: int) -> None:
    torch.set_num_threads(1)
    cfg = get_preset("tiny").with_(lift="projection")
    model = build_model(cfg)
    cams = make_rig(cfg.input_w, cfg.input_h)
    b = 2
    k = torch.tensor(np.stack([c.K for c in cams]), dtype=torch.float32).expand(b, -1, 3, 3)
    t = torch.tensor(np.stack([c.cam2ego for c in cams]), dtype=torch.float32).expand(b, -1, 4, 4)
    images = torch.randn(b, len(cams), 3, cfg.input_h, cfg.input_w)

    def step() -> None:
        model.zero_grad()
        out = model(images, k, t)
        (out["seg"].square().mean() + out["bev"].square().mean()).backward()

    paths = {"grid_sample": grid_sample_volume, "sparse": pl.ProjectionLift.volume}
    times: dict[str, list[float]] = {name: [] for name in paths}
    step()  # warm-up
    for _ in range(repeats):
        for name, volume in paths.items():
            pl.ProjectionLift.volume = volume
            start = time.process_time()
            step()
            times[name].append(time.process_time() - start)
    med = {name: statistics.median(v) for name, v in times.items()}
    print(f"median CPU s/step over {repeats}: grid_sample {med['grid_sample']:.3f}, sparse {med['sparse']:.3f}, "
          f"speed-up {med['grid_sample'] / med['sparse']:.2f}x")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
