"""Every artefact the runtime loads is verified before it is trusted (no silent wrong output).

- A saved optimized graph (`*.ort-opt.onnx`, in the user cache dir: never beside the model) whose bytes no
  longer match the sha256 in its key file is regenerated (or, when it cannot be rewritten, the source
  graph is run), with one warning per file per process.
- TensorRT engine caches are keyed by model, onnxruntime / TensorRT version and provider options, and
  the engine files are checked against a sha256 record (unit-tested on fake files: no TensorRT here).
- A manifest whose BeV grid, channel count or input size disagrees with the graphs' declared shapes is
  refused when the model dir is opened, with one line naming the manifest field.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gaussianbev.runtime.engine import ort_session
from gaussianbev.runtime.engine.manifest import ModelDirError, check_graphs, read_manifest
from gaussianbev.runtime.engine.ort_session import (
    ENGINE_RECORD,
    engine_cache_key,
    record_engine_cache,
    tensorrt_options,
    verify_engine_cache,
)
from gaussianbev.runtime.engine.pipeline import Pipeline

LOGGER = "gaussianbev.runtime"


@pytest.fixture
def model(tmp_path, monkeypatch, exported) -> Path:
    """A private copy of the test model without saved graphs, and a private user cache dir."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    d = tmp_path / "model"
    shutil.copytree(exported.model_dir, d, ignore=shutil.ignore_patterns("*.ort-opt.*"))
    return d


@pytest.fixture
def arrays(rig):
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 3, 32, 64)).astype(np.float32)
    cams = rig(64, 32, n=2)
    k = np.stack([c.K for c in cams]).astype(np.float32)
    c2e = np.stack([c.cam2ego for c in cams]).astype(np.float32)
    return x, k, c2e


def flip_weights(path: Path, n_bytes: int = 40) -> None:
    """Overwrite `n_bytes` of the largest initializer's weights: same size, still a loadable graph, other numbers."""
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    init = max(m.graph.initializer, key=lambda t: len(t.raw_data))
    data = bytearray(path.read_bytes())
    at = data.find(init.raw_data)
    assert at >= 0 and len(init.raw_data) >= n_bytes
    data[at:at + n_bytes] = np.full(n_bytes // 4, 1e3, dtype=np.float32).tobytes()
    size = path.stat().st_size
    path.write_bytes(bytes(data))
    assert path.stat().st_size == size


def assert_tampering_shows(opt: Path, source: Path, arrays) -> None:
    """The damaged graph loads and computes other gaussians: trusting it would be silently wrong."""
    import onnxruntime as ort

    feeds = dict(zip(("images", "K", "cam2ego"), arrays))
    bad = ort.InferenceSession(str(opt), providers=["CPUExecutionProvider"]).run(None, feeds)
    good = ort.InferenceSession(str(source), providers=["CPUExecutionProvider"]).run(None, feeds)
    assert max(float(np.abs(a - b).max()) for a, b in zip(bad, good)) > 1e-2


def trust_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name.startswith(LOGGER)]


def saved_graph(tmp_path, name: str = "generator") -> Path:
    (opt,) = (tmp_path / "cache" / "gaussianbev" / "ort-optimized").glob(f"*/{name}.ort-opt.onnx")
    return opt


def test_flipped_optimized_graph_in_the_user_cache_is_regenerated(model, arrays, tmp_path, caplog):
    ref = Pipeline(model, save_optimized=False, splat="numpy").run_arrays(*arrays)
    Pipeline(model, splat="numpy")  # writes generator/head.ort-opt.onnx to the user cache dir
    assert not list(model.glob("*.ort-opt.*"))
    cached = saved_graph(tmp_path)
    meta = json.loads(cached.with_suffix(".json").read_text())
    assert meta["sha256"] == hashlib.sha256(cached.read_bytes()).hexdigest()
    flip_weights(cached)
    assert_tampering_shows(cached, model / "generator.onnx", arrays)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        got = Pipeline(model, splat="numpy").run_arrays(*arrays)
        np.testing.assert_array_equal(got.probs, ref.probs)
        np.testing.assert_array_equal(got.masks, ref.masks)
        np.testing.assert_array_equal(Pipeline(model, splat="numpy").run_arrays(*arrays).probs, ref.probs)
    msgs = trust_warnings(caplog)
    assert len(msgs) == 1 and msgs[0].startswith(f"{cached}: ") and "rewriting it" in msgs[0], msgs
    assert "\n" not in msgs[0]
    assert (json.loads(cached.with_suffix(".json").read_text())["sha256"]
            == hashlib.sha256(cached.read_bytes()).hexdigest())


def test_flipped_optimized_graph_that_cannot_be_rewritten_runs_the_source_graph_and_warns_once(
        model, arrays, tmp_path, monkeypatch, caplog):
    ref = Pipeline(model, save_optimized=False, splat="numpy").run_arrays(*arrays)
    Pipeline(model, splat="numpy")
    gen = saved_graph(tmp_path)
    flip_weights(gen)
    tampered = gen.read_bytes()
    monkeypatch.setattr(ort_session.os, "access", lambda *a, **k: False)  # nowhere writable (root ignores chmod)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        for _ in range(2):
            np.testing.assert_array_equal(Pipeline(model, splat="numpy").run_arrays(*arrays).probs, ref.probs)
    msgs = trust_warnings(caplog)
    assert len(msgs) == 1 and msgs[0].startswith(f"{gen}: ") and "running generator.onnx" in msgs[0], msgs
    assert gen.read_bytes() == tampered


def test_engine_cache_record_is_verified(tmp_path, caplog):
    d = tmp_path / "engines"
    d.mkdir()
    eng, prof = d / "TRTKernel_graph_1_sm80.engine", d / "TRTKernel_graph_1_sm80.profile"
    eng.write_bytes(bytes(range(256)) * 8)
    prof.write_bytes(b"profile")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert verify_engine_cache(d)  # nothing recorded yet: unrecorded files are not trusted
        assert not eng.exists() and not prof.exists()
        assert len(trust_warnings(caplog)) == 2
        caplog.clear()
        eng.write_bytes(bytes(range(256)) * 8)
        prof.write_bytes(b"profile")
        record_engine_cache(d)
        assert set(json.loads((d / ENGINE_RECORD).read_text())["files"]) == {eng.name, prof.name}
        assert verify_engine_cache(d) and eng.exists() and prof.exists()
        assert trust_warnings(caplog) == []
        blob = bytearray(eng.read_bytes())
        blob[1000:1040] = bytes(40)  # same size, other bytes
        eng.write_bytes(bytes(blob))
        assert verify_engine_cache(d)
        assert not eng.exists() and prof.exists()  # the bad engine is dropped: ORT rebuilds it
        (msg,) = trust_warnings(caplog)
        assert msg.startswith(f"{eng}: ") and "\n" not in msg
        caplog.clear()
        (d / "stray.engine").write_bytes(b"x")  # written by no session of ours
        assert verify_engine_cache(d) and not (d / "stray.engine").exists()
        record_engine_cache(d)
        prof.write_bytes(b"profile, rewritten")  # another size
        assert verify_engine_cache(d) and not prof.exists()


def test_engine_cache_that_cannot_be_cleaned_is_not_used(tmp_path, monkeypatch, caplog):
    d = tmp_path / "engines"
    d.mkdir()
    (d / "a.engine").write_bytes(b"engine")
    record_engine_cache(d)
    (d / "a.engine").write_bytes(b"ENGINE")

    def refuse(self, missing_ok=False):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "unlink", refuse)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert not verify_engine_cache(d)
    monkeypatch.undo()
    opts = tensorrt_options(str(tmp_path / "trt"), "a" * 64, ["TensorrtExecutionProvider", "CPUExecutionProvider"])
    path = Path(opts["trt_engine_cache_path"])
    (path / "a.engine").write_bytes(b"engine")
    record_engine_cache(path)
    (path / "a.engine").write_bytes(b"ENGINE")
    monkeypatch.setattr(Path, "unlink", refuse)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        opts = tensorrt_options(str(tmp_path / "trt"), "a" * 64, ["TensorrtExecutionProvider", "CPUExecutionProvider"])
    assert opts.get("trt_engine_cache_enable") != "True"  # engines built in memory, the bad file never loaded


def test_engine_cache_is_keyed_by_model_onnxruntime_and_options(tmp_path, monkeypatch):
    providers = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    opts = {"trt_engine_cache_enable": "True"}
    key = engine_cache_key("a" * 64, opts, providers)
    assert key == engine_cache_key("a" * 64, dict(opts), list(providers))
    assert key != engine_cache_key("b" * 64, opts, providers)  # another model (same 16-char prefix or not)
    assert key != engine_cache_key("a" * 16 + "b" * 48, opts, providers)
    assert key != engine_cache_key("a" * 64, {**opts, "trt_fp16_enable": "True"}, providers)
    assert key != engine_cache_key("a" * 64, opts, providers[::2])
    # the cache path itself is not part of the key (the same engines may live under any base dir)
    assert key == engine_cache_key("a" * 64, {**opts, "trt_engine_cache_path": "/x"}, providers)
    monkeypatch.setattr(ort_session.ort, "__version__", "0.0.0")
    assert key != engine_cache_key("a" * 64, opts, providers)
    monkeypatch.undo()
    base = tmp_path / "trt"
    a = tensorrt_options(str(base), "a" * 64, providers)
    b = tensorrt_options(str(base), "a" * 16 + "b" * 48, providers)
    assert a["trt_engine_cache_enable"] == "True"
    assert Path(a["trt_engine_cache_path"]).parent == base and Path(a["trt_engine_cache_path"]).is_dir()
    assert a["trt_engine_cache_path"] != b["trt_engine_cache_path"]


def edit_manifest(d: Path, edit) -> None:
    """Edit manifest.json in place, keeping it valid JSON and valid to `read_manifest`'s own checks."""
    m = json.loads((d / "manifest.json").read_text())
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m, indent=2))
    read_manifest(d)  # the edit passes today's verification (files' sha256 cover the ONNX files only)


@pytest.mark.parametrize("field,edit,expect", [
    # config.bev edited with it (the two must agree, tests/test_inputs_and_writers.py): the graphs still differ
    ("bev_grid", lambda m: (m["bev_grid"].update(resolution=0.5), m["config"]["bev"].update(resolution=0.5)),
     "bev_grid gives a 40x40 BeV but head.onnx takes 20x20 (input 'bev')"),
    ("embed_dim", lambda m: m.update(embed_dim=16),
     "embed_dim gives 16 channels but generator.onnx outputs 8 (output 'features')"),
    ("input", lambda m: m["input"].update(height=40),
     "input.height x input.width gives 40x64 images but generator.onnx takes 32x64 (input 'images')"),
])
def test_manifest_that_disagrees_with_the_graphs_is_refused_at_open(model, field, edit, expect):
    edit_manifest(model, edit)
    with pytest.raises(ModelDirError) as e:
        Pipeline(model, splat="numpy")
    msg = str(e.value)
    assert msg == f"{model / 'manifest.json'}: {expect}", msg
    assert "\n" not in msg


def _arg(name, shape, type_="tensor(float)"):
    return SimpleNamespace(name=name, shape=shape, type=type_)


def _fake(inputs, outputs):
    return SimpleNamespace(get_inputs=lambda: inputs, get_outputs=lambda: outputs)


def test_check_graphs_compares_static_dims_only(exported, tmp_path):
    m = read_manifest(exported.model_dir)
    gen_in = [_arg("images", ["N", 3, None, 64]), _arg("K", ["N", 3, 3]), _arg("cam2ego", [None, 4, 4])]
    gen_out = [_arg(n, ["32*N", d]) for n, d in
               (("positions", 3), ("scales", 3), ("rotations", 4), ("opacities", 1), ("features", "C"))]
    head_in = [_arg("bev", [1, 8, "H", "W"])]
    head_out = [_arg("seg", ["B", 4, 20, 20]), _arg("center", [1, 1, 20, None]), _arg("offset", [1, 2, 20, 20])]
    check_graphs(tmp_path, m, _fake(gen_in, gen_out), _fake(head_in, head_out))  # dynamic dims: not compared
    with pytest.raises(ModelDirError, match=r"feature_hw 4x8 gives 32 gaussians per camera but generator.onnx outputs "
                                            r"64 per camera \(output 'positions'\)$"):
        check_graphs(tmp_path, m, _fake(gen_in, [_arg("positions", ["N*64", 3])] + gen_out[1:]),
                     _fake(head_in, head_out))
    with pytest.raises(ModelDirError, match=r"classes lists 4 classes but head.onnx outputs 3 \(output 'seg'\)$"):
        check_graphs(tmp_path, m, _fake(gen_in, gen_out), _fake(head_in, [_arg("seg", [1, 3, 20, 20])] + head_out[1:]))
    with pytest.raises(ModelDirError, match=r"graphs.head.inputs are \['bev'\] but head.onnx takes \['x'\]$"):
        check_graphs(tmp_path, m, _fake(gen_in, gen_out), _fake([_arg("x", [1, 8, 20, 20])], head_out))


def test_engines_written_on_a_run_are_recorded(exported, tmp_path):
    """Dynamic-shape engines are built (and rebuilt for new shapes) on a run, not at session creation."""
    import onnxruntime as ort

    from gaussianbev.runtime.engine.ort_session import _record_engines_as_written

    d = tmp_path / "engines"
    d.mkdir()
    session = ort.InferenceSession(str(exported.model_dir / "head.onnx"), providers=["CPUExecutionProvider"])
    _record_engines_as_written(session, d)
    assert json.loads((d / ENGINE_RECORD).read_text())["files"] == {}
    (d / "built_on_first_run.engine").write_bytes(b"engine")  # as TensorRT would while this run builds
    session.run(None, {"bev": np.zeros((1, 8, 20, 20), np.float32)})
    files = json.loads((d / ENGINE_RECORD).read_text())["files"]
    assert files["built_on_first_run.engine"]["sha256"] == hashlib.sha256(b"engine").hexdigest()
    assert verify_engine_cache(d) and (d / "built_on_first_run.engine").exists()
