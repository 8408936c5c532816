"""`gbev quantize`: ONNX Runtime static INT8 quantization (QDQ) of a model directory's graphs.

Torch-free: it needs the base install plus `onnx` (ONNX Runtime's quantization tooling reads and
writes ONNX protos with it), i.e. `gaussianbev[quantize]`. The calibration data are real frames of the
user's scene dirs through the runtime's own stages (`Pipeline.preprocess` for the generator's inputs;
the float generator and the splatter for the head's BeV maps), so the activation ranges are those the
deployed model sees. The result is a model directory like any other (`manifest.json` verified, every
verb takes it with `--model`); its manifest records the precision of each graph, the calibration set
(frame count, sha256 of its frame list and of the images read), the method, what stayed float, and,
with validation data, the IoU of the quantized model next to the float model's.

Which parts stay float is a measured choice (docs/performance.md, "Low precision"). Nodes are
addressed by *groups* derived from the exporter's per-node module scopes
(`pkg.torch.onnx.name_scopes`, falling back to the conv weights' names):

- `generator.backbone.features.K` (one EfficientNet stage; `generator.backbone.layerK` for ResNets),
  `generator.neck`, `generator.<name>_head` (the six gaussian heads), `head.encoder.<stem|layerK|upK>`,
  `head.heads.<segmentation|center|offset>`;
- `<graph>.out`: the last conv of each head, whose raw outputs are decoded (eqs. 1-6 in the
  generator, the logits in the BeV head); `<block>.out` for one head;
- `generator.decode`: the decoding tail (eqs. 1-6: the arithmetic on the heads' outputs that is not
  inside a module);
- `generator.silu` (SiLU activations), `generator.se` (squeeze-excitation blocks).

A selector matches a group and everything under it (`generator.backbone` = every stage).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaussianbev.runtime import cpu_features
from gaussianbev.runtime.engine.manifest import (
    GENERATOR_FILE,
    HEAD_FILE,
    MANIFEST_NAME,
    MODEL_FILE,
    PRECISION_FLOAT,
    PRECISION_INT8,
    Manifest,
    ModelDirError,
    read_manifest,
    write_manifest,
)
from gaussianbev.runtime.engine.single_graph import add_to_dir as add_single_graph
from gaussianbev.runtime.errors import ParameterError, UserError, install_hint
from gaussianbev.runtime.staging import MARKER, preflight, staging_dir

GRAPHS = {"generator": GENERATOR_FILE, "head": HEAD_FILE}
METHODS = ("minmax", "entropy", "percentile")
QUANTIZE_FORMAT = "gaussianbev-quantize/1"
INSTALL_HINT = install_hint("quantize")

# The configuration chosen by measurement on the shipped default model (docs/performance.md, "Low
# precision"): both graphs in INT8 except the generator's decoding tail (its heads' last convs and the
# eqs. 1-6 arithmetic) and the BeV head's output convs (the logits), MinMax calibration.
DEFAULT_GRAPHS = ("generator", "head")
DEFAULT_METHOD = "minmax"
DEFAULT_KEEP_FLOAT = ("generator.out", "generator.decode", "head.out")
# Op types to quantize, `<graph>.<op>` for one graph or `<op>` for both; a graph none names quantizes
# every op type ONNX Runtime can. The BeV head: Conv only (its Add / InstanceNormalization / Resize in
# QDQ cost more than they gain); the generator: all (Conv alone is slower than float: SiLU and
# squeeze-excitation between INT8 convs need their own Q/DQ pairs).
DEFAULT_OP_TYPES = ("head.Conv",)
DEFAULT_FRAMES = 16


def require_quantize_tools() -> None:
    """UserError naming the missing package when ONNX Runtime's quantization tooling cannot run."""
    for mod in ("onnx", "onnxruntime.quantization"):
        try:
            found = importlib.util.find_spec(mod) is not None
        except ImportError:
            found = False
        if not found:
            raise UserError(f"gbev quantize needs {mod.split('.')[0]}: {INSTALL_HINT}")


# -- node groups ------------------------------------------------------------------------------------
_SCOPES = "pkg.torch.onnx.name_scopes"
_CLASSES = "pkg.torch.onnx.class_hierarchy"


def _module_path(node, weights: dict[str, str]) -> str:
    """The deepest module scope of a node (`generator.backbone.features.3.1.block.0`), or the graph name."""
    meta = {p.key: p.value for p in node.metadata_props}
    if _SCOPES in meta:
        try:
            scopes = json.loads(meta[_SCOPES].replace("'", '"'))
        except ValueError:
            scopes = []
        mods = [s for s in scopes if isinstance(s, str) and s.split(".")[0] in GRAPHS]
        if mods:
            return max(mods, key=len)
    if node.op_type == "Conv" and len(node.input) > 1 and node.input[1] in weights:
        return weights[node.input[1]]
    return ""


def _block(graph: str, path: str) -> str:
    """The group a module path belongs to (one stage of the backbone, the neck, one head...)."""
    parts = path.split(".")
    if parts[0] != graph or len(parts) == 1:
        return f"{graph}.decode" if graph == "generator" else f"{graph}.other"
    rest = parts[1:]
    if rest[0] == "backbone":
        n = 3 if len(rest) > 2 and rest[1] == "features" else 2
        return ".".join([graph, *rest[:n]])
    if rest[0] == "encoder":  # the LSS BevEncode: stem (conv1, bn1, relu, ...), layer1-3, up1-2
        stage = rest[1] if len(rest) > 1 and rest[1].startswith(("layer", "up")) else "stem"
        return f"{graph}.encoder.{stage}"
    if rest[0] == "heads":
        return ".".join([graph, *rest[:2]])
    return ".".join([graph, rest[0]])


def node_groups(model, graph: str) -> dict[str, list[str]]:
    """{node name: [its groups]} of a graph exported by `gbev export` (see the module docstring)."""
    weights = {n.input[1]: n.input[1].rsplit(".", 1)[0] for n in model.graph.node
               if n.op_type == "Conv" and len(n.input) > 1}
    out: dict[str, list[str]] = {}
    last_conv: dict[str, str] = {}
    for node in model.graph.node:
        path = _module_path(node, weights)
        block = _block(graph, path)
        labels = [block]
        classes = {p.key: p.value for p in node.metadata_props}.get(_CLASSES, "")
        if "SqueezeExcitation" in classes:
            labels.append(f"{graph}.se")
        if "SiLU" in classes.rsplit("SqueezeExcitation", 1)[-1] or (node.op_type in ("Sigmoid", "Mul")
                                                                   and path.rsplit(".", 1)[-1].startswith("silu")):
            labels.append(f"{graph}.silu")
        out[node.name] = labels
        is_head = block.endswith("_head") or ".heads." in block
        if node.op_type == "Conv" and is_head:
            last_conv[block] = node.name
    for block, name in last_conv.items():
        out[name] += [f"{block}.out", f"{graph}.out"]
    return out


def all_groups(model, graph: str) -> list[str]:
    """Every group name of a graph, sorted (the selectors `--keep-float` accepts)."""
    return sorted({g for labels in node_groups(model, graph).values() for g in labels})


def _matches(label: str, selector: str) -> bool:
    return label == selector or label.startswith(selector + ".")


def select_nodes(groups: dict[str, list[str]], selectors: Iterable[str]) -> list[str]:
    """Names of the nodes any of whose groups matches a selector."""
    sel = list(selectors)
    return [name for name, labels in groups.items() if any(_matches(lab, s) for lab in labels for s in sel)]


def check_selectors(selectors: Sequence[str], known: dict[str, list[str]], param: str = "keep_float") -> None:
    """ParameterError for a selector that matches no group of any graph."""
    for s in selectors:
        graph = s.split(".")[0]
        if graph not in known or not any(_matches(g, s) for g in known[graph]):
            choices = ", ".join(g for gs in known.values() for g in gs)
            raise ParameterError(param, f"{{name}} {s!r} matches no node group (groups: {choices})")


# -- calibration data -------------------------------------------------------------------------------
@dataclass
class Calibration:
    """The calibration frames run through the runtime: generator feeds and (float) BeV maps."""

    data: str
    frame_names: list[str]
    generator_feeds: list[dict[str, np.ndarray]]
    bev: list[np.ndarray]
    images_sha256: str
    seconds: float
    scene_meta: dict = field(default_factory=dict)  # the first scene dir's calib.json `meta` (its generator, seed)

    def record(self) -> dict:
        names = "\n".join(self.frame_names) + "\n"
        return {"data": self.data, "frames": len(self.frame_names),
                "frame_list_sha256": hashlib.sha256(names.encode()).hexdigest(),
                "images_sha256": self.images_sha256, "first_frames": self.frame_names[:3],
                **({"scene_meta": self.scene_meta} if self.scene_meta else {}),
                "generator_inputs": "Pipeline.preprocess of each frame (the runtime's resize/crop/normalise)",
                "head_inputs": "the float generator's gaussians splatted by the runtime's splatter"}


def spread(n_total: int, n: int | None) -> list[int]:
    """`n` frame indices spread evenly over `n_total` frames (all of them for None or n >= n_total)."""
    if n is None or n >= n_total:
        return list(range(n_total))
    return sorted({int(round(v)) for v in np.linspace(0, n_total - 1, n)})


def calibration_source(data: str | os.PathLike):
    """The frames of `data` (a scene dir or a folder of them) as a SceneFrames; UserError when there are none."""
    from gaussianbev.runtime.scene.frames import SceneFrames

    path = Path(data)
    if not path.exists():
        raise UserError(f"{path}: calibration data not found")
    src = SceneFrames(path, strict=True, qualified=True)
    if not len(src):
        raise UserError(f"{path}: no frames to calibrate on (scene dirs with calib.json and camera images)")
    return src


def collect_calibration(pipe, data, frames: int | None, need_bev: bool = True,
                        log: Callable[[str], None] = lambda s: None) -> Calibration:
    """Calibration inputs of `frames` frames (spread over the scene dirs of `data`, a path or the
    `calibration_source` of one) through `pipe`: its preprocessing, and for the head its float
    generator and splatter."""
    if frames is not None and frames < 1:
        raise ParameterError("frames", f"{{name}} must be >= 1, got {frames}")
    src = calibration_source(data) if isinstance(data, (str, os.PathLike)) else data
    path = Path(src.root)
    t0 = time.perf_counter()
    indices = spread(len(src), frames)
    h = hashlib.sha256()
    feeds, bevs, names = [], [], []
    for j, i in enumerate(indices):
        name = src.frame_ids[i]
        try:
            calib = src.calib(i)
            if not calib.cameras:
                raise UserError(f"{src.refs[i].scene.root}: calibration lists 0 cameras")
            images = src.load_images(i)
            for img in images:
                h.update(np.ascontiguousarray(img).tobytes())
            x, k, c2e = pipe.preprocess(images, calib)
        except UserError as e:
            raise UserError(f"calibration frame {name}: {str(e).strip().splitlines()[0]}") from None
        feeds.append({"images": x, "K": k, "cam2ego": c2e})
        if need_bev:
            bev, _ = pipe.splat(pipe.gaussians(x, k, c2e))
            bevs.append(bev[None].astype(np.float32))
        names.append(name)
        log(f"calibration frame {j + 1}/{len(indices)}: {name}")
    meta = src.calib(indices[0]).meta
    scene_meta = {k: meta[k] for k in ("generator", "version", "seed") if k in meta} if isinstance(meta, dict) else {}
    return Calibration(str(path), names, feeds, bevs, h.hexdigest(), time.perf_counter() - t0, scene_meta)


def per_camera(feeds: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """Generator feeds one camera at a time: the same values reach every tensor (the generator treats the
    cameras as a batch; nothing mixes them), at 1/N of the calibrator's memory (the paper preset's
    activations are GBs per 6-camera frame)."""
    return [{k: v[i:i + 1] for k, v in f.items()} for f in feeds for i in range(f["images"].shape[0])]


class _Reader:
    """ONNX Runtime's CalibrationDataReader over a list of feeds."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]):
        self.feeds = feeds
        self.i = 0

    def get_next(self):
        if self.i >= len(self.feeds):
            return None
        self.i += 1
        return self.feeds[self.i - 1]

    def rewind(self):
        self.i = 0


# -- one graph --------------------------------------------------------------------------------------
@dataclass
class GraphQuantization:
    graph: str
    method: str
    keep_float: list[str]
    op_types: list[str] | None
    nodes_excluded: int
    nodes_total: int
    quantized_ops: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    def record(self) -> dict:
        return {"method": self.method, "keep_float": list(self.keep_float), "op_types": self.op_types,
                "nodes_kept_float": self.nodes_excluded, "nodes": self.nodes_total,
                "quantized_ops": dict(sorted(self.quantized_ops.items())), "seconds": round(self.seconds, 2)}


def graph_op_types(op_types: Sequence[str] | None, graph: str) -> list[str] | None:
    """The op types of `op_types` (`Conv` for every graph, `head.Conv` for one) that apply to `graph`,
    or None (every op type ONNX Runtime quantizes) when none does."""
    mine = []
    for t in op_types or ():
        g, _, op = t.rpartition(".")
        if not g or g == graph:
            mine.append(op)
    return mine or None


def check_op_types(op_types: Sequence[str] | None) -> None:
    for t in op_types or ():
        g, _, op = t.rpartition(".")
        if (g and g not in GRAPHS) or not re.fullmatch(r"[A-Z][A-Za-z0-9]*", op):
            raise ParameterError("op_types", f"{{name}} {t!r}: an ONNX op type (Conv), or <graph>.<op type> "
                                             f"for one graph ({', '.join(GRAPHS)})")


def check_op_types_present(op_types: Sequence[str], present: dict[str, set[str]], graphs: Sequence[str]) -> None:
    """ParameterError for an op type no quantized graph it applies to has a node of (`head.Bogus`
    would otherwise quantize nothing and report "0 ops"); `present`: {graph: its op types}."""
    for t in op_types:
        g, _, op = t.rpartition(".")
        where = [g] if g else list(graphs)
        if not any(op in present.get(w, set()) for w in where):
            files = " or ".join(GRAPHS[w] for w in where if w in GRAPHS) or "no quantized graph"
            have = sorted(set().union(*(present.get(w, set()) for w in where)))
            raise ParameterError("op_types", f"{{name}} {t!r}: {files} has no {op} node (its op types: "
                                             f"{', '.join(have) or 'none'})")


def _calib_method(method: str):
    from onnxruntime.quantization import CalibrationMethod

    return {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
            "percentile": CalibrationMethod.Percentile}[method]


# Calibrator options (ORT's `create_calibrator` names), fixed so a manifest's method name means one thing.
# Percentile: ORT's defaults. Entropy: 2048 histogram bins searched for the 128-bin quantized
# distribution closest in KL divergence (TensorRT's setting); ORT's default of 128 bins for both leaves
# one candidate threshold, the full range (measured: the same IoU to the last pixel as minmax), and
# quantize_static passes no bin counts through, so they are set on the calibrator (_CalibratorOptions).
# MinMax: not CalibMaxIntermediateOutputs (ORT 1.32 drops the collected outputs when it is reached).
CALIB_OPTIONS = {"percentile": {"num_bins": 2048, "percentile": 99.999},
                 "entropy": {"num_bins": 2048, "num_quantized_bins": 128},
                 "minmax": {}}
ACTIVATION_TYPE, WEIGHT_TYPE = "QUInt8", "QInt8"  # u8s8: MLAS's VNNI / AMX-INT8 kernels, exact there
# 7-bit weights (ONNX Runtime's reduce_range): without VNNI, MLAS's AVX2 u8s8 kernels saturate int16
# pair sums of full-range weights (runtime/cpu_features.py). Measured on the shipped model, 60 validation
# frames, on an AVX2-only CPU: largest IoU drop 1.0 point with 8-bit weights, 0.2 with 7-bit; 7-bit
# weights compute exactly on both kinds of CPU, so their drop is the same on a VNNI one (docs/performance.md).
DEFAULT_REDUCE_RANGE = True


class _NarrowRangeHistograms:
    """ONNX Runtime 1.32's percentile collector raises numpy's "Too many bins for data range" on a tensor
    whose values span fewer float32 steps than it has bins (measured: the generator's quaternion norms,
    all 1 +- 2e-7, in its decoding tail). While active, such a tensor is retried with one 0 appended:
    its histogram then spans [0, max], which leaves the symmetric percentile threshold (~max) as it was."""

    def __enter__(self):
        from onnxruntime.quantization import calibrate

        self.cls = getattr(calibrate, "HistogramCollector", None)
        self.orig = getattr(self.cls, "collect_absolute_value", None)
        if self.orig is None:
            return self
        orig = self.orig

        def collect_absolute_value(collector, name_to_arr):
            for k, v in name_to_arr.items():
                try:
                    orig(collector, {k: v})
                except ValueError:
                    arrs = v if isinstance(v, list) else [v]
                    orig(collector, {k: np.concatenate([np.asarray(a).ravel() for a in arrs]
                                                       + [np.zeros(1, np.asarray(arrs[0]).dtype)])})

        self.cls.collect_absolute_value = collect_absolute_value
        return self

    def __exit__(self, *exc):
        if self.orig is not None:
            self.cls.collect_absolute_value = self.orig
        return False


class _CalibratorOptions:
    """`quantize_static` passes no histogram bin counts to its calibrator (ORT 1.32): while active, ONNX
    Runtime's `create_calibrator` gets `options` (CALIB_OPTIONS of the method) added to its extra_options.
    (Feeding the histogram calibrators one feed at a time to bound their memory does not work: their
    histogram merging explodes when a later feed widens a range by orders of magnitude. They keep every
    tensor of every feed: fine for the tiny preset, GBs per frame for the paper preset, where MinMax, which
    reduces each tensor to its min and max inside the calibration graph, is the practical method.)"""

    def __init__(self, options: dict | None = None):
        self.options = dict(options or {})

    def __enter__(self):
        import importlib

        # the module (onnxruntime.quantization also exports a function named `quantize`)
        self.mod = importlib.import_module("onnxruntime.quantization.quantize")
        self.orig = getattr(self.mod, "create_calibrator", None)
        if self.orig is None or not self.options:
            self.orig = None
            return self
        orig, options = self.orig, self.options

        def create_calibrator(*args, **kwargs):
            kwargs["extra_options"] = {**(kwargs.get("extra_options") or {}), **options}
            return orig(*args, **kwargs)

        self.mod.create_calibrator = create_calibrator
        return self

    def __exit__(self, *exc):
        if self.orig is not None:
            self.mod.create_calibrator = self.orig
        return False


@contextlib.contextmanager
def _quiet_tooling():
    """ONNX Runtime's quantization tooling prints progress and logs advice on the root logger (e.g. to run
    its pre-processing, which would rename the nodes the groups address): kept out of the user's terminal."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        root.setLevel(level)


@contextlib.contextmanager
def _quiet_logger(name: str):
    logger = logging.getLogger(name)
    disabled = logger.disabled
    logger.disabled = True
    try:
        yield
    finally:
        logger.disabled = disabled


def quantize_graph(src: str | os.PathLike, dst: str | os.PathLike, graph: str, feeds: list[dict[str, np.ndarray]],
                   method: str = DEFAULT_METHOD, keep_float: Sequence[str] = (),
                   op_types: Sequence[str] | None = None,
                   reduce_range: bool = DEFAULT_REDUCE_RANGE) -> GraphQuantization:
    """QDQ-quantize one ONNX graph (per-channel INT8 weights, 7-bit with `reduce_range`, UINT8 activations)
    calibrated on `feeds`."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    if method not in METHODS:
        raise ParameterError("method", f"{{name}} {method!r}: choose from {', '.join(METHODS)}")
    t0 = time.perf_counter()
    model = onnx.load(str(src))
    groups = node_groups(model, graph)
    mine = [s for s in keep_float if s.split(".")[0] == graph]
    exclude = select_nodes(groups, mine)
    kwargs = {}
    op_types = graph_op_types(op_types, graph)
    if op_types:
        kwargs["op_types_to_quantize"] = list(op_types)
    with _NarrowRangeHistograms(), _CalibratorOptions(CALIB_OPTIONS[method]), _quiet_tooling():
        quantize_static(
            str(src), str(dst), _Reader(feeds), quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, calibrate_method=_calib_method(method),
            nodes_to_exclude=exclude, reduce_range=reduce_range, **kwargs,
        )
    q = onnx.load(str(dst), load_external_data=False)
    consumers: dict[str, list[str]] = {}
    for n in q.graph.node:
        for name in n.input:
            consumers.setdefault(name, []).append(n.op_type)
    dq_out = {n.output[0] for n in q.graph.node if n.op_type == "DequantizeLinear"}
    ops: dict[str, int] = {}
    for n in q.graph.node:
        if n.op_type not in ("QuantizeLinear", "DequantizeLinear") and n.input and n.input[0] in dq_out:
            ops[n.op_type] = ops.get(n.op_type, 0) + 1
    return GraphQuantization(graph, method, mine, op_types, len(exclude),
                             len(model.graph.node), ops, time.perf_counter() - t0)


def compact_graph(path: str | os.PathLike) -> tuple[int, int]:
    """Rewrite an ONNX file without the exporter's per-node debug metadata (stack traces, module scopes),
    without value_info, and with short names for every tensor and node but the graph's inputs and
    outputs (the interface the runtime feeds by name): the same computation in a smaller file (the
    shipped INT8 default model must fit the package's size budget). Returns (bytes before, after)."""
    import onnx

    path = Path(path)
    before = path.stat().st_size
    m = onnx.load(str(path))
    g = m.graph
    interface = {v.name for v in g.input} | {v.name for v in g.output}
    names: dict[str, str] = {}

    def short(x: str) -> str:
        if not x or x in interface:
            return x
        return names.setdefault(x, f"t{len(names):x}")

    for j, n in enumerate(g.node):
        del n.metadata_props[:]
        n.doc_string = ""
        n.name = f"n{j:x}"
        n.input[:] = [short(x) for x in n.input]
        n.output[:] = [short(x) for x in n.output]
    for t in g.initializer:
        t.name = short(t.name)
    del g.value_info[:]
    onnx.save(m, str(path))
    return before, path.stat().st_size


# -- the model directory ----------------------------------------------------------------------------
@dataclass
class QuantizeReport:
    out_dir: Path
    precision: dict[str, str]
    quantization: dict
    seconds: float


def parse_graphs(text: str | Sequence[str]) -> tuple[str, ...]:
    names = [s.strip() for s in (text.split(",") if isinstance(text, str) else text) if s.strip()]
    bad = [n for n in names if n not in GRAPHS]
    if bad or not names:
        raise ParameterError("graphs", f"{{name}} {','.join(names) if names else text!r}: "
                                       f"a comma-separated subset of {', '.join(GRAPHS)}")
    return tuple(dict.fromkeys(names))


def parse_list(text: str | Sequence[str] | None) -> tuple[str, ...]:
    if text is None:
        return ()
    return tuple(s.strip() for s in (text.split(",") if isinstance(text, str) else text) if s.strip())


def _relative_checkpoint(m: Manifest, src: Path, out: Path) -> None:
    """Point `versions.source.checkpoint` at the float model's checkpoint from the new dir's parent
    (how `gbev bench --compare-torch` finds it), when that checkpoint exists."""
    source = dict(m.versions.get("source") or {})
    name = source.get("checkpoint")
    if not name:
        return
    ckpt = (src.parent / name).resolve()
    if not ckpt.is_file():
        ckpt = (src / name).resolve()  # a checkpoint kept inside the float dir (the shipped default model)
    if ckpt.is_file():
        source["checkpoint"] = os.path.relpath(ckpt, out.resolve().parent)
        m.versions = {**m.versions, "source": source}


def check_method_and_splat(method: str, splat: str) -> None:
    if method not in METHODS:
        raise ParameterError("method", f"{{name}} {method!r}: choose from {', '.join(METHODS)}")
    if splat == "graph":  # calibration feeds each graph its own inputs: it needs the separate stages
        raise ParameterError("splat", "{name} graph: quantizing calibrates the generator and the head apart; "
                                      "choose numpy, numba or auto (the INT8 dir still gets its model.onnx)")


def quantize_model(model: str | os.PathLike | None, calib_data: str | os.PathLike, out: str | os.PathLike,
                   frames: int | None = DEFAULT_FRAMES, graphs: Sequence[str] = DEFAULT_GRAPHS,
                   method: str = DEFAULT_METHOD, keep_float: Sequence[str] | None = None,
                   op_types: Sequence[str] | None = None, val_data: str | os.PathLike | None = None,
                   val_frames: int | None = None, threads: int | None = None, splat: str = "auto",
                   force: bool = False, compact: bool = False, reduce_range: bool = DEFAULT_REDUCE_RANGE,
                   log: Callable[[str], None] = lambda s: None) -> QuantizeReport:
    """Quantize the float graphs of a model dir into a new model dir `out` (see the module docstring).

    keep_float: group selectors left float (None = DEFAULT_KEEP_FLOAT); op_types: the op types to
    quantize, `Conv` or `head.Conv` (None = DEFAULT_OP_TYPES; () = all ONNX Runtime quantizes). With
    `val_data` (scene dirs with ground truth) the float and the quantized model are both evaluated
    there and the IoUs go into the manifest.
    `compact` rewrites the quantized graphs with `compact_graph` (smaller files, same numbers).
    `reduce_range` quantizes weights to 7 bits (exact on CPUs without VNNI too; DEFAULT_REDUCE_RANGE).
    """
    require_quantize_tools()
    import onnx
    import onnxruntime as ort

    from gaussianbev.runtime.engine.options import resolve_model_dir
    from gaussianbev.runtime.engine.pipeline import Pipeline

    t0 = time.perf_counter()
    graphs = parse_graphs(graphs)
    check_method_and_splat(method, splat)
    keep = tuple(DEFAULT_KEEP_FLOAT if keep_float is None else keep_float)
    op_types = tuple(DEFAULT_OP_TYPES if op_types is None else op_types)
    check_op_types(op_types)
    src = resolve_model_dir(model)
    out = Path(out)
    if out.exists() and not force:
        raise ParameterError("force", f"{out}: exists (pass {{name}} to replace it)", python="force=True")
    if out.resolve() == src.resolve():
        raise UserError(f"{out}: is the source model dir; write the quantized model elsewhere")
    if out.is_dir() and any(out.iterdir()) and not (out / MANIFEST_NAME).is_file():
        # --force replaces model directories only, never an arbitrary folder given by mistake
        raise UserError(f"{out}: not a model directory (no {MANIFEST_NAME}); refusing to replace it")
    if val_data is not None and not Path(val_data).exists():
        raise UserError(f"{val_data}: validation data not found")
    manifest = read_manifest(src)  # one-line ModelDirError for a dir without its graphs, or a modified one
    for g in graphs:
        if manifest.graph_precision(g) != PRECISION_FLOAT:
            raise ModelDirError(f"{src / MANIFEST_NAME}: graph '{g}' is already {manifest.graph_precision(g)}; "
                                "quantize the float model dir")
    if frames is not None and frames < 1:
        raise ParameterError("frames", f"{{name}} must be >= 1, got {frames}")
    loaded = {g: onnx.load(str(src / GRAPHS[g]), load_external_data=False) for g in GRAPHS}
    known = {g: all_groups(loaded[g], g) for g in GRAPHS}
    check_selectors(keep, known)
    check_op_types_present(op_types, {g: {n.op_type for n in m.graph.node} for g, m in loaded.items()}, graphs)
    del loaded
    # a read-only or full disk before the calibration; the QDQ graphs are no larger than the float ones
    preflight(out, sum((src / f).stat().st_size for f in GRAPHS.values()) + (8 << 20), "the quantized model dir")
    source = calibration_source(calib_data)  # before the sessions open: a bad path fails at once
    pipe = Pipeline.open(src, threads=threads, splat=splat)
    log(f"calibrating on {calib_data}")
    calib = collect_calibration(pipe, source, frames, need_bev="head" in graphs, log=log)

    # the shared staging dir (runtime/staging.py): umask modes, removed on error or SIGTERM / SIGINT, a killed
    # run's dir removed by the next run into `out`; an existing `out` (--force) replaced only at the end
    with staging_dir(out) as tmp:
        reports = {}
        for g, file in GRAPHS.items():
            if g in graphs:
                log(f"quantizing {file} ({method}, {len(calib.frame_names)} frames)")
                feeds = per_camera(calib.generator_feeds) if g == "generator" else [{"bev": b} for b in calib.bev]
                reports[g] = quantize_graph(src / file, tmp / file, g, feeds, method, keep, op_types, reduce_range)
                if compact:
                    compact_graph(tmp / file)
            else:
                shutil.copyfile(src / file, tmp / file)
        m = read_manifest(src)
        single = MODEL_FILE in m.files  # the float model.onnx: composed again from the INT8 graphs below
        m.files.pop(MODEL_FILE, None)
        m.graphs.pop("model", None)
        m.parity.pop("single_graph", None)
        precision = {g: (PRECISION_INT8 if g in graphs else manifest.graph_precision(g)) for g in GRAPHS}
        m.precision = precision
        _relative_checkpoint(m, src, out)
        m.versions = {**m.versions, "quantization": {"onnxruntime": ort.__version__, "onnx": onnx.__version__}}
        m.quantization = {
            "format": QUANTIZE_FORMAT, "tool": "onnxruntime.quantization.quantize_static", "quant_format": "QDQ",
            "per_channel": True, "activation_type": ACTIVATION_TYPE, "weight_type": WEIGHT_TYPE,
            "reduce_range": bool(reduce_range), "method": method, "keep_float": list(keep), "op_types": list(op_types),
            "calibrator_options": CALIB_OPTIONS[method],
            "source_model": {"dir": str(src), "files": dict(manifest.files)},
            "graphs": {g: r.record() for g, r in reports.items()},
            "compact": bool(compact),
            "calibration": calib.record(),
        }
        write_manifest(tmp, m)
        # verified and shape-checked like any model dir (no optimized-graph cache saved: this machine's
        # caches must not ship in the dir); its 8-bit-weights warning would name the temporary dir, so
        # describe() says it instead, of the dir written
        with _quiet_logger("gaussianbev.runtime.engine.pipeline"):
            quant = Pipeline(tmp, threads=threads, splat=splat, save_optimized=False)
        if val_data is not None:
            log(f"validating float and quantized models on {val_data}")
            m.quantization["validation"] = validate(pipe, quant, val_data, val_frames)
            write_manifest(tmp, m)
        del quant
        if single:
            log(f"composing {MODEL_FILE} from the quantized graphs")
            add_single_graph(tmp)
            m = read_manifest(tmp)
        for extra in sorted(set(os.listdir(tmp)) - set(m.files) - {MANIFEST_NAME, MARKER}):
            p = tmp / extra  # anything else a tool left (ONNX Runtime caches, calibration scratch)
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    return QuantizeReport(out, precision, m.quantization, time.perf_counter() - t0)


def validate(float_pipe, quant_pipe, val_data: str | os.PathLike, frames: int | None = None) -> dict:
    """IoU (threshold 0.5, all objects) of the float and the quantized model on the same frames, and the drop."""
    from gaussianbev.runtime.evaluation.evaluator import Evaluator, frames_with_gt

    source = frames_with_gt(val_data)
    idx = spread(len(source), frames)
    res, ms = {}, {}
    for key, pipe in (("float", float_pipe), ("quantized", quant_pipe)):
        ev = Evaluator(source, pipe.grid, 0, pipe.threshold)
        compute = []
        for fr in pipe.stream(source, frames=idx, with_gt=True):
            ev.add(fr)
            compute.append(fr.timings.compute)
        res[key] = {k: (None if v != v else round(float(v), 3)) for k, v in ev.acc.iou().items()}
        ms[key] = round(1e3 * float(np.median(compute)), 2)
    drop = {k: (None if res["float"][k] is None or res["quantized"][k] is None
                else round(res["float"][k] - res["quantized"][k], 3)) for k in res["float"]}
    names = "\n".join(source.frame_ids[i] for i in idx) + "\n"
    meta = source.calib(idx[0]).meta if len(idx) else {}
    scene_meta = {k: meta[k] for k in ("generator", "version", "seed") if k in meta} if isinstance(meta, dict) else {}
    return {"data": str(val_data), "frames": len(idx), "frame_list_sha256": hashlib.sha256(names.encode()).hexdigest(),
            **({"scene_meta": scene_meta} if scene_meta else {}),
            "threshold": float(quant_pipe.threshold), "min_visibility": 0, "iou_float": res["float"],
            "iou_quantized": res["quantized"], "iou_drop": drop, "compute_ms_p50": ms,
            # the kernels the IoUs ran on
            "cpu": {"model": cpu_features.cpu_model(), "exact_int8_dot": cpu_features.exact_int8_dot()},
            "note": "compute = end to end minus decode, median over the frames, measured while validating"}


def describe(rep: QuantizeReport) -> list[str]:
    """Lines for people: the precision per graph, the calibration, the validation IoUs."""
    q = rep.quantization
    c = q["calibration"]
    lines = [f"wrote {rep.out_dir} in {rep.seconds:.0f} s: "
             + ", ".join(f"{g} {p}" for g, p in rep.precision.items()),
             f"calibration: {c['frames']} frames of {c['data']} (frame list sha256 {c['frame_list_sha256'][:12]}), "
             f"method {q['method']}, QDQ per-channel {q['weight_type']} weights"
             f"{' (7-bit range)' if q.get('reduce_range') else ''} / {q['activation_type']} activations"]
    for g, r in q["graphs"].items():
        kept = ", ".join(r["keep_float"]) or "nothing"
        lines.append(f"{g}: {sum(r['quantized_ops'].values())} ops on INT8 inputs "
                     f"({', '.join(f'{k} {v}' for k, v in r['quantized_ops'].items())}); kept float: {kept}")
    if cpu_features.int8_saturates(bool(q.get("reduce_range"))):
        lines.append("note: 8-bit weights on a CPU without VNNI, where ONNX Runtime's INT8 kernels saturate "
                     "(any validation below ran so); the default --reduce-range is exact here")
    v = q.get("validation")
    if v:
        def fmt(d):
            return ", ".join(f"{k} {'-' if x is None else f'{x:.1f}'}" for k, x in d.items())
        lines += [f"validation on {v['frames']} frames of {v['data']} (IoU %, threshold {v['threshold']}):",
                  f"  float     {fmt(v['iou_float'])}  ({v['compute_ms_p50']['float']:.1f} ms/frame compute)",
                  f"  quantized {fmt(v['iou_quantized'])}  ({v['compute_ms_p50']['quantized']:.1f} ms/frame compute)",
                  f"  drop      {fmt(v['iou_drop'])}"]
    return lines
