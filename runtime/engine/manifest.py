"""The model directory's `manifest.json`: what the runtime needs to run an export, and nothing torch-specific.

A model directory holds `generator.onnx`, `head.onnx` and this manifest. The manifest pins the input
rule (size, resize/crop, normalisation), the BeV grid, the classes, the rasterizer constants, the ONNX
graphs' input/output names and a sha256 of every file, so a runtime can refuse a directory that was
edited, truncated or written by another version instead of producing silently wrong masks.
Pure Python (json + hashlib): `gbev export` writes it, `Pipeline` reads it.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import UserError
from ..fileio import atomic_write_bytes, read_json
from ..geometry.bev_grid import CLASSES, BevGrid
from ..geometry.preprocess import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, plan_resize_crop
from ..splat import contract

MANIFEST_FORMAT = "gaussianbev-model/1"
MANIFEST_NAME = "manifest.json"
GENERATOR_FILE = "generator.onnx"
HEAD_FILE = "head.onnx"
MODEL_FILE = "model.onnx"  # generator + splat + head in one graph (`single_graph`), optional

# Numerics of a graph (`Manifest.precision`): float32 as exported, or INT8 QDQ (`gbev quantize`).
PRECISION_FLOAT = "float32"
PRECISION_INT8 = "int8"
PRECISIONS = (PRECISION_FLOAT, PRECISION_INT8)

# Graph interfaces (names are part of the format: the runtime feeds and reads them by name).
GENERATOR_INPUTS = ("images", "K", "cam2ego")
GENERATOR_OUTPUTS = ("positions", "scales", "rotations", "opacities", "features")
HEAD_INPUTS = ("bev",)
HEAD_OUTPUTS = ("seg", "center", "offset")
MODEL_OUTPUTS = HEAD_OUTPUTS + ("splat_stats",)  # model.onnx: the head's logits and the splat's counts

# The one resize/crop rule the runtime implements (`preprocess.prepare_frame`): scale so the output
# is covered, centre horizontally, keep the bottom rows. Read from plan_resize_crop's defaults so the
# manifest cannot drift from the code that applies it.
RESIZE_RULE = "cover"
_PLAN_DEFAULTS = inspect.signature(plan_resize_crop).parameters
CROP_X = float(_PLAN_DEFAULTS["crop_x"].default)
CROP_Y = float(_PLAN_DEFAULTS["crop_y"].default)

_REQUIRED = (
    "format", "input", "bev_grid", "classes", "embed_dim", "feature_hw", "num_gaussians_per_camera",
    "rasterizer", "opset", "versions", "files", "config", "graphs",
)


CONTRACT_CONSTANTS = ("ALPHA_MAX", "ALPHA_MIN", "EIG_FLOOR", "LOWPASS", "RADIUS_SIGMAS", "T_MIN")


def rasterizer_constants() -> dict[str, float]:
    """The splatting contract's constants (`splat.contract`) that define the function a model was trained
    with, as the manifest records them (implementation details such as record columns are not among them)."""
    return {k: float(getattr(contract, k)) for k in sorted(CONTRACT_CONSTANTS)}


class ModelDirError(UserError):
    """A model directory that is missing, incomplete, corrupt or of an unknown format."""


@dataclass(frozen=True)
class InputSpec:
    """How camera images become network input: the training-time validation rule."""

    height: int
    width: int
    resize: str = RESIZE_RULE
    crop_x: float = CROP_X
    crop_y: float = CROP_Y
    mean: tuple[float, float, float] = IMAGENET_MEAN_RGB
    std: tuple[float, float, float] = IMAGENET_STD_RGB
    channel_order: str = "RGB"
    layout: str = "NCHW"
    dtype: str = "float32"
    # the network-input row the vertical crop puts each camera's principal point on, instead of crop_y
    # (`preprocess.plan_camera`): the training rig's own row, so other sensor shapes see the horizon where
    # training did. None (manifests before it, or no training rig known at export): crop_y alone
    principal_row: float | None = None

    def to_dict(self) -> dict:
        d = {
            "height": self.height, "width": self.width, "resize": self.resize, "crop_x": self.crop_x,
            "crop_y": self.crop_y, "mean": list(self.mean), "std": list(self.std),
            "channel_order": self.channel_order, "layout": self.layout, "dtype": self.dtype,
        }
        if self.principal_row is not None:
            d["principal_row"] = self.principal_row
        return d

    @classmethod
    def from_dict(cls, d: dict) -> InputSpec:
        row = d.get("principal_row")
        return cls(
            height=int(d["height"]), width=int(d["width"]), resize=str(d["resize"]),
            crop_x=float(d["crop_x"]), crop_y=float(d["crop_y"]),
            mean=tuple(float(v) for v in d["mean"]), std=tuple(float(v) for v in d["std"]),
            channel_order=str(d["channel_order"]), layout=str(d["layout"]), dtype=str(d["dtype"]),
            principal_row=None if row is None else float(row),
        )

    def runtime_mismatch(self) -> str | None:
        """Why `prepare_frame` cannot reproduce this rule, or None when it does exactly."""
        ours = InputSpec(self.height, self.width)
        for key in ("resize", "crop_x", "crop_y", "channel_order", "layout", "dtype"):
            if getattr(self, key) != getattr(ours, key):
                return f"input {key} {getattr(self, key)!r} (this runtime implements {getattr(ours, key)!r})"
        for key in ("mean", "std"):
            if any(abs(a - b) > 1e-9 for a, b in zip(getattr(self, key), getattr(ours, key))):
                return f"input {key} {list(getattr(self, key))} (this runtime implements {list(getattr(ours, key))})"
        return None


@dataclass
class Manifest:
    input: InputSpec
    bev_grid: BevGrid
    embed_dim: int
    feature_hw: tuple[int, int]
    rasterizer: dict
    opset: int
    versions: dict
    files: dict[str, str]
    config: dict
    classes: tuple[str, ...] = CLASSES
    graphs: dict = field(
        default_factory=lambda: {
            "generator": {"file": GENERATOR_FILE, "inputs": list(GENERATOR_INPUTS), "outputs": list(GENERATOR_OUTPUTS)},
            "head": {"file": HEAD_FILE, "inputs": list(HEAD_INPUTS), "outputs": list(HEAD_OUTPUTS)},
        }
    )
    parity: dict = field(default_factory=dict)
    model_card: dict = field(default_factory=dict)  # training data, steps, IoU (docs/model-card.md)
    # {graph: "float32" | "int8"}; empty = every graph float32 (manifests written before `gbev quantize`)
    precision: dict = field(default_factory=dict)
    quantization: dict = field(default_factory=dict)  # method, calibration set, validation IoU (gbev quantize)
    format: str = MANIFEST_FORMAT
    gaussians_per_pixel: int = 1  # K gaussians per feature pixel (ModelConfig.gaussians_per_pixel)

    def unusable(self) -> str | None:
        """Why parsed values cannot describe a model (NaN, non-positive sizes, wrong lengths), or None."""
        inp = self.input
        if len(inp.mean) != 3 or len(inp.std) != 3:
            return f"input mean and std must have 3 values each, got {len(inp.mean)} and {len(inp.std)}"
        values = [*inp.mean, *inp.std, inp.crop_x, inp.crop_y, *self.rasterizer.values()]
        if not all(math.isfinite(v) for v in values):
            return "input mean/std/crop and rasterizer constants must be finite numbers"
        sizes = {"input.height": inp.height, "input.width": inp.width, "embed_dim": self.embed_dim,
                 "feature_hw[0]": self.feature_hw[0], "feature_hw[1]": self.feature_hw[1],
                 "gaussians_per_pixel": self.gaussians_per_pixel}
        for name, v in sizes.items():
            if v < 1:
                return f"{name} must be a positive integer, got {v}"
        row = inp.principal_row
        if row is not None and not (math.isfinite(row) and 0 <= row <= inp.height):
            return f"input.principal_row must be a row of the {inp.height}-row network input, got {row}"
        return None

    def graph_precision(self, graph: str) -> str:
        """The numerics of one graph: "float32" unless the manifest records otherwise."""
        return str(self.precision.get(graph, PRECISION_FLOAT))

    @property
    def precisions(self) -> dict[str, str]:
        """{graph: precision} of both graphs, float32 where the manifest records nothing."""
        return {g: self.graph_precision(g) for g in ("generator", "head")}

    @property
    def num_gaussians_per_camera(self) -> int:
        return self.feature_hw[0] * self.feature_hw[1] * self.gaussians_per_pixel

    def to_dict(self) -> dict:
        return {
            "format": self.format,
            "input": self.input.to_dict(),
            "bev_grid": self.bev_grid.to_dict(),
            "classes": list(self.classes),
            "embed_dim": self.embed_dim,
            "feature_hw": list(self.feature_hw),
            "num_gaussians_per_camera": self.num_gaussians_per_camera,
            **({"gaussians_per_pixel": self.gaussians_per_pixel} if self.gaussians_per_pixel != 1 else {}),
            "rasterizer": self.rasterizer,
            "opset": self.opset,
            "graphs": self.graphs,
            "versions": self.versions,
            "files": dict(sorted(self.files.items())),
            "config": self.config,
            "parity": self.parity,
            **({"model_card": self.model_card} if self.model_card else {}),
            **({"precision": dict(self.precision)} if self.precision else {}),
            **({"quantization": self.quantization} if self.quantization else {}),
        }

    @classmethod
    def from_dict(cls, d: dict, path: Path) -> Manifest:
        """Parse a manifest's JSON and check it field by field; a one-line ModelDirError names the first
        field that is missing, malformed or not what this runtime runs."""
        _check_layout(d, path)
        m = _parse(cls, d, path)
        _check_values(m, d, path)
        _check_trained_grid(m, path)
        why = m.input.runtime_mismatch()
        if why:
            raise ModelDirError(f"{path}: unsupported {why}")
        _check_file_names(m, path)
        _check_graph_entries(m, path)
        return m


# ---- Manifest.from_dict's checks, in the order it runs them ----

def _check_layout(d, path: Path) -> None:
    """The JSON's shape: an object of this format, every required key, objects where objects belong."""
    if not isinstance(d, dict):
        raise ModelDirError(f"{path}: top level must be a JSON object")
    if d.get("format") != MANIFEST_FORMAT:
        raise ModelDirError(
            f"{path}: unknown model format {d.get('format')!r} (this runtime reads {MANIFEST_FORMAT!r}; "
            "re-export the checkpoint with this version's `gbev export`)"
        )
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        raise ModelDirError(f"{path}: manifest lacks key '{missing[0]}'")
    for key in ("input", "bev_grid", "rasterizer", "versions", "files", "config", "graphs"):
        if not isinstance(d[key], dict):
            raise ModelDirError(f"{path}: {key} must be an object, got {type(d[key]).__name__}")
    for key in ("parity", "model_card", "precision", "quantization"):
        if not isinstance(d.get(key, {}), dict):
            raise ModelDirError(f"{path}: {key} must be an object, got {type(d[key]).__name__}")


def _parse(cls, d: dict, path: Path) -> Manifest:
    """The fields as their types; a value of the wrong type or shape is one 'malformed manifest' line."""
    try:
        return cls(
            input=InputSpec.from_dict(d["input"]),
            bev_grid=BevGrid.from_dict(d["bev_grid"]),
            embed_dim=int(d["embed_dim"]),
            feature_hw=(int(d["feature_hw"][0]), int(d["feature_hw"][1])),
            rasterizer={str(k): float(v) for k, v in d["rasterizer"].items()},
            opset=int(d["opset"]),
            versions=dict(d["versions"]),
            files={str(k): str(v) for k, v in d["files"].items()},
            config=dict(d["config"]),
            classes=tuple(str(c) for c in d["classes"]),
            graphs=dict(d["graphs"]),
            parity=dict(d.get("parity", {})),
            model_card=dict(d.get("model_card", {})),
            precision={str(k): str(v) for k, v in dict(d.get("precision", {})).items()},
            quantization=dict(d.get("quantization", {})),
            gaussians_per_pixel=int(d.get("gaussians_per_pixel", 1)),
        )
    except (KeyError, TypeError, ValueError, IndexError, OverflowError, AttributeError) as e:
        text = (str(e).splitlines() or [""])[0][:200]
        raise ModelDirError(f"{path}: malformed manifest ({type(e).__name__}: {text})") from None


def _check_values(m: Manifest, d: dict, path: Path) -> None:
    """Values this runtime can run: usable sizes, the gaussian count, its classes, its splatting
    contract and known precision labels."""
    bad = m.unusable()
    if bad:
        raise ModelDirError(f"{path}: {bad}")
    if m.num_gaussians_per_camera != d["num_gaussians_per_camera"]:
        per_pixel = f" x gaussians_per_pixel {m.gaussians_per_pixel}" if m.gaussians_per_pixel != 1 else ""
        raise ModelDirError(f"{path}: num_gaussians_per_camera does not match feature_hw {list(m.feature_hw)}"
                            + per_pixel)
    if m.classes != CLASSES:
        raise ModelDirError(f"{path}: classes {list(m.classes)} differ from this runtime's {list(CLASSES)}")
    ours = rasterizer_constants()
    if set(m.rasterizer) != set(ours) or any(abs(m.rasterizer[k] - ours[k]) > 1e-12 for k in ours):
        raise ModelDirError(
            f"{path}: rasterizer constants {m.rasterizer} differ from this runtime's splatter {ours}; "
            "the model was trained for another splatting contract"
        )
    for graph, prec in m.precision.items():
        if graph not in ("generator", "head") or prec not in PRECISIONS:
            raise ModelDirError(f"{path}: precision {graph!r}: {prec!r} is not one of {list(PRECISIONS)} "
                                "for graph generator or head")


def _check_trained_grid(m: Manifest, path: Path) -> None:
    """config.bev, the grid the model was trained on, where recorded, is bev_grid, the one the runtime
    splats into."""
    if "bev" not in m.config:
        return
    try:
        trained = BevGrid.from_dict(m.config["bev"])
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as e:
        raise ModelDirError(f"{path}: config.bev is not a BeV grid ({type(e).__name__}: {e})") from None
    if trained.as_array().tolist() != m.bev_grid.as_array().tolist():
        raise ModelDirError(f"{path}: bev_grid {m.bev_grid.to_dict()} disagrees with config.bev "
                            f"{trained.to_dict()}, the grid the model was trained on (restore it, or "
                            "re-export the checkpoint)")


def _check_file_names(m: Manifest, path: Path) -> None:
    """Every 'files' entry names a file inside the model directory (no path, no manifest, printable)."""
    for name in m.files:
        if Path(name).name != name or name in (".", "..", MANIFEST_NAME) or not name.isprintable():
            raise ModelDirError(f"{path}: 'files' entry {name!r} is not a plain file name of the model "
                                "directory")


def _check_graph_entries(m: Manifest, path: Path) -> None:
    """'graphs' lists the generator and head with the format's interfaces and their sha256s, and the
    optional single-graph model.onnx, where either side names it, completely."""
    expected = {
        "generator": (GENERATOR_FILE, GENERATOR_INPUTS, GENERATOR_OUTPUTS),
        "head": (HEAD_FILE, HEAD_INPUTS, HEAD_OUTPUTS),
    }
    for name, (file, inputs, outputs) in expected.items():
        g = m.graphs.get(name)
        if not isinstance(g, dict) or g.get("file") != file or not isinstance(g.get("inputs"), list) \
                or not isinstance(g.get("outputs"), list) or tuple(g["inputs"]) != inputs \
                or tuple(g["outputs"]) != outputs:
            raise ModelDirError(f"{path}: graph '{name}' interface differs from {file} {list(inputs)} -> "
                                f"{list(outputs)}")
        if file not in m.files:
            raise ModelDirError(f"{path}: 'files' has no sha256 for {file}")
    single = m.graphs.get("model")
    if single is not None or MODEL_FILE in m.files:
        if not isinstance(single, dict) or single.get("file") != MODEL_FILE or MODEL_FILE not in m.files \
                or tuple(single.get("inputs") or ()) != GENERATOR_INPUTS \
                or tuple(single.get("outputs") or ()) != MODEL_OUTPUTS:
            raise ModelDirError(f"{path}: graph 'model' must list {MODEL_FILE} {list(GENERATOR_INPUTS)} -> "
                                f"{list(MODEL_OUTPUTS)} in 'graphs' and its sha256 in 'files'")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    return scan_file(path, chunk)[0]


# An ONNX NodeProto's op_type is field 4 (tag 0x22), length-prefixed: these bytes are a QDQ node's op type
_QDQ_OPS = (b"\x22\x0eQuantizeLinear", b"\x22\x10DequantizeLinear")


def scan_file(path: str | os.PathLike, chunk: int = 1 << 20) -> tuple[str, bool]:
    """(sha256, whether the bytes hold a QuantizeLinear / DequantizeLinear node) in one read of the file."""
    h = hashlib.sha256()
    qdq, tail = False, b""
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            if not qdq:
                window = tail + block
                qdq = any(op in window for op in _QDQ_OPS)
                tail = window[-32:]
    return h.hexdigest(), qdq


def write_manifest(model_dir: str | os.PathLike, manifest: Manifest) -> Path:
    """Hash every listed file as it is now on disk, then write manifest.json atomically."""
    model_dir = Path(model_dir)
    manifest.files = {name: sha256_file(model_dir / name) for name in sorted(manifest.files)}
    path = model_dir / MANIFEST_NAME
    atomic_write_bytes(path, (json.dumps(manifest.to_dict(), indent=2) + "\n").encode())
    return path


def read_manifest(model_dir: str | os.PathLike, verify: bool = True) -> Manifest:
    """Parse and check a model directory; with `verify`, every file must exist with its recorded sha256."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ModelDirError(f"{model_dir}: model directory not found")
    path = model_dir / MANIFEST_NAME
    if not path.is_file():
        raise ModelDirError(f"{path}: not found (is {model_dir} a directory written by `gbev export`?)")
    d = read_json(path, ModelDirError)
    m = Manifest.from_dict(d, path)
    if verify:
        quantized = {}
        for name, digest in sorted(m.files.items()):
            f = model_dir / name
            if not f.is_file():
                raise ModelDirError(f"{f}: listed in {MANIFEST_NAME} but missing")
            sha, quantized[name] = scan_file(f)
            if sha != digest:
                hint = (f"; rewrite it with `gbev export --model {model_dir} --single-graph`"
                        if name == MODEL_FILE else "")
                raise ModelDirError(f"{f}: sha256 does not match {MANIFEST_NAME} (file modified, corrupt or from "
                                    f"another model dir{hint})" if name == MODEL_FILE else
                                    f"{f}: sha256 does not match {MANIFEST_NAME} (file modified or corrupt)")
        for graph, prec in m.precisions.items():  # the label every output records must be the graphs' own
            file = m.graphs[graph]["file"]
            if quantized.get(file) != (prec == PRECISION_INT8):
                has = "has QuantizeLinear / DequantizeLinear nodes" if quantized.get(file) else "has no QDQ nodes"
                raise ModelDirError(f"{path}: precision of {graph} says {prec} but {file} {has} (the label must "
                                    "describe the graph: float32 as exported, int8 as `gbev quantize` writes it)")
    return m


# The runtime feeds and reads every tensor as float32, in these layouts; None marks a dim the manifest
# sets (checked below), "N" / "M" the camera / gaussian axes.
_GRAPH_SHAPES = {
    "generator": {"images": ("N", 3, None, None), "K": ("N", 3, 3), "cam2ego": ("N", 4, 4),
                  "positions": ("M", 3), "scales": ("M", 3), "rotations": ("M", 4), "opacities": ("M", 1),
                  "features": ("M", None)},
    "head": {"bev": (1, None, None, None), "seg": (1, None, None, None), "center": (1, 1, None, None),
             "offset": (1, 2, None, None)},
}


def _static(dim) -> int | None:
    """A graph dim ORT declares as a fixed size, or None for a symbolic / unknown one."""
    return dim if isinstance(dim, int) and not isinstance(dim, bool) and dim > 0 else None


def _per_camera(dim, camera_dim) -> int | None:
    """The k of an M axis declared as `k*<camera axis>` (or the static M over a static N), else None."""
    if _static(dim) is not None and _static(camera_dim):
        return dim // camera_dim if dim % camera_dim == 0 else -1
    if isinstance(dim, str) and isinstance(camera_dim, str):
        for a, b in (r"(\d+)", re.escape(camera_dim)), (re.escape(camera_dim), r"(\d+)"):
            hit = re.fullmatch(rf"\s*{a}\s*\*\s*{b}\s*", dim)
            if hit:
                return int(hit.group(1))
    return None


def check_graphs(model_dir: str | os.PathLike, m: Manifest, generator, head) -> None:
    """Refuse a manifest whose sizes disagree with the graphs' own declared shapes, naming the field.

    The files' sha256s cover the ONNX graphs only, so an edited `bev_grid`, `embed_dim` or `input`
    passes `read_manifest` and would otherwise fail on the first frame as an ONNX Runtime traceback
    (or, for the BeV grid, splat into a map the head does not take). Only static dims are compared;
    `generator` / `head` are sessions (anything with ORT's `get_inputs()` / `get_outputs()`).
    """
    path = Path(model_dir) / MANIFEST_NAME
    shapes = {}
    for name, session, file in (("generator", generator, GENERATOR_FILE), ("head", head, HEAD_FILE)):
        shapes.update(_declared_shapes(path, m, name, session, file))
    _check_generator_sizes(path, m, shapes)
    _check_head_sizes(path, m, shapes)


def _hw(dims) -> str:
    """Dims as `gbev` names sizes ("200x200"), "?" for a symbolic one."""
    return "x".join(str(d) if _static(d) is not None else "?" for d in dims)


def _declared_shapes(path: Path, m: Manifest, name: str, session, file: str) -> dict[str, list]:
    """{tensor: declared shape} of one graph, after checking its names against graphs.<name>, its
    dtypes (float32) and its ranks and fixed dims against the layouts the runtime uses."""
    ins, outs = list(session.get_inputs()), list(session.get_outputs())
    want_in, want_out = m.graphs[name]["inputs"], m.graphs[name]["outputs"]
    if sorted(a.name for a in ins) != sorted(want_in):
        raise ModelDirError(f"{path}: graphs.{name}.inputs are {list(want_in)} but {file} takes "
                            f"{[a.name for a in ins]}")
    missing = [o for o in want_out if o not in {a.name for a in outs}]
    if missing:
        raise ModelDirError(f"{path}: graphs.{name}.outputs lists {missing[0]!r} but {file} outputs "
                            f"{[a.name for a in outs]}")
    shapes = {}
    for kind, a in [("input", a) for a in ins] + [("output", a) for a in outs]:
        if a.name not in _GRAPH_SHAPES[name]:
            continue
        want = _GRAPH_SHAPES[name][a.name]
        if a.type != "tensor(float)":
            verb = "feeds" if kind == "input" else "reads"
            raise ModelDirError(f"{path}: {file} {kind} {a.name!r} is {a.type} but the runtime {verb} float32 "
                                f"(input.dtype {m.input.dtype})")
        if a.shape is None:
            shapes[a.name] = [None] * len(want)  # rank unknown: nothing declared to compare
            continue
        shape = list(a.shape)
        if len(shape) != len(want) or any(isinstance(w, int) and _static(d) not in (None, w)
                                          for d, w in zip(shape, want)):
            raise ModelDirError(f"{path}: {file} {kind} {a.name!r} has shape {shape}, the runtime uses "
                                f"({', '.join(str(w) if w is not None else '?' for w in want)})")
        shapes[a.name] = shape
    return shapes


def _check_generator_sizes(path: Path, m: Manifest, shapes: dict[str, list]) -> None:
    """input.height x input.width, embed_dim and feature_hw against generator.onnx's static dims."""
    images = shapes["images"]
    if any(_static(d) not in (None, want) for d, want in zip(images[2:], (m.input.height, m.input.width))):
        raise ModelDirError(f"{path}: input.height x input.width gives {m.input.height}x{m.input.width} "
                            f"images but {GENERATOR_FILE} takes {_hw(images[2:])} (input 'images')")
    c = shapes["features"][1]
    if _static(c) not in (None, m.embed_dim):
        raise ModelDirError(f"{path}: embed_dim gives {m.embed_dim} channels but {GENERATOR_FILE} outputs "
                            f"{c} (output 'features')")
    for out in GENERATOR_OUTPUTS:
        k = _per_camera(shapes[out][0], images[0])
        if k is not None and k != m.num_gaussians_per_camera:
            fh, fw = m.feature_hw
            got = k if k >= 0 else shapes[out][0]
            raise ModelDirError(f"{path}: feature_hw {fh}x{fw} gives {m.num_gaussians_per_camera} gaussians "
                                f"per camera but {GENERATOR_FILE} outputs {got} per camera (output {out!r})")


def _check_head_sizes(path: Path, m: Manifest, shapes: dict[str, list]) -> None:
    """embed_dim, bev_grid and classes against head.onnx's static dims."""
    bev = shapes["bev"]
    gh, gw = m.bev_grid.shape
    if _static(bev[1]) not in (None, m.embed_dim):
        raise ModelDirError(f"{path}: embed_dim gives {m.embed_dim} channels but {HEAD_FILE} takes {bev[1]} "
                            "(input 'bev')")
    if any(_static(d) not in (None, want) for d, want in zip(bev[2:], (gh, gw))):
        raise ModelDirError(f"{path}: bev_grid gives a {gh}x{gw} BeV but {HEAD_FILE} takes {_hw(bev[2:])} "
                            "(input 'bev')")
    if _static(shapes["seg"][1]) not in (None, len(m.classes)):
        raise ModelDirError(f"{path}: classes lists {len(m.classes)} classes but {HEAD_FILE} outputs "
                            f"{shapes['seg'][1]} (output 'seg')")
    for out in HEAD_OUTPUTS:
        if any(_static(d) not in (None, want) for d, want in zip(shapes[out][2:], (gh, gw))):
            raise ModelDirError(f"{path}: bev_grid gives a {gh}x{gw} BeV but {HEAD_FILE} outputs "
                                f"{_hw(shapes[out][2:])} (output {out!r})")
