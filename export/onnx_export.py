"""Checkpoint -> runtime model directory (generator.onnx, head.onnx, manifest.json), verified.

Exporter: `torch.onnx.export(dynamo=True)` (torch.export based, the default since torch 2.9), traced
with 2 cameras so the camera axis stays dynamic (torch.export specialises size-1 dims); calibration
(K, cam2ego) is a graph input, so one export serves any rig. The gaussian count M = N * H_F * W_F is
fixed by the input size (no data-dependent shapes). The rasterizer is not in a graph: the runtime
splats in NumPy / numba (ONNX ScatterND-add loses updates on multi-threaded ORT CPU, see
docs/deployment.md).

The export checks itself: onnx.checker (full_check) on both files, then ONNX Runtime against torch on a
sample frame of the synthetic rig, at the traced camera count and at 6 cameras. Tolerance per output:
max |ort - torch| <= RTOL * max |torch| + ATOL. float32 has a 6e-8 unit roundoff; a ~50-layer CNN
whose convolutions ORT (MLAS, fused conv+BN, different summation order and FMA) and torch (oneDNN)
accumulate differently lands around 1e-6 of the output scale in practice; RTOL = 1e-4 leaves ~100x
headroom for other CPUs while any wrong op semantics (a swapped axis, a missed BN, wrong padding)
shows up as O(1) of the scale. ATOL covers outputs whose scale is ~0.
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from gaussianbev import __version__
from gaussianbev.config import ModelConfig
from gaussianbev.nn.generator import GeneratorExport
from gaussianbev.runtime.engine.manifest import (
    GENERATOR_FILE,
    GENERATOR_INPUTS,
    GENERATOR_OUTPUTS,
    HEAD_FILE,
    HEAD_INPUTS,
    HEAD_OUTPUTS,
    MANIFEST_NAME,
    InputSpec,
    Manifest,
    rasterizer_constants,
    read_manifest,
    sha256_file,
    write_manifest,
)
from gaussianbev.runtime.engine.single_graph import add_to_dir as add_single_graph
from gaussianbev.runtime.errors import ParameterError, UserError
from gaussianbev.runtime.staging import preflight, staging_dir
from gaussianbev.training.checkpoint import load_model

from .training_rig import training_rig

DEFAULT_OPSET = 18
MIN_OPSET = 18  # the torch.export-based exporter emits opset >= 18 only
MAX_OPSET = 23
RTOL = 1e-4
ATOL = 1e-5
TRACE_CAMERAS = 2  # >= 2 so torch.export keeps the camera axis dynamic
CHECK_CAMERAS = (TRACE_CAMERAS, 6)
MAX_CAMERAS = 64


class ExportError(UserError):
    """An export that cannot be written or fails its own checks."""


class OutputExistsError(ExportError, ParameterError):
    """The model dir to write exists and `force` was not given (the CLI names its flag, `--overwrite`)."""


@dataclass
class ExportReport:
    out_dir: Path
    parity: dict  # {"generator": {n_cameras: {output: max_abs_diff}}, "head": {output: max_abs_diff}, ...}
    seconds: float
    manifest: Manifest
    sizes: dict[str, int] = field(default_factory=dict)


def default_out_dir(ckpt: Path) -> Path:
    return ckpt.with_name(f"{ckpt.stem}_onnx")


def sample_inputs(cfg: ModelConfig, n_cameras: int, seed: int = 0):
    """A deterministic sample frame: smooth random images on the synthetic nuScenes-like rig at input size."""
    from gaussianbev.data.synth.rig import RIG, make_rig

    specs = [RIG[i % len(RIG)] for i in range(n_cameras)]
    cams = make_rig(cfg.input_w, cfg.input_h, specs)
    g = torch.Generator().manual_seed(seed)
    # Low-frequency content (upsampled noise) looks more like images to a CNN than white noise.
    coarse = torch.randn(n_cameras, 3, max(1, cfg.input_h // 8), max(1, cfg.input_w // 8), generator=g)
    images = torch.nn.functional.interpolate(coarse, size=(cfg.input_h, cfg.input_w), mode="bilinear",
                                             align_corners=False)
    images = images + 0.1 * torch.randn(images.shape, generator=g)
    k = torch.tensor(np.stack([c.K for c in cams]), dtype=torch.float32)
    cam2ego = torch.tensor(np.stack([c.cam2ego for c in cams]), dtype=torch.float32)
    return images, k, cam2ego


def _quiet_export(*args, **kwargs):
    """torch.onnx.export without its chatter (torchvision op-registration warnings, deprecations)."""
    loggers = [logging.getLogger(n)
               for n in ("torch.onnx", "torch.onnx._internal.exporter._registration", "torch.export")]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.onnx.export(*args, **kwargs)
    finally:
        for lg, lv in zip(loggers, levels):
            lg.setLevel(lv)


class HeadExport(nn.Module):
    """Export face of the BeV head: bev (1, C, H_B, W_B) -> (seg, center, offset) logits."""

    def __init__(self, head: nn.Module) -> None:
        super().__init__()
        self.head = head

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        seg, center, offset = self.head(bev)
        return seg, center, offset


def _max_diffs(ours: dict[str, np.ndarray], ref: dict[str, torch.Tensor], names) -> dict[str, dict[str, float]]:
    """Differences output by output, matched by name: a reordered tuple cannot pass as a match."""
    missing = [n for n in names if n not in ours or n not in ref]
    if missing:
        side = "ONNX Runtime" if missing[0] not in ours else "torch"
        raise ExportError(f"output '{missing[0]}' is missing from the {side} outputs")
    out = {}
    for name in names:
        a, r = ours[name], ref[name].detach().cpu().numpy()
        if a.shape != r.shape:
            raise ExportError(f"ONNX output '{name}' has shape {a.shape}, torch {r.shape}")
        out[name] = {"max_abs_diff": float(np.max(np.abs(a - r))) if a.size else 0.0,
                     "scale": float(np.max(np.abs(r))) if r.size else 0.0}
    return out


def _check_graph_names(file: str, sess: ort.InferenceSession, inputs, outputs) -> None:
    """The runtime feeds and fetches by these names, so the graph must carry exactly them, in order."""
    for kind, want, got in (("inputs", inputs, [i.name for i in sess.get_inputs()]),
                            ("outputs", outputs, [o.name for o in sess.get_outputs()])):
        if list(got) != list(want):
            raise ExportError(f"{file}: the exported graph's {kind} are {list(got)}, the runtime expects {list(want)}")


def _run_named(sess: ort.InferenceSession, names, feeds: dict) -> dict[str, np.ndarray]:
    return dict(zip(names, sess.run(list(names), feeds)))


def _check_tolerance(graph: str, diffs: dict[str, dict[str, float]]) -> None:
    for name, d in diffs.items():
        tol = RTOL * d["scale"] + ATOL
        if not np.isfinite(d["max_abs_diff"]) or d["max_abs_diff"] > tol:
            raise ExportError(
                f"{graph}: ONNX Runtime output '{name}' differs from torch by {d['max_abs_diff']:.3g} "
                f"(tolerance {tol:.3g} = {RTOL:g} x scale {d['scale']:.3g} + {ATOL:g}); the export is wrong"
            )


def _versions() -> dict:
    v = {"gaussianbev": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
         "onnxruntime": ort.__version__}
    try:
        import onnxscript

        v["onnxscript"] = onnxscript.__version__
    except ImportError:
        pass
    return v


def export_model(model, cfg: ModelConfig, out_dir: str | os.PathLike, opset: int = DEFAULT_OPSET,
                 force: bool = False, source: dict | None = None, log=lambda msg: None,
                 single_graph: bool = True, training_rig: dict | None = None) -> ExportReport:
    """Export a GaussianBeV module into `out_dir` (written in a staging dir, renamed into place when verified)."""
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    if not MIN_OPSET <= opset <= MAX_OPSET:
        raise ExportError(f"--opset {opset} is not supported (choose {MIN_OPSET}..{MAX_OPSET})")
    if out_dir.exists() and not force:
        raise OutputExistsError("force", f"{out_dir}: already exists (pass {{name}} to replace it)",
                                python="force=True")
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"{out_dir}: exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / MANIFEST_NAME).is_file():
        # --force replaces model directories only, never an arbitrary folder given by mistake
        raise ExportError(f"{out_dir}: not a model directory (no {MANIFEST_NAME}); refusing to replace it")
    preflight(out_dir, _export_bytes(model), "the model dir")  # a read-only or full disk before the export
    # umask modes (a deployable model others can read); removed on error or SIGTERM / SIGINT; an old
    # model dir (--force) is moved aside only when the new one is verified and renamed in
    with staging_dir(out_dir) as tmp:
        model = model.eval()
        gen = GeneratorExport(model.generator).eval()
        head = HeadExport(model.bev_head).eval()
        images, k, cam2ego = sample_inputs(cfg, TRACE_CAMERAS)
        n = torch.export.Dim("num_cameras", min=1, max=MAX_CAMERAS)

        log("exporting generator.onnx")
        with torch.no_grad():
            _quiet_export(
                gen, (images, k, cam2ego), str(tmp / GENERATOR_FILE), dynamo=True, opset_version=opset,
                input_names=list(GENERATOR_INPUTS), output_names=list(GENERATOR_OUTPUTS),
                dynamic_shapes={"images": {0: n}, "k": {0: n}, "cam2ego": {0: n}}, external_data=False,
                optimize=True, verbose=False,
            )
            ref_out = model(images[None], k[None], cam2ego[None])  # seg, center, offset by name, and the bev
            bev = ref_out["bev"]  # the torch rasterizer's map of the sample
            log("exporting head.onnx")
            _quiet_export(
                head, (bev,), str(tmp / HEAD_FILE), dynamo=True, opset_version=opset,
                input_names=list(HEAD_INPUTS), output_names=list(HEAD_OUTPUTS), external_data=False,
                optimize=True, verbose=False,
            )
        for f in (GENERATOR_FILE, HEAD_FILE):
            try:
                onnx.checker.check_model(str(tmp / f), full_check=True)
            except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as e:
                raise ExportError(f"{f}: onnx.checker rejects the exported graph ({str(e).splitlines()[0]})") from None

        log("checking ONNX Runtime against torch")
        so = ort.SessionOptions()
        so.log_severity_level = 3
        gen_sess = ort.InferenceSession(str(tmp / GENERATOR_FILE), so, providers=["CPUExecutionProvider"])
        head_sess = ort.InferenceSession(str(tmp / HEAD_FILE), so, providers=["CPUExecutionProvider"])
        _check_graph_names(GENERATOR_FILE, gen_sess, GENERATOR_INPUTS, GENERATOR_OUTPUTS)
        _check_graph_names(HEAD_FILE, head_sess, HEAD_INPUTS, HEAD_OUTPUTS)
        parity: dict = {"rtol": RTOL, "atol": ATOL, "provider": "CPUExecutionProvider", "generator": {}}
        with torch.no_grad():
            for n_cam in CHECK_CAMERAS:
                x, kk, tt = (images, k, cam2ego) if n_cam == TRACE_CAMERAS else sample_inputs(cfg, n_cam, seed=n_cam)
                ours = _run_named(gen_sess, GENERATOR_OUTPUTS,
                                  {"images": x.numpy(), "K": kk.numpy(), "cam2ego": tt.numpy()})
                ref = model.generator(x, kk, tt)[0]._asdict()  # the torch names, not the export tuple's order
                diffs = _max_diffs(ours, ref, GENERATOR_OUTPUTS)
                _check_tolerance(f"{GENERATOR_FILE} ({n_cam} cameras)", diffs)
                parity["generator"][f"{n_cam}_cameras"] = diffs
            ours = _run_named(head_sess, HEAD_OUTPUTS, {"bev": bev.numpy()})
            diffs = _max_diffs(ours, ref_out, HEAD_OUTPUTS)
            _check_tolerance(HEAD_FILE, diffs)
            parity["head"] = diffs
        del gen_sess, head_sess

        manifest = Manifest(
            # the training rig's principal row: the runtime keeps other sensor shapes' horizon there
            input=InputSpec(height=cfg.input_h, width=cfg.input_w,
                            principal_row=(training_rig or {}).get("principal_row_px")),
            bev_grid=cfg.bev,
            embed_dim=cfg.embed_dim,
            feature_hw=tuple(cfg.feature_hw),
            gaussians_per_pixel=cfg.gaussians_per_pixel,
            rasterizer=rasterizer_constants(),
            opset=opset,
            versions=_versions(),
            files={GENERATOR_FILE: "", HEAD_FILE: ""},
            config=cfg.to_dict(),
            classes=tuple(cfg.classes),
            parity=parity,
        )
        if source:
            manifest.versions["source"] = source
        if training_rig:  # the rigs training saw: the runtime warns beyond them (runtime/engine/rig_envelope.py)
            manifest.model_card = {**manifest.model_card, "training_rig": training_rig}
        write_manifest(tmp, manifest)
        if single_graph:
            log("composing model.onnx")
            add_single_graph(tmp)  # checked against the three pieces, listed in the manifest
            manifest = read_manifest(tmp)
            parity = manifest.parity
        read_manifest(tmp)  # what the runtime will do: parse and verify every sha256
    sizes = {f: (out_dir / f).stat().st_size for f in manifest.files}
    return ExportReport(out_dir, parity, time.perf_counter() - t_start, manifest, sizes)


def _export_bytes(model) -> int:
    """A generous bound of what the model dir takes: the graphs (and model.onnx again) hold every weight as float32."""
    return 4 * sum(p.numel() for p in model.state_dict().values()) * 4 + (8 << 20)


def export_checkpoint(ckpt: str | os.PathLike, out_dir: str | os.PathLike | None = None, opset: int = DEFAULT_OPSET,
                      force: bool = False, log=lambda msg: None, single_graph: bool = True) -> ExportReport:
    """Load a checkpoint (CheckpointError for unusable files or weights that do not fit) and export it."""
    ckpt = Path(ckpt)
    model, cfg, rest = load_model(ckpt)
    if cfg.lift != "gaussian":  # ProjectionBeV has no generator: nothing the runtime could run
        raise ExportError(f"{ckpt}: {cfg.lift}-lift models are for training and torch evaluation; "
                          "gbev export needs a gaussian-lift model")
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(ckpt)
    if out_dir.exists() and not force:  # refuse before spending time on the export
        raise OutputExistsError("force", f"{out_dir}: already exists (pass {{name}} to replace it)",
                                python="force=True")
    preflight(out_dir, 0, "the model dir")  # the room is checked once the model's size is known
    source = {"checkpoint": ckpt.name, "sha256": sha256_file(ckpt)}  # `gbev bench --compare-torch` loads only it
    if "step" in rest and isinstance(rest["step"], int):
        source["step"] = rest["step"]
    rig = training_rig(rest.get("train_options"), (cfg.input_h, cfg.input_w), log, grid=cfg.bev)
    return export_model(model, cfg, out_dir, opset=opset, force=force, source=source, log=log,
                        single_graph=single_graph, training_rig=rig)
