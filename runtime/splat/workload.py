"""The canonical splatter benchmark workload, its matmul-rate bound and the one timing harness of a backend
(`gbev bench --splat-only` and `python -m gaussianbev.runtime.splat.workload` both time through `time_backend`).

Compositing P (pixel, gaussian) pairs of C-dim features is at least 2 P C flops, so a splatter can
at best run at the machine's dense float32 matmul rate R: bound = 2 P C / R, and splat time / bound
is an efficiency figure comparable across machines.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from ..geometry.bev_grid import BevGrid
from .contract import SplatStats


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


def matmul_rate(seconds: float = 0.5, n: int = 512, threads: int = 1) -> float:
    """Float32 matmul rate of this machine with NumPy on `threads` BLAS threads, flop/s (fastest repeat).

    Measure it with the thread count the splatter runs on, so time / bound compares like with like:
    NumPy's bundled OpenBLAS is switched to `threads` for the measurement (the mechanism the NumPy
    splatter uses for its own call, `numpy_backend.blas_threads`), whatever OPENBLAS_NUM_THREADS says.
    Not the median but the fastest of many short repeats (one n^3 matmul each, >= 10, for about
    `seconds`): on a machine shared with other jobs a repeat during which another process holds a
    core runs slower (with several BLAS threads ~30x slower, as threads wait at barriers), and the
    fastest repeat is what the hardware does, so the bound stays a true lower bound. With one thread
    this reads ~150-170 GFLOP/s per core here even at load 4; with two it can still collapse when
    both cores are never free together, which `gbev bench --splat-only` flags.
    """
    from .numpy_backend import blas_threads

    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n)).astype(np.float32)
    b = rng.standard_normal((n, n)).astype(np.float32)
    out = np.empty((n, n), np.float32)
    with blas_threads(threads):
        for _ in range(2):  # warm-up (thread pool, caches)
            np.matmul(a, b, out=out)
        times: list[float] = []
        t_end = time.perf_counter() + seconds
        while len(times) < 10 or time.perf_counter() < t_end:
            t0 = time.perf_counter()
            np.matmul(a, b, out=out)
            times.append(time.perf_counter() - t0)
    return 2.0 * n**3 / float(min(times))


def bound_rate(seconds: float = 0.5, n: int = 512, threads: int = 1) -> dict:
    """The matmul rate the bound of a `threads`-thread splat uses, and what it is made of (flop/s).

    `measured`: `matmul_rate` on `threads` BLAS threads; `one_thread`: on one (robust under load);
    `rate` = max(measured, threads x one_thread), the strictest honest rate: on a quiet machine the two
    agree, on a busy one multi-threaded BLAS collapses (`contended`: measured per thread under half
    the one-thread rate; 6.8 instead of ~150 GFLOP/s per thread here at load 5) and would make the
    bound, and so the efficiency figure, flatter the splatter.
    """
    measured = matmul_rate(seconds, n, threads)
    one = measured if threads == 1 else matmul_rate(seconds, n, 1)
    rate = max(measured, threads * one)
    return {"rate": rate, "per_thread": rate / threads, "threads": threads, "measured": measured,
            "one_thread": one, "contended": bool(measured / threads < 0.5 * one)}


def bound_seconds(pairs_composited: int, channels: int, rate: float) -> float:
    """Time a splatter needs at least: 2 P C flops at the matmul rate `rate` (flop/s)."""
    return 2.0 * pairs_composited * channels / rate


@dataclass
class BackendTiming:
    """Samples of one backend on one workload: wall and process-CPU seconds per measured call."""

    backend: str  # the splat function's name (splat_bev, splat_bev_numba)
    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)
    stats: SplatStats | None = None  # of the last call


def fixed_loop(n: int, warmup: int = 0) -> Callable[[Callable[[int], None]], int]:
    """A loop driver for `time_backend`: `warmup` unmeasured calls (i < 0), then `n` measured ones."""
    def run(step: Callable[[int], None]) -> int:
        for i in range(-warmup, n):
            step(i)
        return n

    return run


def time_backend(backend: str, wl: SplatWorkload, loop: Callable[[Callable[[int], None]], int],
                 threads: int = 1) -> BackendTiming:
    """Time `get_splatter(backend)` on `wl`, reusing one output buffer as a runtime would.

    One untimed call first compiles numba's kernels (or loads them from its cache); then `loop(step)`
    calls step(i) for i < 0 (warm-up, not recorded) and i >= 0 (recorded): `fixed_loop(n)` or
    `gaussianbev.runtime.evaluation.bench.Loop.run` (iterations or a duration).
    """
    from . import get_splatter

    fn = get_splatter(backend)
    buf = np.empty((wl.features.shape[1],) + wl.grid.shape, np.float32)
    fn(*wl.arrays(), wl.grid, out=buf, threads=threads)
    res = BackendTiming(fn.__name__)

    def step(i: int) -> None:
        t0, c0 = time.perf_counter(), time.process_time()
        _, st = fn(*wl.arrays(), wl.grid, out=buf, threads=threads)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if i >= 0:
            res.wall.append(dt)
            res.cpu.append(dc)
            res.stats = st

    loop(step)
    return res


def benchmark(backend: str = "auto", seed: int = 0, repeats: int = 7, rate_seconds: float = 0.5,
              rate: float | None = None, threads: int = 1) -> dict:
    """One backend on the canonical workload with `threads` threads: median (and min) of `repeats`
    runs after the warm-up call, the CPU time (process time, robust to other jobs at one thread), P,
    R and the ratio to the bound.

    R (`bound_rate`) is measured in the same run, first, for the same number of threads (right after a
    splat, BLAS threads run slow for a while: their OpenMP / thread-pool neighbours are still
    spinning or asleep).
    """
    rate = bound_rate(rate_seconds, threads=threads)["rate"] if rate is None else rate
    wl = canonical_workload(seed)
    t = time_backend(backend, wl, fixed_loop(repeats), threads=threads)
    bound = bound_seconds(t.stats.pairs_composited, wl.features.shape[1], rate)
    median = float(np.median(t.wall))
    return {
        "backend": t.backend, "threads": threads, "time_s": median, "time_min_s": float(min(t.wall)),
        "cpu_s": float(np.median(t.cpu)), "pairs": t.stats.pairs_composited, "rate_flops": rate,
        "rate_flops_per_core": rate / threads, "bound_s": bound, "ratio": median / bound,
    }


def _main(argv: Iterator[str]) -> None:
    from . import numba_available

    args = list(argv)
    n_threads = int(args[0]) if args else 1
    rate = bound_rate(threads=n_threads)["rate"]
    for name in ["numpy"] + (["numba"] if numba_available() else []):
        r = benchmark(name, rate=rate, threads=n_threads)
        print(f"{name:6s} {n_threads} thread(s): median {r['time_s'] * 1e3:7.1f} ms  "
              f"min {r['time_min_s'] * 1e3:7.1f} ms  "
              f"CPU {r['cpu_s'] * 1e3:7.1f} ms  P {r['pairs']:,}  R {r['rate_flops'] / 1e9:6.1f} GFLOP/s "
              f"({r['rate_flops_per_core'] / 1e9:.1f} per thread)  bound {r['bound_s'] * 1e3:.2f} ms  "
              f"time/bound {r['ratio']:.1f}")


if __name__ == "__main__":  # python -m gaussianbev.runtime.splat.workload [threads]
    import sys

    _main(sys.argv[1:])
