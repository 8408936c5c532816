"""One frozen `InferSettings` per inference run: checked once with one-line errors, handed whole to
`Pipeline.open`, `BatchRun` and the run record; `--model` with a `--precision` that disagrees is refused;
`--verify-inputs` hashes the input bytes, so a rerun notices an image rewritten with the same size and mtime."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIRS, default_model_dir
from gaussianbev.runtime.engine.settings import InferSettings, settings_from
from gaussianbev.runtime.errors import ParameterError

needs_model = pytest.mark.skipif(default_model_dir() is None, reason="runs the shipped default model")
FAST = ["--splat", "numpy", "--threads", "1", "--no-mosaic"]


@pytest.mark.parametrize("given, message", [
    ({"threads": 0}, "threads must be >= 1, got 0"),
    ({"threads": 1.5}, "threads must be a whole number >= 1, got 1.5"),
    ({"provider": "gpu"}, "provider 'gpu': choose from cpu, cuda, tensorrt, auto"),
    ({"splat": "cuda"}, "splat 'cuda': choose from numpy, numba, graph, auto"),
    ({"engine": "tvm"}, "engine 'tvm': choose from onnxruntime, openvino"),
    ({"engine": "openvino", "splat": "graph"},
     "engine openvino: splat 'graph' runs model.onnx in ONNX Runtime (engine onnxruntime)"),
    ({"threshold": 1.5}, "threshold must be in (0, 1), got 1.5"),
    ({"threshold": "0.5"}, "threshold must be a number in (0, 1), got '0.5'"),
    ({"mosaic": "yes"}, "mosaic must be True or False, got 'yes'"),
    ({"save_npz": 1}, "save_npz must be True or False, got 1"),
    ({"verify_inputs": None}, "verify_inputs must be True or False, got None"),
    ({"decode_workers": -1}, "decode_workers must be >= 0, got -1"),
    ({"decode_workers": True}, "decode_workers must be >= 0, got True"),
])
def test_each_bad_setting_is_one_line_naming_it(given, message):
    with pytest.raises(ParameterError) as e:
        InferSettings(**given)
    assert str(e.value) == message
    assert e.value.param == next(iter(given)) and "\n" not in str(e.value)


def test_settings_are_checked_once_normalized_and_frozen():
    s = InferSettings(threads=np.int64(2), threshold=np.float32(0.25), mosaic=np.bool_(False))
    assert (type(s.threads), type(s.threshold), type(s.mosaic)) == (int, float, bool)
    assert (s.threads, s.threshold, s.mosaic) == (2, 0.25, False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.threads = 3
    with pytest.raises(ParameterError, match=r"^threads must be >= 1, got 0$"):
        dataclasses.replace(s, threads=0)  # a change is checked as a new object is


def test_keyword_arguments_build_the_settings_or_name_the_mistake():
    assert settings_from(splat="numpy", threads=1) == InferSettings(splat="numpy", threads=1)
    s = InferSettings(splat="numpy")
    assert settings_from(s) is s
    with pytest.raises(ParameterError, match=r"^thread is not a setting of an inference run \(did you mean "
                                             r"threads\?\)$"):
        settings_from(thread=2)
    with pytest.raises(ParameterError, match=r"^settings holds every setting: give it alone or keyword arguments "
                                             r"\(threads=\.\.\.\), not both$"):
        settings_from(s, threads=2)
    with pytest.raises(ParameterError, match=r"^settings must be an InferSettings, got dict$"):
        settings_from({"threads": 2})


@needs_model
def test_pipeline_and_batch_run_take_the_settings_whole(tmp_path, write_scene):
    from gaussianbev.runtime import BatchRun, Pipeline, run_batch
    from gaussianbev.runtime.engine.provenance import png_record, run_record

    s = InferSettings(splat="numpy", threads=1, threshold=0.4, mosaic=False)
    pipe = Pipeline.open(None, s)
    assert pipe.settings is s and pipe.threshold == 0.4 and pipe.threads == 1 and pipe.splat_backend == "numpy"
    assert Pipeline.open(splat="numpy", threads=1, threshold=0.4, mosaic=False).settings == s  # the old keywords
    with pytest.raises(ParameterError, match="^settings holds every setting"):
        Pipeline.open(None, s, threads=2)

    write_scene(tmp_path / "scene", 1)
    with BatchRun(tmp_path / "scene", tmp_path / "out", None, s) as run:
        assert run.settings is s and run.pipeline.settings is s
        assert [fr.ok for fr in run] == [True]
    # the record comes from the manifest and the settings alone: what the file carries
    rec = png_record((tmp_path / "out" / "000000.png").read_bytes())
    assert dataclasses.replace(rec, input=None) == run_record(pipe.manifest, s)
    assert (rec.threshold, rec.splat, rec.picture) == (0.4, "numpy", "bev")
    assert run_batch(tmp_path / "scene", tmp_path / "out", settings=s).skipped == 1  # the same settings: done


@needs_model
@pytest.mark.skipif(default_model_dir("int8") is None, reason="needs the shipped INT8 model")
def test_model_with_a_precision_that_disagrees_is_refused(tmp_path, write_scene, run_cli, monkeypatch):
    write_scene(tmp_path / "scene", 1)
    int8 = DEFAULT_MODEL_DIRS["int8"]
    args = ["infer", "--scene-dir", tmp_path / "scene", *FAST]
    code, _, err = run_cli(args + ["--out", tmp_path / "a", "--model", int8, "--precision", "float32"])
    assert code == 2 and err.strip() == (
        f"error: --precision float32 disagrees with the model {int8}, whose graphs are int8 "
        f"({int8 / 'manifest.json'}); leave out --precision (a model dir runs as it is), or give a float32 model")
    assert not (tmp_path / "a").exists()  # refused before anything is written
    for extra in ([], ["--precision", "int8"]):  # a model alone runs as it is; a precision that agrees is fine
        code, stdout, err = run_cli(args + ["--out", tmp_path / f"b{len(extra)}", "--model", int8, *extra])
        assert code == 0, err
    code, _, err = run_cli(args + ["--out", tmp_path / "c", "--model", DEFAULT_MODEL_DIRS["float32"],
                                   "--precision", "int8"])
    assert code == 2 and "--precision int8 disagrees with the model" in err and "whose graphs are float32" in err

    from gaussianbev.runtime.engine import manifest, options

    class Mixed:  # `gbev quantize --graphs generator`: an INT8 model with a float head
        precisions = {"generator": "int8", "head": "float32"}

    monkeypatch.setattr(manifest, "read_manifest", lambda d: Mixed)
    options.check_model_precision(tmp_path, "int8")
    with pytest.raises(ParameterError, match=r"^precision float32 disagrees with the model .*, whose graphs are "
                                             r"generator int8, head float32 "):
        options.check_model_precision(tmp_path, "float32")


@pytest.mark.parametrize("verb", [
    ["eval", "--data", "{scene}"],
    ["bench", "--scene-dir", "{scene}", "--iters", "1", "--warmup", "0"],
    ["demo", "--out", "{tmp}/demo", "--frames", "1"],
])
def test_every_verb_refuses_a_model_with_a_precision_that_disagrees(tmp_path, write_scene, run_cli, verb):
    """Not infer alone: eval, bench and demo let --model win silently over a typed --precision."""
    write_scene(tmp_path / "scene", 1)  # refused before any frame is read
    int8 = DEFAULT_MODEL_DIRS["int8"]
    args = [a.format(scene=tmp_path / "scene", tmp=tmp_path) for a in verb]
    code, _, err = run_cli(args + ["--model", int8, "--precision", "float32", "--threads", "1"])
    assert code == 2 and err.strip() == (
        f"error: --precision float32 disagrees with the model {int8}, whose graphs are int8 "
        f"({int8 / 'manifest.json'}); leave out --precision (a model dir runs as it is), or give a float32 model")
    assert not (tmp_path / "demo").exists()


def _same_size_same_mtime(path) -> None:
    """Other bytes in `path`, its size and mtime as they were (what `cp -p` of another same-size file gives)."""
    st = path.stat()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns


@needs_model
def test_verify_inputs_notices_what_size_and_mtime_miss(tmp_path, write_scene, run_cli):
    from gaussianbev.runtime.engine.provenance import png_record

    write_scene(tmp_path / "scene", 2, ext=".jpg")
    out = tmp_path / "out"
    args = ["infer", "--scene-dir", tmp_path / "scene", "--out", out, *FAST]
    code, _, err = run_cli(args)
    assert code == 0, err
    assert "bytes" not in png_record((out / "000000.png").read_bytes()).input  # the default record as it was
    code, _, err = run_cli(args + ["--verify-inputs"])  # made without the bytes: they cannot be vouched for
    assert code == 2 and err.strip() == (
        f"error: {out / '000000.png'}: made with no hash of its input's bytes (made without --verify-inputs) "
        "(and 1 more frame(s)); pass --overwrite to recompute, or write elsewhere")

    assert run_cli(args + ["--verify-inputs", "--overwrite"])[0] == 0
    assert png_record((out / "000000.png").read_bytes()).input["bytes"]
    code, stdout, _ = run_cli(args + ["--verify-inputs"])
    assert code == 0 and "; 2 skipped (outputs exist; inputs matched by their bytes; --overwrite to redo)" in stdout
    code, stdout, _ = run_cli(args)  # a verified output is done for a run that does not verify too
    assert code == 0 and ("; 2 skipped (outputs exist; inputs matched by size and mtime, --verify-inputs to match "
                          "their bytes; --overwrite to redo)") in stdout

    _same_size_same_mtime(tmp_path / "scene" / "CAM_FRONT" / "000001.jpg")
    code, stdout, _ = run_cli(args)
    assert code == 0 and "2 skipped" in stdout  # the gap the default leaves, and its skip line says so
    code, _, err = run_cli(args + ["--verify-inputs"])
    assert code == 2 and err.strip() == (
        f"error: {out / '000001.png'}: made with other contents of frame 000001's images or calib.json (their "
        "bytes changed since); pass --overwrite to recompute, or write elsewhere")

    img = tmp_path / "scene" / "CAM_BACK" / "000000.jpg"
    os.utime(img, ns=(img.stat().st_atime_ns, img.stat().st_mtime_ns + 10**9))  # touched: the same bytes
    code, stdout, _ = run_cli(args + ["--verify-inputs", "--frame-range", "0"])
    assert code == 0 and "1 skipped" in stdout  # by bytes, a touched file is still done
    code, _, err = run_cli(args + ["--frame-range", "0"])
    assert code == 2 and "(their size or mtime changed since)" in err


@needs_model
def test_verify_inputs_on_a_source_without_files_is_refused(tmp_path, write_scene):
    from gaussianbev.runtime import BatchRun, Pipeline
    from gaussianbev.runtime.scene.frames import SceneFrames

    write_scene(tmp_path / "scene", 1)

    class Frames:  # a FrameSource that records what it reads, as a bag does, but has no files to hash
        def __init__(self):
            self._scene = SceneFrames(tmp_path / "scene")
            self.frame_ids = self._scene.frame_ids

        def __len__(self):
            return len(self._scene)

        def calib(self, i):
            return self._scene.calib(i)

        def load_images(self, i):
            return self._scene.load_images(i)

        def load_gt(self, i):
            return self._scene.load_gt(i)

        def gt_where(self, i):
            return self._scene.gt_where(i)

        def input_of(self, i):
            return {"scene": "memory", "frame": self.frame_ids[i], "digest": "-"}

    message = r"^verify_inputs hashes the image files of scene dirs, which the frames of a Frames are not \(leave out "
    with pytest.raises(ParameterError, match=message + r"verify_inputs\)$"):
        BatchRun(Frames(), tmp_path / "out", splat="numpy", threads=1, verify_inputs=True)
    pipe = Pipeline.open(splat="numpy", threads=1, verify_inputs=True)
    with pytest.raises(ParameterError, match=message):
        next(pipe.stream(Frames()))
    fr = next(pipe.stream(tmp_path / "scene"))
    assert fr.ok and len(fr.source["bytes"]) == 32  # a scene dir's frames carry the hash of their bytes
