"""Seeded scene-dir generation: `generate_scene_dir(out, frames, seed)` is what `gbev synth` runs.

Frame i is a pure function of (seed, i, parameters): its random stream is SeedSequence([seed, i]),
so output is byte-identical for a seed whatever the number of worker processes. The dir is built
next to `out` under a temporary name and renamed into place at the end (runtime.staging): an
interrupted run never leaves a half-written scene dir, and a killed one's leftovers go on the next run.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from gaussianbev.runtime.errors import ParameterError, UserError
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.scene.scene_format import Calib, frame_id, write_calib, write_frame
from gaussianbev.runtime.staging import preflight, staging_dir

from .ground_truth import bev_ground_truth
from .renderer import Frame, Renderer
from .rig import DEFAULT_HEIGHT, DEFAULT_WIDTH, Rig, make_rig
from .world import World, random_world

SYNTH_VERSION = "3"  # 2: NumPy ground truth and layout (OpenCV-independent); 3: pedestrian groups


# Camera gains are drawn for at least this many cameras (the default rig's), so that a rig of up to six
# cameras sees the very frame nuscenes6 sees (roads, objects and look), whatever its camera count.
LOOK_CAMERAS = 6


@dataclass(frozen=True)
class SynthParams:
    """What a scene dir is rendered with; `rig` None is the default rig (nuscenes6) at width x height."""

    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    grid: BevGrid = field(default_factory=BevGrid)
    jpeg_quality: int = 92
    rig: Rig | None = None

    def cameras(self) -> list:
        return list(self.rig.cameras) if self.rig is not None else make_rig(self.width, self.height)

    def to_dict(self) -> dict:
        d = asdict(replace(self, rig=None))
        del d["rig"]
        d["grid"] = self.grid.to_dict()
        if self.rig is not None:  # the cameras are calib.json's; width / height are the default rig's
            d = {"rig": self.rig.name, "grid": d["grid"], "jpeg_quality": self.jpeg_quality}
        return d


def frame_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


_RENDERERS: dict[object, Renderer] = {}


def renderer_for(width: int, height: int, rig: Rig | None = None) -> Renderer:
    """The per-process renderer of a rig (default: the synthetic rig at this image size); its ray tables
    are cached."""
    key = (width, height) if rig is None else rig.key()
    if key not in _RENDERERS:
        _RENDERERS[key] = Renderer(make_rig(width, height) if rig is None else list(rig.cameras))
    return _RENDERERS[key]


def synthesize(world: World, renderer: Renderer, grid: BevGrid, rng: np.random.Generator) -> tuple[Frame, dict]:
    """Render a world and compute its ground truth."""
    frame = renderer.render(world, rng)
    return frame, bev_ground_truth(world, grid, frame.visibility, frame.depth)


def make_frame(seed: int, index: int, params: SynthParams = SynthParams()) -> tuple[World, Frame, dict]:
    """Frame `index` of the scene generated from `seed`: its world, rendering and ground truth."""
    rng = frame_rng(seed, index)
    renderer = renderer_for(params.width, params.height, params.rig)
    world = random_world(rng, max(len(renderer.cameras), LOOK_CAMERAS))
    frame, gt = synthesize(world, renderer, params.grid, rng)
    return world, frame, gt


def calib_for(params: SynthParams, seed: int, frames: int) -> Calib:
    meta = {"generator": "gaussianbev.synth", "version": SYNTH_VERSION, "seed": int(seed), "frames": int(frames),
            "params": params.to_dict()}
    return Calib(cameras=params.cameras(), bev_grid=params.grid, meta=meta)


def _write_one(args) -> int:
    root, seed, index, params = args
    cv2.setNumThreads(1)
    _, frame, gt = make_frame(seed, index, params)
    calib = calib_for(params, seed, 0)
    write_frame(root, calib, frame_id(index), frame.images, gt, jpeg_quality=params.jpeg_quality)
    return index


def estimate_bytes(params: SynthParams, frames: int) -> int:
    """A generous bound of what `frames` frames take on disk, for the preflight: per camera the JPEG (~7 % of
    the raw BGR bytes at quality 92 on the synthetic world; 15 % counted) and its float16 depth in the gt npz
    (10 % counted), per BeV cell the ground-truth arrays (21 bytes raw, a quarter counted); 3x the measured."""
    pixels = sum(c.width * c.height for c in params.cameras())
    cells = params.grid.height * params.grid.width
    return int(frames * (pixels * (3 * 0.15 + 2 * 0.10) + cells * 21 * 0.25 + 4096)) + (64 << 10)


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise ParameterError("overwrite", f"{out}: directory exists and is not empty (pass {{name}} to replace it)",
                                 python="overwrite=True")
        if not (out / "calib.json").is_file():
            raise UserError(f"{out}: not a scene dir (no calib.json); refusing to overwrite it")


def generate_scene_dir(
    out: str | os.PathLike,
    frames: int,
    seed: int = 0,
    params: SynthParams = SynthParams(),
    workers: int = 1,
    overwrite: bool = False,
    on_frame: Callable[[int], None] | None = None,
) -> dict:
    """Write a scene dir of `frames` synthetic frames; returns {frames, seconds, fps, out}."""
    out = Path(out)
    if frames < 1:
        raise ParameterError("frames", f"{{name}} must be at least 1, got {frames}")
    if workers < 1:
        raise ParameterError("workers", f"{{name}} must be at least 1, got {workers}")
    if params.rig is not None:
        params.rig.check(params.grid)  # a camera that sees none of the grid, before anything is written
    _prepare_out(out, overwrite)
    # a read-only filesystem, a file in the way or too little room, before any frame
    preflight(out, estimate_bytes(params, frames), "the scene dir")
    t0 = time.perf_counter()
    with staging_dir(out) as tmp:  # umask modes; removed on error or SIGTERM / SIGINT, renamed onto `out` at the end
        write_calib(tmp / "calib.json", calib_for(params, seed, frames))
        jobs = [(str(tmp), seed, i, params) for i in range(frames)]
        if workers == 1 or frames == 1:
            for job in jobs:
                _write_one(job)
                if on_frame:
                    on_frame(job[2])
        else:
            ctx = mp.get_context("spawn")  # no fork: the caller may hold torch / OpenMP threads
            with ProcessPoolExecutor(max_workers=min(workers, frames), mp_context=ctx) as pool:
                for i in pool.map(_write_one, jobs, chunksize=1):
                    if on_frame:
                        on_frame(i)
    seconds = time.perf_counter() - t0
    return {"frames": frames, "seconds": seconds, "fps": frames / seconds, "out": str(out)}
