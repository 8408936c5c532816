"""Outputs that know their inputs, an API that sees what the CLI sees, every writer staged.

- a rerun skips a frame only when its outputs were made from the same scene dir, frame and files
  (calib.json bytes, image names / sizes / mtimes); a second run into a running one's output is refused;
- `Pipeline.stream` and `gbev infer` find the same scene dirs at any depth, and skip (and name) broken ones;
- a manifest whose `bev_grid` or `precision` disagrees with the model is refused; `--op-types` is checked;
- synth / demo / export / quantize on a read-only or full disk, or with `--out` naming a file: one line,
  before the work; a killed `gbev quantize` leaves nothing the next run does not remove.

Read-only and full filesystems are simulated (an unprivileged CI cannot mount them): `read_only`
makes os.open / os.mkdir under a folder fail with EROFS as a read-only mount does, and a full disk is
a write failing with ENOSPC or a `disk_usage` reporting 1 MiB free.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest

from gaussianbev.runtime.engine.provenance import png_record
from gaussianbev.runtime.errors import GbevWarning, ParameterError, UserError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_MODEL = os.path.join(REPO, "runtime", "default_model")
DEFAULT_INT8 = os.path.join(REPO, "runtime", "default_model_int8")


def infer_args(scene, out, model, *extra):
    return ["infer", "--scene-dir", scene, "--out", out, "--model", model, "--splat", "numpy", "--threads", "1",
            "--no-mosaic", *extra]


def one_line_error(code, err, *needles):
    assert code == 2, err
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)


def replace_flag(run_cli, verb: str) -> str:
    """The flag that lets `verb` replace an existing output (`--force`, or `--overwrite` where renamed)."""
    text = run_cli([verb, "--help"])[1]
    return "--overwrite" if "--overwrite" in text else "--force"


class Foreign:
    """A class torch's weights-only loader refuses to unpickle."""


def hidden(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.fixture
def read_only(monkeypatch):
    """`read_only(folder)`: from now on, creating or writing anything under `folder` fails with EROFS."""
    real_open, real_mkdir = os.open, os.mkdir
    roots: list[str] = []

    def under(path) -> bool:
        p = os.path.abspath(os.fspath(path))
        return any(p == r or p.startswith(r + os.sep) for r in roots)

    def fake_open(path, flags, mode=0o777, *args, **kwargs):
        if under(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))
        return real_open(path, flags, mode, *args, **kwargs)

    def fake_mkdir(path, mode=0o777, *args, **kwargs):
        if under(path):
            if os.path.lexists(path):
                raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), os.fspath(path))
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))
        return real_mkdir(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "open", fake_open)
    monkeypatch.setattr(os, "mkdir", fake_mkdir)

    def make(folder):
        folder.mkdir(parents=True, exist_ok=True)
        roots.append(os.path.abspath(folder))
        return folder

    return make


@pytest.fixture(scope="module")
def scene(tmp_path_factory, write_scene):
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, 2)
    return root


# -- 1. outputs record their input --------------------------------------------------------------------
def test_rerun_on_another_scene_or_frame_is_refused(scene, exported, tmp_path, run_cli, write_scene):
    other = tmp_path / "sceneB"
    write_scene(other, 2)  # the same pictures, another scene dir
    out = tmp_path / "rr"
    assert run_cli(infer_args(scene, out, exported.model_dir, "--save-npz"))[0] == 0
    rec = png_record((out / "000000.png").read_bytes())
    assert rec.input["scene"] == str(scene.resolve()) and rec.input["frame"] == "000000" and rec.input["digest"]
    with np.load(out / "000000.npz") as z:
        assert json.loads(str(z["run"]))["input"] == rec.input
    code, stdout, err = run_cli(infer_args(scene, out, exported.model_dir, "--save-npz"))
    assert code == 0 and "2 skipped" in stdout  # the same input: done
    code, _, err = run_cli(infer_args(other, out, exported.model_dir, "--save-npz"))
    one_line_error(code, err, f"000000.png: made with scene dir {scene.resolve()} (now {other.resolve()})",
                   "--overwrite")

    one = tmp_path / "one.png"
    assert run_cli(infer_args(scene, one, exported.model_dir, "--frame-range", "0"))[0] == 0
    code, _, err = run_cli(infer_args(scene, one, exported.model_dir, "--frame-range", "1"))
    one_line_error(code, err, "one.png: made with frame 000000 (now 000001)")
    code, stdout, err = run_cli(infer_args(scene, one, exported.model_dir, "--frame-range", "1", "--overwrite"))
    assert code == 0 and png_record(one.read_bytes()).input["frame"] == "000001"


def test_edited_calibration_or_replaced_image_is_not_taken_as_done(exported, tmp_path, run_cli, write_scene):
    scene = tmp_path / "scene"
    write_scene(scene, 2)
    out = tmp_path / "out"
    args = infer_args(scene, out, exported.model_dir)
    assert run_cli(args)[0] == 0
    calib = scene / "calib.json"
    calib.write_text(json.dumps(json.loads(calib.read_text()), indent=4))  # other bytes
    code, _, err = run_cli(args)
    one_line_error(code, err, "000000.png: made with other contents of frame 000000's images or calib.json",
                   "(and 1 more frame(s))")
    assert run_cli(args + ["--overwrite"])[0] == 0
    assert "2 skipped" in run_cli(args)[1]
    img = scene / "CAM_FRONT" / "000001.png"
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # the image was replaced
    code, _, err = run_cli(args)
    one_line_error(code, err, "000001.png: made with other contents of frame 000001's")


def test_a_second_run_into_a_running_ones_output_is_refused(scene, exported, tmp_path, run_cli):
    from gaussianbev.runtime.outputs.files import LOCK_NAME, OutputPlan

    out = tmp_path / "out"
    with OutputPlan(out, ["000000", "000001"]).lock():  # a run in progress (flock: per open file)
        code, stdout, err = run_cli(infer_args(scene, out, exported.model_dir, "--threshold", "0.3"))
        one_line_error(code, err, f"{out}: another gbev infer is writing there (pid {os.getpid()}")
        assert not list(out.glob("*.png"))
    code, _, err = run_cli(infer_args(scene, out, exported.model_dir))
    assert code == 0, err
    assert not (out / LOCK_NAME).exists()  # the lock goes with its run
    with OutputPlan(tmp_path / "x.png", ["000000"]).lock():  # a .png: its lock is beside it
        code, _, err = run_cli(infer_args(scene, tmp_path / "x.png", exported.model_dir, "--frame-range", "0"))
        one_line_error(code, err, "another gbev infer is writing there")


# -- 2. one scene discovery ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def roots(tmp_path_factory, write_scene):
    base = tmp_path_factory.mktemp("roots")
    write_scene(base / "r1" / "deep" / "er" / "scene", 2)  # the only scene, nested
    write_scene(base / "r3" / "scene1", 1)
    write_scene(base / "r3" / "sub" / "scene2", 2)
    for name in ("a", "b", "c"):
        write_scene(base / "bad" / name, 1)
    (base / "bad" / "b" / "calib.json").write_text("{ not json")
    (base / "bad" / "c" / "calib.json").write_text("[]")
    return base


def test_stream_finds_the_scene_dirs_the_cli_finds(roots, exported, tmp_path, run_cli):
    from gaussianbev.runtime.engine.pipeline import Pipeline

    pipe = Pipeline.open(exported.model_dir, splat="numpy", threads=1)
    for name, want in (("r1", ["deep/er/scene/000000", "deep/er/scene/000001"]),
                       ("r3", ["scene1/000000", "sub/scene2/000000", "sub/scene2/000001"])):
        got = [fr.frame_id for fr in pipe.stream(roots / name, workers=0)]
        assert got == want, (name, got)
        out = tmp_path / name
        code, _, err = run_cli(infer_args(roots / name, out, exported.model_dir))
        assert code == 0, err
        assert sorted(p.relative_to(out).with_suffix("").as_posix() for p in out.rglob("*.png")) == want


def test_a_root_with_broken_calibrations_runs_the_others_and_names_each(roots, exported, tmp_path, run_cli):
    from gaussianbev.runtime.engine.pipeline import Pipeline

    pipe = Pipeline.open(exported.model_dir, splat="numpy", threads=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = [fr.frame_id for fr in pipe.stream(roots / "bad", workers=0)]
    assert got == ["a/000000"]
    text = [str(w.message) for w in caught if issubclass(w.category, GbevWarning)]
    assert len(text) == 1 and "2 of 3 scene dirs" in text[0], text
    assert str(roots / "bad" / "b" / "calib.json") in text[0] and str(roots / "bad" / "c" / "calib.json") in text[0]

    out = tmp_path / "out"
    code, stdout, err = run_cli(infer_args(roots / "bad", out, exported.model_dir))
    assert code == 1, err
    assert (out / "a" / "000000.png").is_file()
    assert f"2 scene dir(s) unusable: {roots / 'bad' / 'b'}, {roots / 'bad' / 'c'}" in stdout
    assert "warning: 2 of 3 scene dirs" in err and "Traceback" not in err


def test_a_root_whose_every_scene_is_broken_is_one_error(roots, tmp_path):
    from gaussianbev.runtime.scene.frames import SceneFrames

    broken = tmp_path / "broken"
    shutil.copytree(roots / "bad" / "b", broken / "b")
    with pytest.raises(UserError, match="calib.json: not valid JSON"):
        SceneFrames(broken, skip_bad=True)


# -- 3. manifests that disagree with the model --------------------------------------------------------
def _copy_model(src, dst):
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*.ort-opt.*", "model.pt"))
    return dst


def _edit(model, fn):
    m = json.loads((model / "manifest.json").read_text())
    fn(m)
    (model / "manifest.json").write_text(json.dumps(m))


def test_a_bev_grid_that_disagrees_with_the_training_grid_is_refused(tmp_path):
    from gaussianbev.runtime.engine.manifest import ModelDirError, read_manifest

    model = _copy_model(DEFAULT_MODEL, tmp_path / "m")
    # the same 100x100 cells at another scale: the graphs' shapes cannot tell
    _edit(model, lambda m: m["bev_grid"].update(x_min=-50.0, x_max=50.0, y_min=-50.0, y_max=50.0, resolution=1.0))
    with pytest.raises(ModelDirError) as e:
        read_manifest(model)
    assert "bev_grid" in str(e.value) and "disagrees with config.bev" in str(e.value) and "\n" not in str(e.value)


def test_a_precision_label_must_describe_the_graphs(tmp_path):
    from gaussianbev.runtime.engine.manifest import ModelDirError, read_manifest

    floats = _copy_model(DEFAULT_MODEL, tmp_path / "f")
    _edit(floats, lambda m: m.update(precision={"generator": "int8", "head": "int8"}))
    with pytest.raises(ModelDirError, match="precision of generator says int8 but generator.onnx has no QDQ nodes"):
        read_manifest(floats)
    if not os.path.isfile(os.path.join(DEFAULT_INT8, "manifest.json")):
        pytest.skip("no shipped INT8 model in this install")
    q = _copy_model(DEFAULT_INT8, tmp_path / "q")
    _edit(q, lambda m: m.update(precision={"generator": "int8", "head": "float32"}))
    with pytest.raises(ModelDirError, match="precision of head says float32 but head.onnx has QuantizeLinear"):
        read_manifest(q)
    assert read_manifest(DEFAULT_INT8).precisions == {"generator": "int8", "head": "int8"}


def test_op_types_that_no_graph_has_are_an_error(scene, tmp_path, run_cli):
    pytest.importorskip("onnxruntime.quantization", reason="gbev quantize needs the quantize extra")
    pytest.importorskip("onnx", reason="gbev quantize needs the quantize extra")
    base = ["quantize", "--model", DEFAULT_MODEL, "--calib-data", scene, "--out", tmp_path / "q"]
    code, _, err = run_cli(base + ["--op-types", "head.Bogus"])
    one_line_error(code, err, "--op-types 'head.Bogus': head.onnx has no Bogus node (its op types: ", "Conv")
    code, _, err = run_cli(base + ["--op-types", "Einsum", "--graphs", "head"])  # a generator-only op
    one_line_error(code, err, "--op-types 'Einsum': head.onnx has no Einsum node")
    assert not (tmp_path / "q").exists()


# -- 4. writers on read-only / full disks, --out naming a file ---------------------------------------
SYNTH = ["--frames", "1", "--width", "32", "--height", "18", "--grid-extent", "4", "--grid-res", "1"]


def test_synth_on_a_read_only_or_full_disk_or_a_file(tmp_path, run_cli, read_only, monkeypatch):
    ro = read_only(tmp_path / "ro")
    code, _, err = run_cli(["synth", "--out", ro / "s", *SYNTH])
    one_line_error(code, err, f"{ro}: cannot write the scene dir there (Read-only file system)")
    (tmp_path / "f").write_text("x")
    code, _, err = run_cli(["synth", "--out", tmp_path / "f", *SYNTH])
    one_line_error(code, err, "exists and is not a directory")
    code, _, err = run_cli(["synth", "--out", tmp_path / "f" / "s", *SYNTH])
    one_line_error(code, err, f"{tmp_path / 'f'}: is a file, not a directory")

    from gaussianbev.runtime import fileio

    def full(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(fileio, "atomic_write_bytes", full)  # the disk fills at the first image
    code, _, err = run_cli(["synth", "--out", tmp_path / "s", *SYNTH])
    one_line_error(code, err, f"{tmp_path / 's'}: cannot write it (No space left on device); nothing was left there")
    assert not (tmp_path / "s").exists() and hidden(tmp_path) == []


def test_synth_refuses_a_disk_too_small_before_any_frame(tmp_path, run_cli, monkeypatch):
    """Onto a disk too small synth did all the work and failed at the end (10 s lost)."""
    from gaussianbev.data.synth import generate
    from gaussianbev.runtime import staging

    made = []
    monkeypatch.setattr(generate, "_write_one", lambda job: made.append(job[2]) or job[2])
    monkeypatch.setattr(staging.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(1 << 30, 1 << 30, 1 << 20))
    code, _, err = run_cli(["synth", "--out", tmp_path / "s", "--frames", "24"])  # 6 cameras 400x225, 200x200 gt
    need = generate.estimate_bytes(generate.SynthParams(), 24)
    one_line_error(code, err, f"1 MiB free, but the scene dir needs up to {need / 2**20:.0f} MiB")
    assert made == [] and not (tmp_path / "s").exists() and hidden(tmp_path) == []
    measured = 523_472 / 3  # bytes per frame of `gbev synth --frames 3 --seed 1` at the default size
    assert 2 * measured * 24 < need < 5 * measured * 24  # generous, not absurd
    code, _, err = run_cli(["synth", "--out", tmp_path / "s", *SYNTH])  # what fits in 1 MiB still runs
    assert code == 0 and made == [0], err


def test_demo_on_a_read_only_or_full_disk_or_a_file(tmp_path, run_cli, read_only, monkeypatch):
    ro = read_only(tmp_path / "ro")
    code, _, err = run_cli(["demo", "--out", ro / "d", "--frames", "1", "--splat", "numpy"])
    one_line_error(code, err, f"{ro / 'd'}: cannot write the demo there (Read-only file system)")
    (tmp_path / "f").write_text("x")
    code, _, err = run_cli(["demo", "--out", tmp_path / "f", "--frames", "1"])
    one_line_error(code, err, "exists and is not a directory")
    from gaussianbev.runtime import staging

    monkeypatch.setattr(staging.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(1 << 30, 1 << 30, 1 << 20))
    code, _, err = run_cli(["demo", "--out", tmp_path / "d", "--frames", "2"])
    one_line_error(code, err, "1 MiB free, but the demo needs up to 6 MiB")
    assert not (tmp_path / "d").exists()


def test_export_checks_its_output_before_exporting(exported, tmp_path, run_cli, read_only, monkeypatch):
    from gaussianbev.export import onnx_export

    def no_export(*a, **k):
        raise AssertionError("exported before the output was checked")

    monkeypatch.setattr(onnx_export, "_quiet_export", no_export)
    ro = read_only(tmp_path / "ro")
    code, _, err = run_cli(["export", "--ckpt", exported.ckpt, "--out", ro / "m"])
    one_line_error(code, err, f"{ro}: cannot write the model dir there (Read-only file system)")
    (tmp_path / "f").write_text("x")
    code, _, err = run_cli(["export", "--ckpt", exported.ckpt, "--out", tmp_path / "f",
                            replace_flag(run_cli, "export")])
    one_line_error(code, err, "exists and is not a directory")
    from gaussianbev.runtime import staging

    monkeypatch.setattr(staging.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(1 << 30, 1 << 30, 1 << 20))
    code, _, err = run_cli(["export", "--ckpt", exported.ckpt, "--out", tmp_path / "m"])
    one_line_error(code, err, "1 MiB free, but the model dir needs up to")
    assert hidden(tmp_path) == [] and not (tmp_path / "m").exists()


def test_quantize_checks_its_output_before_calibrating(exported, scene, tmp_path, run_cli, read_only, monkeypatch):
    pytest.importorskip("onnxruntime.quantization", reason="gbev quantize needs the quantize extra")
    pytest.importorskip("onnx", reason="gbev quantize needs the quantize extra")
    from gaussianbev.export import quantize as qz

    def no_calibration(*a, **k):
        raise AssertionError("calibrated before the output was checked")

    monkeypatch.setattr(qz, "collect_calibration", no_calibration)
    base = ["quantize", "--model", exported.model_dir, "--calib-data", scene, "--splat", "numpy"]
    ro = read_only(tmp_path / "ro")
    code, _, err = run_cli(base + ["--out", ro / "q"])
    one_line_error(code, err, f"{ro}: cannot write the quantized model dir there (Read-only file system)")
    (tmp_path / "f").write_text("x")
    force = replace_flag(run_cli, "quantize")
    code, _, err = run_cli(base + ["--out", tmp_path / "f", force])
    one_line_error(code, err, "exists and is not a directory")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("mine")
    code, _, err = run_cli(base + ["--out", tmp_path / "notes", force])
    one_line_error(code, err, "not a model directory")
    from gaussianbev.runtime import staging

    monkeypatch.setattr(staging.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(1 << 30, 1 << 30, 1 << 20))
    code, _, err = run_cli(base + ["--out", tmp_path / "q"])
    one_line_error(code, err, "1 MiB free, but the quantized model dir needs up to")
    assert hidden(tmp_path) == []


# -- 5. a killed quantize leaves nothing the next run does not remove -------------------------------
def test_a_killed_quantize_is_cleaned_by_the_next_run(exported, scene, tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime.quantization", reason="gbev quantize needs the quantize extra")
    pytest.importorskip("onnx", reason="gbev quantize needs the quantize extra")
    out = tmp_path / "q"
    child = textwrap.dedent(f"""
        import os, signal
        from gaussianbev.export import quantize as qz

        def die(src, dst, *args, **kwargs):
            open(dst, "wb").write(b"half a graph")
            os.kill(os.getpid(), signal.SIGKILL)

        qz.quantize_graph = die
        qz.quantize_model({str(exported.model_dir)!r}, {str(scene)!r}, {str(out)!r}, frames=1, threads=1,
                          splat="numpy")
    """)
    rc = subprocess.run([sys.executable, "-c", child], cwd=REPO, timeout=300).returncode
    assert rc == -9
    left = hidden(tmp_path)
    assert left and all(n.startswith(".q.") for n in left), left  # what kill -9 leaves

    from gaussianbev.export import quantize as qz

    def fails(*a, **k):
        raise RuntimeError("stop here")

    monkeypatch.setattr(qz, "quantize_graph", fails)
    with pytest.raises(RuntimeError, match="stop here"):
        qz.quantize_model(exported.model_dir, scene, out, frames=1, threads=1, splat="numpy")
    assert hidden(tmp_path) == [] and not out.exists()  # the dead run's dir and its own are gone


# -- the poor list ----------------------------------------------------------------------------------
def test_a_tiff_named_jpg_is_refused_without_decoding(tmp_path, write_scene, monkeypatch):
    import cv2

    from gaussianbev.runtime.scene import scene_format
    from gaussianbev.runtime.scene.scene_format import SceneDir, SceneFormatError

    write_scene(tmp_path / "s", 1, ext=".jpg")
    img = tmp_path / "s" / "CAM_FRONT" / "000000.jpg"
    ok, buf = cv2.imencode(".tiff", np.zeros((54, 96, 3), np.uint8))
    img.write_bytes(buf.tobytes())
    sd = SceneDir(tmp_path / "s")

    def no_decode(*a, **k):
        raise AssertionError("decoded")

    monkeypatch.setattr(scene_format.cv2, "imdecode", no_decode)
    with pytest.raises(SceneFormatError, match=r"000000\.jpg: is TIFF data, not JPEG or PNG"):
        sd.load_image("000000", sd.calib.cameras[sd.calib.names.index("CAM_FRONT")])


def test_writing_stops_at_the_first_write_without_room(exported, tmp_path, run_cli, write_scene, monkeypatch):
    from gaussianbev.runtime.engine import result
    from gaussianbev.runtime.engine.pipeline import Pipeline

    scene = tmp_path / "s"
    write_scene(scene, 8, n_cams=2)
    runs = []
    real_run = Pipeline.run
    monkeypatch.setattr(Pipeline, "run", lambda self, *a, **k: runs.append(1) or real_run(self, *a, **k))

    def full(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    from gaussianbev.runtime.outputs import files

    monkeypatch.setattr(result, "atomic_write_bytes", full)
    monkeypatch.setattr(files, "atomic_write_bytes", full)  # the writers that write there themselves
    code, stdout, err = run_cli(infer_args(scene, tmp_path / "out", exported.model_dir))
    one_line_error(code, err, "000000.png: cannot write (No space left on device); stopped after 0 frame(s) written")
    assert len(runs) <= 4, len(runs)  # not the 8 frames: at most the ones already in flight


def test_stream_with_an_index_out_of_range_is_a_parameter_error(scene, exported):
    from gaussianbev.runtime.engine.pipeline import Pipeline

    pipe = Pipeline.open(exported.model_dir, splat="numpy", threads=1)
    got = []
    with pytest.raises(ParameterError, match="frame index 99 is out of range for the 2 frames"):
        for fr in pipe.stream(scene, frames=iter([0, 1, 99])):
            got.append(fr.frame_id)
    assert got == ["000000", "000001"]


def test_out_with_another_file_suffix_makes_no_directory(scene, exported, tmp_path, run_cli):
    code, _, err = run_cli(infer_args(scene, tmp_path / "x.jpg", exported.model_dir, "--frame-range", "0"))
    one_line_error(code, err, "x.jpg: gbev infer writes PNG files")
    assert not (tmp_path / "x.jpg").exists()


def test_a_checkpoint_with_nan_weights_is_named_as_such(exported, tmp_path, run_cli):
    import torch

    from gaussianbev.training.checkpoint import load_checkpoint, save_checkpoint

    cfg, state, _ = load_checkpoint(exported.ckpt)
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    state = dict(state)
    state[name] = state[name].clone()
    state[name].view(-1)[0] = float("nan")
    save_checkpoint(tmp_path / "nan.pt", state, cfg, step=1)
    code, _, err = run_cli(["export", "--ckpt", tmp_path / "nan.pt", "--out", tmp_path / "m"])
    one_line_error(code, err, f"weight '{name}' holds 1 NaN/Inf value(s)")
    assert "export is wrong" not in err and not (tmp_path / "m").exists()

    torch.save({"format": "gaussianbev-checkpoint/1", "x": Foreign()}, tmp_path / "foreign.pt")
    code, _, err = run_cli(["export", "--ckpt", tmp_path / "foreign.pt", "--out", tmp_path / "m"])
    one_line_error(code, err, "not a readable checkpoint", "arbitrary code execution", "trusted source")
    assert "\x1b[" not in err


def test_ctrl_c_prints_interrupted(scene, exported, tmp_path, run_cli, monkeypatch):
    from gaussianbev.runtime.scene import frames

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(frames, "open_scene_or_root", interrupt)
    code, _, err = run_cli(infer_args(scene, tmp_path / "out", exported.model_dir))
    assert code == 130 and err.strip() == "interrupted", err


def test_an_unreachable_ray_address_fails_within_seconds(scene, exported, tmp_path, run_cli):
    from gaussianbev.runtime.outputs.ray_infer import check_reachable

    t0 = time.perf_counter()
    with pytest.raises(UserError, match=r"Ray at 127\.0\.0\.1:1: cannot connect"):
        check_reachable("127.0.0.1:1")
    with pytest.raises(UserError, match=r"Ray at ray://127\.0\.0\.1:1: cannot connect"):
        check_reachable("ray://127.0.0.1:1")
    check_reachable("auto")  # not a HOST:PORT: Ray's to resolve
    assert time.perf_counter() - t0 < 10
    pytest.importorskip("ray.data", reason="--ray needs the ray extra")
    t0 = time.perf_counter()
    code, _, err = run_cli(["infer", "--scene-dir", scene, "--out", tmp_path / "o", "--model", exported.model_dir,
                            "--splat", "numpy", "--ray", "--ray-address", "127.0.0.1:1"])
    one_line_error(code, err, "Ray at 127.0.0.1:1: cannot connect")
    assert time.perf_counter() - t0 < 30
