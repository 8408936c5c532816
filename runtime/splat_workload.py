"""The canonical splatter benchmark workload and its matmul-rate bound (for `gbev bench --splat-only`).

Compositing P (pixel, gaussian) pairs of C-dim features is at least 2 P C flops, so a splatter can
at best run at the machine's dense float32 matmul rate R: bound = 2 P C / R, and splat time / bound
is an efficiency figure comparable across machines.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .bev_grid import BevGrid


@dataclass(frozen=True)
class SplatWorkload:
    positions: np.ndarray  # (M, 3) float32, ego metres
    scales: np.ndarray  # (M, 3) float32, metres
    rotations: np.ndarray  # (M, 4) float32, unit quaternions (w, x, y, z)
    opacities: np.ndarray  # (M, 1) float32
    features: np.ndarray  # (M, C) float32
    grid: BevGrid

    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.positions, self.scales, self.rotations, self.opacities, self.features


def canonical_workload(seed: int = 0, m: int = 10_080, c: int = 128, grid: BevGrid | None = None) -> SplatWorkload:
    """The paper-sized workload: M = 6 x 28 x 60 gaussians, C = 128, 200 x 200 BeV at 0.5 m.

    Centres uniform over the grid's x-y extent, heights U(-2, 3) m, scales |N(0, 1)| + 0.2 m per axis,
    uniformly random rotations (normalised 4D normals), opacities U(0, 1), features N(0, 1).
    """
    grid = grid or BevGrid(-50.0, 50.0, -50.0, 50.0, 0.5)
    rng = np.random.default_rng(seed)
    pos = np.stack([
        rng.uniform(grid.x_min, grid.x_max, m),
        rng.uniform(grid.y_min, grid.y_max, m),
        rng.uniform(-2.0, 3.0, m),
    ], axis=-1)
    scales = np.abs(rng.standard_normal((m, 3))) + 0.2
    q = rng.standard_normal((m, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    opac = rng.uniform(0.0, 1.0, (m, 1))
    feats = rng.standard_normal((m, c))
    f32 = np.float32
    return SplatWorkload(pos.astype(f32), scales.astype(f32), q.astype(f32), opac.astype(f32), feats.astype(f32), grid)


def matmul_rate(seconds: float = 0.5, n: int = 512) -> float:
    """Measured float32 matmul rate of this machine with NumPy, in flop/s (median over repeats)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    b = rng.standard_normal((n, n)).astype(np.float32)
    out = np.empty((n, n), np.float32)
    np.matmul(a, b, out=out)  # warm-up (thread pool, caches)
    times: list[float] = []
    t_end = time.perf_counter() + seconds
    while len(times) < 5 or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        np.matmul(a, b, out=out)
        times.append(time.perf_counter() - t0)
    return 2.0 * n**3 / float(np.median(times))


def bound_seconds(pairs_composited: int, channels: int, rate: float) -> float:
    """Time a splatter needs at least: 2 P C flops at the matmul rate `rate` (flop/s)."""
    return 2.0 * pairs_composited * channels / rate
