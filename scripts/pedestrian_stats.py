"""Pedestrian statistics of the synthetic world's layouts (no rendering): per frame, inside a grid,
distances. Used for docs/synthetic-world.md (version 3: pedestrian groups).

    python scripts/pedestrian_stats.py [--seed 0] [--frames 200] [--extent 25]
"""

from __future__ import annotations

import argparse

import numpy as np

from gaussianbev.data.synth import SYNTH_VERSION, frame_rng
from gaussianbev.data.synth.world import random_world


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--extent", type=float, default=25.0, help="half-size of the grid to count in, metres")
    args = ap.parse_args()
    per_frame, inside, dist = [], [], []
    for i in range(args.frames):
        peds = [o for o in random_world(frame_rng(args.seed, i)).objects if o.kind == "pedestrian"]
        per_frame.append(len(peds))
        inside.append(sum(abs(o.box[0]) < args.extent and abs(o.box[1]) < args.extent for o in peds))
        dist += [float(np.hypot(o.box[0], o.box[1])) for o in peds]
    print(f"synth version {SYNTH_VERSION}, seed {args.seed}, {args.frames} frames: "
          f"{np.mean(per_frame):.1f} pedestrians per frame (max {max(per_frame)}), "
          f"{np.mean(inside):.2f} inside +-{args.extent:g} m, median distance {np.median(dist):.1f} m")


if __name__ == "__main__":
    main()
