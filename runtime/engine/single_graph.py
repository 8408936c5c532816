"""`model.onnx`: a model dir's generator, the standard-op splat graph and its head, merged into one graph.

Why: that one file runs wherever ONNX Runtime runs (C++, Node.js, any execution provider) with no
Python splat between two graphs. It is composed from the dir's own graphs (`onnx.compose`, no torch),
so every model dir has one, INT8 twins included: their QDQ convolutions stay INT8, the splat float.

Interface: inputs `images` (N, 3, H, W) float32 normalised as the manifest's `input` says, `K`
(N, 3, 3) and `cam2ego` (N, 4, 4) float32; outputs the head's `seg`, `center`, `offset` logits, plus
`splat_stats` (5,) int64 (`splat.onnx_graph.STAT_FIELDS`). Its metadata names the sha256s of the
graphs it was composed from, so a model.onnx from another dir is refused by name, not by its masks.

Where it lives: a dir whose manifest lists `model.onnx` (`gbev export` writes one; `gbev export
--model DIR --single-graph` adds one) holds it, sha256-checked like its other graphs. For a dir that
does not (the shipped default models: the 20 MB budget has no room for their weights twice), it is
composed once into the user cache (`$XDG_CACHE_HOME/gaussianbev/single-graph/<key>/`), keyed by the
source graphs' sha256s and the splat graph's version, and checked against its own recorded sha256
on every load. Composing needs the `onnx` package (`gaussianbev[graph]`); running it does not.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..fileio import atomic_write_bytes
from ..splat import onnx_graph
from ..user_cache import user_cache_dir
from .manifest import (
    GENERATOR_FILE,
    GENERATOR_INPUTS,
    GENERATOR_OUTPUTS,
    HEAD_FILE,
    HEAD_INPUTS,
    HEAD_OUTPUTS,
    MANIFEST_NAME,
    MODEL_FILE,
    MODEL_OUTPUTS,
    Manifest,
    ModelDirError,
    read_manifest,
    sha256_file,
    write_manifest,
)

log = logging.getLogger(__name__)

FORMAT = "gaussianbev-single-graph/1"
META_FORMAT = "gaussianbev.format"
META_SOURCES = {GENERATOR_FILE: "gaussianbev.generator_sha256", HEAD_FILE: "gaussianbev.head_sha256"}
META_SPLAT = "gaussianbev.splat_graph"
META_INPUT = "gaussianbev.input"  # the manifest's preprocessing rule, for users who take model.onnx alone
META_GRID = "gaussianbev.bev_grid"  # the grid the splat inside renders (JSON), checked against the manifest's
CACHE_RECORD = "model.json"


def _load(onnx, path: Path, what: str):
    try:
        return onnx.load(str(path))
    except Exception as e:  # noqa: BLE001 - protobuf raises its own DecodeError for a damaged file
        raise ModelDirError(f"{path}: cannot be read as ONNX to compose {what} ({type(e).__name__})") from None


def _check_interface(path: Path, graph, inputs, outputs) -> None:
    ins = [i.name for i in graph.input if i.name not in {t.name for t in graph.initializer}]
    outs = [o.name for o in graph.output]
    if sorted(ins) != sorted(inputs) or any(o not in outs for o in outputs):
        raise ModelDirError(f"{path}: takes {ins} and outputs {outs}, not {list(inputs)} -> {list(outputs)}; "
                            f"it cannot be composed into {MODEL_FILE}")


def compose(model_dir: str | os.PathLike, manifest: Manifest | None = None) -> bytes:
    """The serialized model.onnx of a verified model dir (generator -> splat -> head), fully checked."""
    onnx = onnx_graph.require_onnx()
    from onnx import compose as oc

    model_dir = Path(model_dir)
    manifest = manifest or read_manifest(model_dir)
    gen = _load(onnx, model_dir / GENERATOR_FILE, MODEL_FILE)
    head = _load(onnx, model_dir / HEAD_FILE, MODEL_FILE)
    _check_interface(model_dir / GENERATOR_FILE, gen.graph, GENERATOR_INPUTS, GENERATOR_OUTPUTS)
    _check_interface(model_dir / HEAD_FILE, head.graph, HEAD_INPUTS, HEAD_OUTPUTS)
    opsets = {m.opset_import[i].domain or "ai.onnx": m.opset_import[i].version
              for m in (gen, head) for i in range(len(m.opset_import))}
    opset = opsets.get("ai.onnx", onnx_graph.OPSET)
    if opset < onnx_graph.OPSET:
        raise ModelDirError(f"{model_dir / MANIFEST_NAME}: graphs of opset {opset}; {MODEL_FILE} needs "
                            f">= {onnx_graph.OPSET} (re-export with `gbev export`)")
    splat = onnx_graph.build_splat_model(manifest.bev_grid, manifest.embed_dim, opset=opset,
                                         ir_version=max(gen.ir_version, head.ir_version))
    # the torch exporter reuses names (`relu_3`, `val_12`) in both graphs: prefix everything inside,
    # keep the interfaces
    gen = oc.add_prefix(gen, "generator/", rename_inputs=False, rename_outputs=False)
    head = oc.add_prefix(head, "head/", rename_inputs=False, rename_outputs=False)
    for m in (gen, head, splat):
        m.ir_version = max(gen.ir_version, head.ir_version, splat.ir_version)
        del m.opset_import[:]
        m.opset_import.extend(onnx.helper.make_opsetid("" if d == "ai.onnx" else d, v)
                              for d, v in sorted(opsets.items()))
    try:
        merged = oc.merge_models(gen, splat, io_map=[(n, n) for n in GENERATOR_OUTPUTS])
        merged = oc.merge_models(merged, head, io_map=[("bev", "bev")], outputs=list(MODEL_OUTPUTS))
    except ValueError as e:
        raise ModelDirError(f"{model_dir}: its graphs cannot be composed into {MODEL_FILE} "
                            f"({str(e).splitlines()[0]})") from None
    by_name = {o.name: o for o in merged.graph.output}
    outputs = [by_name[n] for n in MODEL_OUTPUTS]  # the head's logits first, as the manifest lists them
    del merged.graph.output[:]
    merged.graph.output.extend(outputs)
    merged.graph.name = "gaussianbev"
    merged.producer_name = "gaussianbev"
    props = {META_FORMAT: FORMAT, META_SPLAT: onnx_graph.GRAPH_VERSION,
             META_INPUT: json.dumps(manifest.input.to_dict(), sort_keys=True),
             META_GRID: json.dumps(manifest.bev_grid.to_dict(), sort_keys=True),
             "gaussianbev.classes": ",".join(manifest.classes),
             **{key: manifest.files[f] for f, key in META_SOURCES.items()}}
    del merged.metadata_props[:]
    onnx.helper.set_model_props(merged, props)
    data = merged.SerializeToString()
    try:
        onnx.checker.check_model(data, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as e:
        raise ModelDirError(f"{model_dir}: the composed {MODEL_FILE} fails onnx.checker "
                            f"({str(e).strip().splitlines()[0][:200]})") from None
    return data


def sample_rig(manifest: Manifest, cameras: int = 6, seed: int = 0):
    """A fixed input for parity checks: seeded noise images, cameras every 360/N degrees at 1.5 m looking
    outwards with a 70-degree field of view (plausible enough that the gaussians land on the grid)."""
    h, w = manifest.input.height, manifest.input.width
    images = np.random.default_rng(seed).standard_normal((cameras, 3, h, w)).astype(np.float32)
    f = (w / 2) / np.tan(np.radians(35.0))
    k = np.tile(np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], np.float32), (cameras, 1, 1))
    cam2ego = np.zeros((cameras, 4, 4), np.float32)
    for i in range(cameras):
        yaw = 2 * np.pi * i / cameras
        fwd, left = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        cam2ego[i, :3, :3] = np.stack([-left, [0.0, 0.0, -1.0], fwd], axis=1)  # camera x right, y down, z forward
        cam2ego[i, :3, 3] = [0.0, 0.0, 1.5]
        cam2ego[i, 3, 3] = 1.0
    return images, k, cam2ego


def parity(model_dir: str | os.PathLike, manifest: Manifest, data: bytes) -> dict:
    """Max abs difference (and the output's scale) of model.onnx against generator.onnx -> NumPy splat ->
    head.onnx on `sample_rig`: the record a manifest keeps of its single graph."""
    import onnxruntime as ort

    from ..splat.numpy_backend import splat_bev

    model_dir = Path(model_dir)
    so = ort.SessionOptions()
    so.log_severity_level = 3
    cpu = ["CPUExecutionProvider"]
    gen = ort.InferenceSession(str(model_dir / GENERATOR_FILE), so, providers=cpu)
    head = ort.InferenceSession(str(model_dir / HEAD_FILE), so, providers=cpu)
    single = ort.InferenceSession(data, so, providers=cpu)
    images, k, cam2ego = sample_rig(manifest)
    feeds = {"images": images, "K": k, "cam2ego": cam2ego}
    g = gen.run(list(GENERATOR_OUTPUTS), feeds)
    bev, _ = splat_bev(*g, manifest.bev_grid)
    ref = dict(zip(HEAD_OUTPUTS, head.run(list(HEAD_OUTPUTS), {"bev": bev[None]})))
    ours = dict(zip(MODEL_OUTPUTS, single.run(list(MODEL_OUTPUTS), feeds)))
    out = {"reference": "generator.onnx -> NumPy splat -> head.onnx", "provider": cpu[0],
           "input": f"{images.shape[0]} cameras of seeded noise (single_graph.sample_rig)"}
    for name in HEAD_OUTPUTS:
        out[name] = {"max_abs_diff": float(np.abs(ours[name] - ref[name]).max()),
                     "scale": float(np.abs(ref[name]).max())}
    return out


PARITY_RTOL = 1e-4  # model.onnx against the three pieces, relative to the output's scale


def add_to_dir(model_dir: str | os.PathLike) -> Path:
    """Compose model.onnx into a model dir, check it against the dir's three pieces and list it (sha256,
    interface, parity) in its manifest; ModelDirError when the two disagree."""
    model_dir = Path(model_dir)
    manifest = read_manifest(model_dir)
    data = compose(model_dir, manifest)
    diffs = parity(model_dir, manifest, data)
    for name in HEAD_OUTPUTS:
        d = diffs[name]
        if not d["max_abs_diff"] <= PARITY_RTOL * max(d["scale"], 1.0):
            raise ModelDirError(f"{model_dir}: the composed {MODEL_FILE} differs from the three-piece pipeline on "
                                f"{name} by {d['max_abs_diff']:.3g} (scale {d['scale']:.3g}); not written")
    atomic_write_bytes(model_dir / MODEL_FILE, data)
    manifest.files[MODEL_FILE] = ""
    manifest.graphs["model"] = {"file": MODEL_FILE, "inputs": list(GENERATOR_INPUTS), "outputs": list(MODEL_OUTPUTS),
                                "splat_graph": onnx_graph.GRAPH_VERSION}
    manifest.parity = {**manifest.parity, "single_graph": diffs}
    write_manifest(model_dir, manifest)
    return model_dir / MODEL_FILE


def cache_key(manifest: Manifest) -> str:
    """What a composed model.onnx depends on: the source graphs, the grid and width, the splat graph."""
    text = json.dumps({"sources": {f: manifest.files[f] for f in META_SOURCES}, "grid": manifest.bev_grid.to_dict(),
                       "embed_dim": manifest.embed_dim, "splat_graph": onnx_graph.GRAPH_VERSION,
                       "input": manifest.input.to_dict()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def cache_dir(manifest: Manifest) -> Path:
    return user_cache_dir("single-graph", cache_key(manifest)[:24])


def _cached(path: Path, key: str) -> str | None:
    """The sha256 of a cached model.onnx whose record says it is this key's and whose bytes match, else None."""
    try:
        rec = json.loads((path.parent / CACHE_RECORD).read_text())
        if rec.get("key") != key or rec.get("format") != FORMAT:
            return None
        digest = sha256_file(path)
    except (OSError, ValueError, AttributeError):
        return None
    if digest != rec.get("sha256"):
        log.warning("%s: cached %s does not match the sha256 in its record (modified or corrupt); composing it again",
                    path, MODEL_FILE)
        return None
    return digest


def locate(model_dir: str | os.PathLike, manifest: Manifest, log_=lambda msg: None) -> tuple[Path, str]:
    """(path, sha256) of the model.onnx to run for a verified dir: its own (listed in the manifest, so
    `read_manifest` checked it) or the one composed once into the user cache."""
    model_dir = Path(model_dir)
    if MODEL_FILE in manifest.files:
        return model_dir / MODEL_FILE, manifest.files[MODEL_FILE]
    if (model_dir / MODEL_FILE).exists():
        raise ModelDirError(f"{model_dir / MODEL_FILE}: not listed in {MANIFEST_NAME}, so nothing vouches for it "
                            f"(remove it, or rewrite it with `gbev export --model {model_dir} --single-graph`)")
    key = cache_key(manifest)
    path = cache_dir(manifest) / MODEL_FILE
    digest = _cached(path, key)
    if digest is not None:
        return path, digest
    log_(f"composing {MODEL_FILE} for {model_dir} into {path.parent}")
    data = compose(model_dir, manifest)
    digest = hashlib.sha256(data).hexdigest()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        (path.parent / CACHE_RECORD).unlink(missing_ok=True)  # a reader in between sees no entry, not a bad one
        atomic_write_bytes(path, data)
        atomic_write_bytes(path.parent / CACHE_RECORD, (json.dumps(
            {"format": FORMAT, "key": key, "sha256": digest, "model_dir": str(model_dir.resolve())}) + "\n").encode())
    except OSError as e:
        raise UserError(f"{path.parent}: cannot write the composed {MODEL_FILE} ({e.strerror or e}); "
                        f"add one to the model dir instead: gbev export --model {model_dir} --single-graph") from None
    return path, digest


def check_session(path: Path, manifest: Manifest, session) -> None:
    """Refuse a model.onnx composed from other graphs than this dir's, or with another interface."""
    meta = session.get_modelmeta().custom_metadata_map
    if meta.get(META_FORMAT) != FORMAT:
        raise ModelDirError(f"{path}: not a gaussianbev single-graph model (metadata {META_FORMAT} is "
                            f"{meta.get(META_FORMAT)!r}, expected {FORMAT!r})")
    for file, key in META_SOURCES.items():
        if meta.get(key) != manifest.files[file]:
            raise ModelDirError(f"{path}: composed from another {file} (sha256 {str(meta.get(key))[:12]}..., this "
                                f"dir's is {manifest.files[file][:12]}...): a {MODEL_FILE} from another model dir")
    if meta.get(META_SPLAT) != onnx_graph.GRAPH_VERSION:
        raise ModelDirError(f"{path}: its splat graph is version {meta.get(META_SPLAT)!r}, this runtime's is "
                            f"{onnx_graph.GRAPH_VERSION!r}; rewrite it with `gbev export --model DIR --single-graph`")
    try:
        grid = json.loads(meta.get(META_GRID, "null"))
    except ValueError:
        grid = None
    if grid != manifest.bev_grid.to_dict():
        raise ModelDirError(f"{path}: renders the BeV grid {grid}, but {MANIFEST_NAME} says "
                            f"{manifest.bev_grid.to_dict()}")
    images = next((a for a in session.get_inputs() if a.name == "images"), None)
    hw = [d for d in (images.shape[2:] if images is not None and images.shape else []) if isinstance(d, int)]
    if hw and hw != [manifest.input.height, manifest.input.width]:
        raise ModelDirError(f"{path}: takes {hw[0]}x{hw[1]} images, but {MANIFEST_NAME}'s input is "
                            f"{manifest.input.height}x{manifest.input.width}")
    ins = sorted(a.name for a in session.get_inputs())
    outs = [a.name for a in session.get_outputs()]
    if ins != sorted(GENERATOR_INPUTS) or any(o not in outs for o in HEAD_OUTPUTS):
        raise ModelDirError(f"{path}: takes {ins} and outputs {outs}, not {list(GENERATOR_INPUTS)} -> "
                            f"{list(MODEL_OUTPUTS)}")
