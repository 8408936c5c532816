"""`gbev infer` skips only what is really done by the same model and settings, and says why otherwise."""

from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from gaussianbev.runtime.engine.manifest import read_manifest
from gaussianbev.runtime.engine.provenance import PNG_KEY, RunRecord, existing_output, png_record


@pytest.fixture(scope="module")
def scene(tmp_path_factory, write_scene):
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, 3)
    return root


def infer_args(scene, out, model, *extra):
    return ["infer", "--scene-dir", scene, "--out", out, "--model", model, "--splat", "numpy", "--threads", "1",
            *extra]


def test_outputs_carry_the_run_record(scene, exported, tmp_path, run_cli):
    out = tmp_path / "out"
    code, _, err = run_cli(infer_args(scene, out, exported.model_dir, "--save-npz", "--threshold", "0.4"))
    assert code == 0, err
    files = read_manifest(exported.model_dir).files
    rec = png_record((out / "000000.png").read_bytes())
    assert rec is not None and rec.model == files and rec.threshold == 0.4 and rec.splat == "numpy"
    assert rec.precision == "float32" and rec.picture == "bev+cameras"
    with np.load(out / "000000.npz") as z:
        assert RunRecord.from_json(str(z["run"])) == rec
    assert cv2.imread(str(out / "000000.png")) is not None  # the tEXt chunk does not disturb decoders


def test_rerun_with_other_settings_is_refused_then_overwritten(scene, exported, tmp_path, run_cli):
    out = tmp_path / "out"
    args = infer_args(scene, out, exported.model_dir)
    assert run_cli(args)[0] == 0
    stamp = os.stat(out / "000001.png").st_mtime_ns
    code, stdout, err = run_cli(args)
    assert code == 0 and "3 skipped" in stdout  # same settings: done
    code, _, err = run_cli(args + ["--threshold", "0.3"])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "000000.png: made with threshold 0.5 (now 0.3) (and 2 more frame(s)); pass --overwrite to recompute" in err
    assert os.stat(out / "000001.png").st_mtime_ns == stamp  # nothing was computed
    code, _, err = run_cli(args + ["--no-mosaic"])
    assert code == 2 and "picture bev+cameras (now bev)" in err
    code, stdout, err = run_cli(args + ["--threshold", "0.3", "--overwrite"])
    assert code == 0 and stdout.startswith("3 frames in ")
    assert png_record((out / "000001.png").read_bytes()).threshold == 0.3


def test_another_model_is_a_difference(scene, exported, tmp_path, run_cli):
    onnx = pytest.importorskip("onnx", reason="re-saving a graph needs onnx (the train extra)")
    from gaussianbev.runtime.engine.manifest import sha256_file

    out = tmp_path / "out"
    assert run_cli(infer_args(scene, out, exported.model_dir, "--frame-range", "0"))[0] == 0
    other = tmp_path / "other_model"
    shutil.copytree(exported.model_dir, other, ignore=shutil.ignore_patterns("*.ort-opt.*"))
    g = onnx.load(other / "head.onnx")
    g.doc_string = "another export"  # same function, other bytes: another model as far as provenance goes
    onnx.save(g, other / "head.onnx")
    m = json.loads((other / "manifest.json").read_text())
    m["files"]["head.onnx"] = sha256_file(other / "head.onnx")
    (other / "manifest.json").write_text(json.dumps(m))
    code, _, err = run_cli(infer_args(scene, out, other, "--frame-range", "0"))
    assert code == 2 and "000000.png: made with a different model; pass --overwrite" in err


def test_damaged_or_missing_outputs_are_recomputed(scene, exported, tmp_path, run_cli):
    out = tmp_path / "out"
    args = infer_args(scene, out, exported.model_dir, "--save-npz")
    assert run_cli(args)[0] == 0
    png = out / "000000.png"
    png.write_bytes(png.read_bytes()[:200])  # truncated: exists, does not decode
    (out / "000001.npz").unlink()
    assert existing_output(png)[0] == "corrupt"
    code, stdout, err = run_cli(args)
    assert code == 0, err
    assert stdout.startswith("2 frames in ") and "1 skipped" in stdout
    assert existing_output(png)[0] == "ok" and (out / "000001.npz").is_file()


def test_outputs_without_a_record_are_not_taken_as_done(scene, exported, tmp_path, run_cli):
    out = tmp_path / "out"
    out.mkdir()
    cv2.imwrite(str(out / "000000.png"), np.zeros((8, 8, 3), np.uint8))  # someone else's picture
    code, _, err = run_cli(infer_args(scene, out, exported.model_dir, "--frame-range", "0"))
    assert code == 2 and "000000.png: has no run record" in err and "--overwrite" in err


def test_out_png_that_is_a_directory(scene, exported, tmp_path, run_cli):
    out = tmp_path / "x.png"
    out.mkdir()
    code, _, err = run_cli(infer_args(scene, out, exported.model_dir, "--frame-range", "0"))
    assert code == 2 and f"{out}: is an existing directory" in err
    assert list(out.iterdir()) == []


def test_unwritable_output_is_reported_before_any_frame(scene, exported, tmp_path, run_cli, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, stdout, err = run_cli(infer_args(scene, blocker / "out", exported.model_dir))
    assert code == 2 and f"{blocker / 'out'}: cannot write outputs there" in err and stdout == ""

    from gaussianbev.runtime.outputs import files as outputs

    monkeypatch.setattr(outputs.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10 << 30, 10 << 30, 1 << 20))
    code, stdout, err = run_cli(infer_args(scene, tmp_path / "out", exported.model_dir, "--save-npz"))
    assert code == 2 and "1 MiB free, but 3 frames need up to 6 MiB" in err and stdout == ""
    assert not any((tmp_path / "out").glob("*.png"))


def test_png_record_roundtrip_and_damage():
    from gaussianbev.runtime.engine.provenance import png_with_record

    ok, buf = cv2.imencode(".png", np.full((4, 5, 3), 7, np.uint8))
    rec = RunRecord(model={"a.onnx": "f" * 64}, threshold=0.5, splat="numba", precision="float32", picture="bev")
    data = png_with_record(buf.tobytes(), rec)
    assert png_record(data) == rec and png_record(buf.tobytes()) is None
    assert (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) == 7).all()
    i = data.index(PNG_KEY) + len(PNG_KEY) + 5
    assert png_record(data[:i] + b"X" + data[i + 1:]) is None  # CRC mismatch: not trusted
    assert rec.differences(rec) == [] and RunRecord.from_json("{") is None
