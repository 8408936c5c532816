"""The torch-free inference pipeline: camera images + calibration -> BeV class probabilities.

decode -> preprocess (`prepare_frame`, K adjusted exactly as in training) -> generator.onnx
(one gaussian per feature-map pixel) -> splat (NumPy / numba, the same function as the torch
rasterizer) -> head.onnx -> sigmoid / threshold. Every stage is timed into `BevResult.timings`
so `gbev bench` and `gbev infer` report the same numbers.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bev_grid import CLASSES, BevGrid
from .errors import UserError
from .manifest import GENERATOR_FILE, GENERATOR_OUTPUTS, HEAD_FILE, HEAD_OUTPUTS, Manifest, read_manifest
from .ort_session import SessionConfig, create_session
from .preprocess import prepare_frame
from .scene_format import Calib, SceneDir
from .splat import SplatStats, get_splatter

STAGES = ("decode", "preprocess", "generator", "splat", "head", "postprocess")


class Timings(dict):
    """Seconds per stage (STAGES order); `with t.stage(name):` adds the block's wall time."""

    def __init__(self, **seconds: float):
        super().__init__({s: 0.0 for s in STAGES})
        self.update(seconds)

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self[name] = self.get(name, 0.0) + time.perf_counter() - t0

    @property
    def total(self) -> float:
        return float(sum(self.values()))


@dataclass
class BevResult:
    probs: np.ndarray  # (4, H_B, W_B) float32, sigmoid of the segmentation logits, CLASSES order
    masks: np.ndarray  # (4, H_B, W_B) bool, probs >= threshold
    center: np.ndarray  # (H_B, W_B) float32 centerness probability
    offset: np.ndarray  # (2, H_B, W_B) float32 (row, column) offset to the instance centre, in cells
    grid: BevGrid
    num_gaussians: int
    dropped: int  # gaussians the splatter refused (non-finite parameters or degenerate covariance)
    splat_stats: dict = field(default_factory=dict)  # SplatStats.to_dict(): culled, pairs composited, ...
    threshold: float = 0.5
    timings: Timings = field(default_factory=Timings)
    classes: tuple[str, ...] = CLASSES


def tensorrt_cache_dir(manifest: Manifest) -> Path:
    """Per-model TensorRT engine cache in the user's cache dir (a model dir may be read-only)."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "gaussianbev" / "tensorrt" / manifest.files[GENERATOR_FILE][:16]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # exp of the negative magnitude only: no overflow warnings for large logits
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e)).astype(np.float32)


class Pipeline:
    """A loaded model directory: two ONNX Runtime sessions and a splatter."""

    def __init__(
        self,
        model_dir: str | os.PathLike,
        provider: str = "cpu",
        threads: int | None = None,
        splat: str = "auto",
        threshold: float = 0.5,
        allow_spinning: bool = False,
        save_optimized: bool = True,
    ):
        if not 0.0 < threshold < 1.0:
            raise UserError(f"--threshold must be in (0, 1), got {threshold}")
        self.model_dir = Path(model_dir)
        self.manifest: Manifest = read_manifest(self.model_dir)
        self.grid = self.manifest.bev_grid
        self.input_hw = (self.manifest.input.height, self.manifest.input.width)
        self.threshold = float(threshold)
        cfg = SessionConfig(provider=provider, threads=threads, allow_spinning=allow_spinning,
                            cache_dir=str(tensorrt_cache_dir(self.manifest)), save_optimized=save_optimized)
        self.session_config = cfg
        # the verified sha256s let the sessions reuse a saved optimized graph (ort_session)
        self.generator = create_session(self.model_dir / GENERATOR_FILE, cfg, self.manifest.files[GENERATOR_FILE])
        self.head = create_session(self.model_dir / HEAD_FILE, cfg, self.manifest.files[HEAD_FILE])
        self.providers = self.generator.get_providers()
        self.splatter = get_splatter(splat)

    # -- stages -------------------------------------------------------------------------------------
    def preprocess(self, images: list[np.ndarray], calib: Calib) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Network input (N,3,H,W) float32, adjusted K (N,3,3) and cam2ego (N,4,4) of one rig frame."""
        if len(images) != len(calib.cameras):
            raise UserError(f"{len(images)} images for a rig of {len(calib.cameras)} cameras ({', '.join(calib.names)})")
        for img, cam in zip(images, calib.cameras):
            if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
                raise UserError(f"camera {cam.name}: expected a BGR uint8 (H, W, 3) image, got {img.dtype} {img.shape}")
            if img.shape[:2] != (cam.height, cam.width):
                raise UserError(
                    f"camera {cam.name}: image is {img.shape[1]}x{img.shape[0]} but the calibration says {cam.width}x{cam.height}"
                )
        x, k = prepare_frame(images, calib.intrinsics(), self.input_hw)
        return x, k.astype(np.float32), calib.cam2ego().astype(np.float32)

    def gaussians(self, images: np.ndarray, k: np.ndarray, cam2ego: np.ndarray) -> dict[str, np.ndarray]:
        """generator.onnx: the gaussians (positions, scales, rotations, opacities, features) by name."""
        feeds = {"images": np.ascontiguousarray(images, dtype=np.float32), "K": np.ascontiguousarray(k, dtype=np.float32),
                 "cam2ego": np.ascontiguousarray(cam2ego, dtype=np.float32)}
        return dict(zip(GENERATOR_OUTPUTS, self.generator.run(list(GENERATOR_OUTPUTS), feeds)))

    def splat(self, g: dict[str, np.ndarray]) -> tuple[np.ndarray, SplatStats]:
        return self.splatter(g["positions"], g["scales"], g["rotations"], g["opacities"], g["features"], self.grid)

    def head_logits(self, bev: np.ndarray) -> dict[str, np.ndarray]:
        """head.onnx on one BeV map (C, H_B, W_B): seg (4,H,W), center (1,H,W), offset (2,H,W) logits."""
        out = self.head.run(list(HEAD_OUTPUTS), {"bev": np.ascontiguousarray(bev[None], dtype=np.float32)})
        return {name: v[0] for name, v in zip(HEAD_OUTPUTS, out)}

    # -- whole frames -------------------------------------------------------------------------------
    def run(self, images: list[np.ndarray], calib: Calib, timings: Timings | None = None) -> BevResult:
        """One rig frame: BGR uint8 images in calib camera order -> BevResult."""
        t = timings if timings is not None else Timings()
        with t.stage("preprocess"):
            x, k, cam2ego = self.preprocess(images, calib)
        return self.run_arrays(x, k, cam2ego, t)

    def run_arrays(self, images: np.ndarray, k: np.ndarray, cam2ego: np.ndarray, timings: Timings | None = None) -> BevResult:
        """Already preprocessed input: images (N,3,H,W) normalized float32, K (N,3,3), cam2ego (N,4,4)."""
        t = timings if timings is not None else Timings()
        n = images.shape[0]
        if images.shape[1:] != (3,) + self.input_hw or k.shape != (n, 3, 3) or cam2ego.shape != (n, 4, 4):
            raise ValueError(
                f"expected images (N,3,{self.input_hw[0]},{self.input_hw[1]}), K (N,3,3), cam2ego (N,4,4); "
                f"got {images.shape}, {k.shape}, {cam2ego.shape}"
            )
        with t.stage("generator"):
            g = self.gaussians(images, k, cam2ego)
        with t.stage("splat"):
            bev, stats = self.splat(g)
        with t.stage("head"):
            logits = self.head_logits(bev)
        with t.stage("postprocess"):
            probs = _sigmoid(logits["seg"])
            result = BevResult(
                probs=probs,
                masks=probs >= self.threshold,
                center=_sigmoid(logits["center"][0]),
                offset=logits["offset"].astype(np.float32),
                grid=self.grid,
                num_gaussians=int(g["positions"].shape[0]),
                dropped=stats.n_dropped,
                splat_stats=stats.to_dict(),
                threshold=self.threshold,
                timings=t,
            )
        return result

    def run_frame(self, scene: SceneDir, frame_id: str, timings: Timings | None = None) -> BevResult:
        """Decode one scene-dir frame and run it."""
        t = timings if timings is not None else Timings()
        with t.stage("decode"):
            images = scene.load_images(frame_id)
        return self.run(images, scene.calib, t)

