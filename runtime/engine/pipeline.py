"""The torch-free engine: camera images + calibration -> BeV class probabilities, one frame or a stream.

decode -> preprocess (`RigInput`: K adjusted exactly as in training, once per calibration) ->
generator.onnx (one gaussian per feature-map pixel) -> splat (NumPy / numba, the same function as the
torch rasterizer) -> head.onnx -> sigmoid / threshold. With `splat="graph"` the middle three are one
ONNX Runtime call of the dir's single-graph model.onnx (`single_graph`), timed as the `graph` stage.
Every stage is timed into `BevResult.timings`.

`Pipeline.open(model, settings)` is the one way in (an `InferSettings`, or its fields as keyword
arguments); `run` does one frame from memory, `stream` owns the frame loop over a scene dir or any
`FrameSource` (decode prefetch, per-frame errors as values), in the shape of ultralytics'
`BasePredictor.stream_inference`: every `gbev` verb that runs a model drains it.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np

from .. import cpu_features
from ..errors import ParameterError, UserError, warn
from ..scene.frames import FrameSource, check_input_hashes, input_of, open_source, select_frames
from ..scene.scene_format import Calib, SceneDir
from ..splat import SplatStats, select_splatter, set_splat_threads
from ..splat.onnx_graph import STAT_FIELDS
from ..user_cache import user_cache_dir
from . import rig_envelope, single_graph
from .manifest import (
    GENERATOR_FILE,
    GENERATOR_OUTPUTS,
    HEAD_FILE,
    HEAD_OUTPUTS,
    MANIFEST_NAME,
    MODEL_OUTPUTS,
    PRECISION_INT8,
    Manifest,
    check_graphs,
    read_manifest,
)
from .options import resolve_model_dir
from .ort_session import SessionConfig, create_session
from .prefetch import prefetch
from .result import STAGES, BevResult, FrameResult, Timings
from .rig import RigInput
from .settings import InferSettings, settings_from

__all__ = ["STAGES", "BevResult", "FrameResult", "Pipeline", "Timings"]

log = logging.getLogger(__name__)
_warned: set[str] = set()


def warn_int8_saturation(model_dir: Path, manifest: Manifest, providers: Sequence[str]) -> bool:
    """Once per model dir and process: an INT8 model with 8-bit weights on ONNX Runtime's CPU provider,
    on a CPU without VNNI, whose AVX2 kernels saturate (runtime/cpu_features.py). Returns whether it warned."""
    int8 = any(p == PRECISION_INT8 for p in manifest.precisions.values())
    on_cpu = bool(providers) and providers[0] == "CPUExecutionProvider"
    if not int8 or not on_cpu or not cpu_features.int8_saturates(bool(manifest.quantization.get("reduce_range"))):
        return False
    key = str(model_dir.resolve())
    if key not in _warned:
        _warned.add(key)
        log.warning("%s: INT8 graphs with 8-bit weights on a CPU without VNNI, where ONNX Runtime's INT8 kernels "
                    "saturate (measured up to 1 IoU point lower; docs/performance.md); re-quantize with "
                    "`gbev quantize` (7-bit weights, its default) for exact INT8 here", model_dir / MANIFEST_NAME)
    return True


def tensorrt_cache_dir(manifest: Manifest) -> Path:
    """Per-model TensorRT engine cache in the user's cache dir (a model dir may be read-only)."""
    return user_cache_dir("tensorrt", manifest.files[GENERATOR_FILE][:16])


def model_label(name: str, manifest: Manifest) -> str:
    """`default_model_int8 (int8)`: a model's name and precision (per graph where the two graphs differ)."""
    precisions = manifest.precisions
    kinds = sorted(set(precisions.values()))
    text = kinds[0] if len(kinds) == 1 else ", ".join(f"{g} {p}" for g, p in precisions.items())
    return f"{name} ({text})"


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # exp of the negative magnitude only: no overflow warnings for large logits
    e = np.exp(-np.abs(x))
    return np.where(x >= 0, 1.0 / (1.0 + e), e / (1.0 + e)).astype(np.float32)


def _reason(e: BaseException) -> str:
    """The one-line reason a frame failed, as a FrameResult carries it."""
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


class Pipeline:
    """A loaded model directory: two ONNX Runtime sessions and a splatter, or one session of model.onnx."""

    @classmethod
    def open(cls, model: str | os.PathLike | None = None, settings: InferSettings | None = None,
             **options) -> Pipeline:
        """Open a model dir (None = the model shipped with this install), verified against its manifest, to
        run with `settings` (`InferSettings`), or with its fields given as keyword arguments:

        provider: cpu, cuda, tensorrt or auto; threads: ONNX Runtime and numba splatter threads (set
        once per thread that runs frames), None = the physical cores; splat: numpy, numba, auto, or graph
        (the dir's single-graph model.onnx, composed into the user cache on first use where the dir has
        none: `single_graph`); threshold: probability at which a cell is the class; engine: onnxruntime,
        or openvino (bfloat16 on AMX CPUs; `ov_session`, the openvino extra); `allow_spinning` /
        `save_optimized` tune the ONNX Runtime sessions (`ort_session`); `verify_inputs`: `stream`
        records a hash of each frame's input bytes in `FrameResult.source`.
        """
        return cls(resolve_model_dir(model), settings, **options)

    def __init__(self, model_dir: str | os.PathLike, settings: InferSettings | None = None, **options):
        self.settings = s = settings_from(settings, **options)
        self.model_dir = Path(model_dir)
        self.manifest: Manifest = read_manifest(self.model_dir)
        self.grid = self.manifest.bev_grid
        self.input_hw = (self.manifest.input.height, self.manifest.input.width)
        self.threshold = s.threshold
        cfg = SessionConfig(provider=s.provider, threads=s.threads, allow_spinning=s.allow_spinning,
                            cache_dir=str(tensorrt_cache_dir(self.manifest)), save_optimized=s.save_optimized)
        self.session_config = cfg
        # the verified sha256s let the sessions reuse a saved optimized graph (ort_session)
        self.engine = engine = s.engine
        self.single = None  # model.onnx's session when splat == "graph"
        self.generator = self.head = None
        if s.splat == "graph":
            path, digest = single_graph.locate(self.model_dir, self.manifest, log.info)
            self.single = create_session(path, cfg, digest)
            single_graph.check_session(path, self.manifest, self.single)  # its sources, grid and interface
            self.model_file = path
            self.providers = self.single.get_providers()
            self.splat_backend, self.splatter = "graph", None
        else:
            if engine == "openvino":
                from .ov_session import OpenVinoSession

                self.generator = OpenVinoSession(self.model_dir / GENERATOR_FILE, cfg.intra_op_threads)
                self.head = OpenVinoSession(self.model_dir / HEAD_FILE, cfg.intra_op_threads)
            else:
                self.generator = create_session(self.model_dir / GENERATOR_FILE, cfg,
                                                self.manifest.files[GENERATOR_FILE])
                self.head = create_session(self.model_dir / HEAD_FILE, cfg, self.manifest.files[HEAD_FILE])
            check_graphs(self.model_dir, self.manifest, self.generator, self.head)  # sizes the sha256s do not cover
            self.providers = self.generator.get_providers()
            self.splat_backend, self.splatter = select_splatter(s.splat)
        if engine == "onnxruntime":
            warn_int8_saturation(self.model_dir, self.manifest, self.providers)
        self.model_label = model_label(self.model_dir.name, self.manifest)  # named in every rendered picture
        self._rig: tuple[Calib, RigInput] | None = None
        # numba's thread count is per calling thread: set once in each thread that splats (this one now)
        self._splat_threads_set: set[int] = set()
        self.splat_threads = self._apply_splat_threads()

    @property
    def threads(self) -> int:
        """ONNX Runtime intra-op threads in effect."""
        return self.session_config.intra_op_threads

    # -- stages -------------------------------------------------------------------------------------
    def rig(self, calib: Calib) -> RigInput:
        """The per-calibration input plan, built once and reused while frames keep the same `Calib`."""
        if self._rig is None or self._rig[0] is not calib:
            self._rig = (calib, RigInput.build(calib, self.input_hw, self.manifest.input.principal_row))
            self._check_rig(calib)
        return self._rig[1]

    def _check_rig(self, calib: Calib) -> None:
        """One warning line when the rig leaves the model's training rig envelope (`rig_envelope`), the
        first time this process meets that rig; nothing for a model whose manifest records no envelope."""
        env = self.manifest.model_card.get("training_rig")
        if not isinstance(env, dict) or env.get("format") != rig_envelope.FORMAT:
            return
        try:
            diffs = rig_envelope.outside(calib, self.input_hw, env, self.grid, self.manifest.input.principal_row)
        except (KeyError, TypeError, ValueError, IndexError):
            log.debug("%s: unreadable model_card.training_rig", self.model_dir / MANIFEST_NAME)
            return
        if diffs:
            warn(f"{self.model_label} was not trained for this rig: " + "; ".join(diffs)
                 + "; expect lower IoU (docs/rigs.md)")

    def preprocess(self, images: list[np.ndarray], calib: Calib) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Network input (N,3,H,W) float32, adjusted K (N,3,3) and cam2ego (N,4,4) float32 of one rig frame."""
        rig = self.rig(calib)
        return rig.prepare(images), rig.k, rig.cam2ego

    def _three_piece(self, what: str) -> None:
        if self.single is not None:
            raise UserError(f"{self.model_dir}: {what} is not a separate stage with splat 'graph' (model.onnx runs "
                            "generator, splat and head in one call); open the pipeline with splat numpy or numba")

    def gaussians(self, images: np.ndarray, k: np.ndarray, cam2ego: np.ndarray) -> dict[str, np.ndarray]:
        """generator.onnx on float32 inputs: the gaussians (positions, scales, rotations, opacities, features) by
        name."""
        self._three_piece("the generator")
        out = self.generator.run(list(GENERATOR_OUTPUTS), {"images": images, "K": k, "cam2ego": cam2ego})
        return dict(zip(GENERATOR_OUTPUTS, out))

    def _apply_splat_threads(self) -> int | None:
        """Give the compiled splatter `threads` threads in the calling thread (once per thread); its count."""
        ident = threading.get_ident()
        count = None
        if ident not in self._splat_threads_set:
            count = set_splat_threads(self.splat_backend, self.threads)
            self._splat_threads_set.add(ident)
        return count

    def splat(self, g: dict[str, np.ndarray]) -> tuple[np.ndarray, SplatStats]:
        self._three_piece("the splat")
        if self.splat_backend == "numba" and threading.get_ident() not in self._splat_threads_set:
            self._apply_splat_threads()
        return self.splatter(g["positions"], g["scales"], g["rotations"], g["opacities"], g["features"], self.grid)

    def head_logits(self, bev: np.ndarray) -> dict[str, np.ndarray]:
        """head.onnx on one float32 BeV map (C, H_B, W_B): seg (4,H,W), center (1,H,W), offset (2,H,W) logits."""
        self._three_piece("the head")
        out = self.head.run(list(HEAD_OUTPUTS), {"bev": bev[None]})
        return {name: v[0] for name, v in zip(HEAD_OUTPUTS, out)}

    # -- whole frames -------------------------------------------------------------------------------
    def run(self, images: list[np.ndarray], calib: Calib, timings: Timings | None = None) -> BevResult:
        """One rig frame: BGR uint8 images in calib camera order -> BevResult."""
        if not isinstance(calib, Calib):
            raise ParameterError("calib", f"{{name}} must be a Calib (SceneDir.calib or read_calib), got "
                                          f"{type(calib).__name__}")
        t = timings if timings is not None else Timings()
        with t.stage("preprocess"):
            rig = self.rig(calib)
            x = rig.prepare(images)
        return self._infer(x, rig.k, rig.cam2ego, t, rig.names)

    def run_arrays(self, images: np.ndarray, k: np.ndarray, cam2ego: np.ndarray,
                   timings: Timings | None = None) -> BevResult:
        """Already preprocessed input: images (N,3,H,W) normalized float32, K (N,3,3), cam2ego (N,4,4)."""
        n = images.shape[0]
        if images.shape[1:] != (3,) + self.input_hw or k.shape != (n, 3, 3) or cam2ego.shape != (n, 4, 4):
            raise ValueError(
                f"expected images (N,3,{self.input_hw[0]},{self.input_hw[1]}), K (N,3,3), cam2ego (N,4,4); "
                f"got {images.shape}, {k.shape}, {cam2ego.shape}"
            )
        f32 = [np.ascontiguousarray(a, dtype=np.float32) for a in (images, k, cam2ego)]
        return self._infer(*f32, timings if timings is not None else Timings())

    def single_graph_logits(self, images: np.ndarray, k: np.ndarray, cam2ego: np.ndarray) -> tuple[dict, SplatStats]:
        """model.onnx on float32 inputs (splat 'graph'): the head's logits by name and the splat's stats."""
        seg, center, offset, counts = self.single.run(list(MODEL_OUTPUTS),
                                                      {"images": images, "K": k, "cam2ego": cam2ego})
        stats = SplatStats(**{f: int(c) for f, c in zip(STAT_FIELDS, counts)})
        return {"seg": seg[0], "center": center[0], "offset": offset[0]}, stats

    def _infer(self, x: np.ndarray, k: np.ndarray, cam2ego: np.ndarray, t: Timings, cameras=()) -> BevResult:
        if self.single is not None:
            with t.stage("graph"):
                logits, stats = self.single_graph_logits(x, k, cam2ego)
            n_gaussians = stats.n_input
        else:
            with t.stage("generator"):
                g = self.gaussians(x, k, cam2ego)
            with t.stage("splat"):
                bev, stats = self.splat(g)
            with t.stage("head"):
                logits = self.head_logits(bev)
            n_gaussians = int(g["positions"].shape[0])
        with t.stage("postprocess"):
            probs = _sigmoid(logits["seg"])
            result = BevResult(
                probs=probs,
                masks=probs >= self.threshold,
                center=_sigmoid(logits["center"][0]),
                offset=logits["offset"].astype(np.float32),
                grid=self.grid,
                num_gaussians=n_gaussians,
                dropped=stats.n_dropped,
                splat_stats=stats.to_dict(),
                threshold=self.threshold,
                timings=t,
                cameras=tuple(cameras),
                model=self.model_label,
            )
        return result

    def stream(self, source: str | os.PathLike | SceneDir | FrameSource,
               frames: str | slice | Iterable[int] | None = None, workers: int = 2, ahead: int = 2,
               with_gt: bool = False, keep_images: bool = False) -> Iterator[FrameResult]:
        """Run frames of `source` (a scene dir path, a folder of scene dirs, a SceneDir or a FrameSource) in order.

        frames: None (all), `A:B` text or a slice over the frame order, or indices (any iterable, an
        endless one included: frames are read lazily). workers: threads decoding the next `ahead`
        frames while the current one runs (0 = decode inline, timed as the `decode` stage).
        with_gt: only frames with ground truth, and `FrameResult.gt` holds it; keep_images: keep the
        decoded images on the result (for `render`). A frame whose images, ground truth or
        calibration are bad comes back with `error` set; the stream goes on. `FrameResult.source` says
        what each frame was made from (with a hash of its bytes under the `verify_inputs` setting).
        """
        if workers < 0:
            raise ParameterError("workers", f"{{name}} must be >= 0, got {workers}")
        src = open_source(source, require_gt=with_gt)
        verify = self.settings.verify_inputs
        if verify:
            check_input_hashes(src)
        if isinstance(frames, (str, slice, Sequence)) or frames is None:
            indices: Iterable[int] = select_frames(frames, len(src))
        else:
            indices = iter(frames)

        n = len(src)

        def load(i: int):
            if not 0 <= i < n:
                return None  # reported in order below
            made_from = input_of(src, i, verify)  # before the decode: see SceneDir.input_digest
            return src.load_images(i), (src.load_gt(i) if with_gt else None), made_from

        for item in prefetch(load, indices, workers=workers, ahead=ahead):
            i = item.key
            if not isinstance(i, (int, np.integer)) or not 0 <= i < n:
                raise ParameterError("frames", f"{{name}}: frame index {i!r} is out of range for the {n} frames "
                                               f"of {getattr(src, 'root', 'the source')}")
            t = Timings(decode=item.seconds)
            fid = src.frame_ids[i]
            if item.error is not None:
                if not isinstance(item.error, (UserError, OSError)):
                    raise item.error
                yield FrameResult(i, fid, error=_reason(item.error), timings=t)
                continue
            images, gt, made_from = item.value
            try:
                result = self.run(images, src.calib(i), t)
            except UserError as e:
                yield FrameResult(i, fid, error=_reason(e), timings=t)
                continue
            yield FrameResult(i, fid, result, None, t, images if keep_images else None, gt, made_from)

