"""`gbev infer`: single frame and batch outputs, a corrupt image in a batch, reruns, and user errors."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.engine.visualize import CLASS_COLORS
from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.scene.frames import parse_frames
from gaussianbev.runtime.scene.scene_format import SceneDir


@pytest.fixture(scope="module")
def scene(tmp_path_factory, write_scene):
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, 4)
    return root


@pytest.fixture(scope="module")
def model_dir(exported):
    return exported.model_dir


def test_single_frame_png_and_npz_match_the_pipeline(scene, model_dir, tmp_path, run_cli):
    out = tmp_path / "bev.png"
    code, stdout, err = run_cli(["infer", "--scene-dir", scene, "--out", out, "--model", model_dir,
                                 "--frame-range", "1:2", "--save-npz", "--splat", "numpy"])
    assert code == 0, err
    assert stdout.startswith("1 frame in ") and "frames/s" in stdout
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] > img.shape[0] > 400  # BeV panel plus the camera mosaic
    with np.load(tmp_path / "bev.npz") as z:
        probs, masks, grid = z["probs"], z["masks"], z["grid"]
    sd = SceneDir(scene)
    ref = Pipeline(model_dir, splat="numpy").run(sd.load_images("000001"), sd.calib)
    np.testing.assert_array_equal(probs, ref.probs)
    np.testing.assert_array_equal(masks, ref.masks.astype(np.uint8))
    np.testing.assert_array_equal(grid, ref.grid.as_array())
    # the PNG shows the predicted classes: the vehicle colour appears iff some vehicle cell is on
    bev = img[:, :400]
    has_vehicle_px = bool((np.abs(bev.astype(int) - CLASS_COLORS["vehicle"]).sum(-1) < 10).any())
    assert has_vehicle_px == bool(ref.masks[0].any())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bev.npz", "bev.png"]  # no temp files left


def test_no_mosaic_is_the_bev_panel_alone(scene, model_dir, tmp_path, run_cli):
    out = tmp_path / "bev.png"
    code, _, err = run_cli(["infer", "--scene-dir", scene, "--out", out, "--model", model_dir, "--frame-range", "0",
                            "--no-mosaic", "--splat", "numpy", "--threads", "1"])
    assert code == 0, err
    img = cv2.imread(str(out))
    assert img.shape[1] == 400  # 20 cells x 20 px, no mosaic beside it


def test_batch_with_a_corrupt_image_reruns_and_overwrite(model_dir, tmp_path, run_cli, write_scene):
    scene = tmp_path / "scene"
    write_scene(scene, 4, ext=".jpg")
    bad = scene / "CAM_BACK" / "000002.jpg"
    bad.write_bytes(b"\xff\xd8 this is not a jpeg")
    out = tmp_path / "out"
    args = ["infer", "--scene-dir", scene, "--out", out, "--model", model_dir, "--save-npz", "--splat", "numpy"]
    code, stdout, err = run_cli(args)
    assert code == 1
    assert f"frame 000002: {bad}: not a decodable image (corrupt or unsupported)" in err
    assert sorted(p.name for p in out.iterdir()) == [f"00000{i}.{e}" for i in (0, 1, 3) for e in ("npz", "png")]
    assert stdout.startswith("3 frames in ") and "1 failed: 000002" in stdout
    stamp = os.stat(out / "000000.png").st_mtime_ns

    code, stdout, err = run_cli(args)  # rerun: done frames are skipped, the bad one fails again
    assert code == 1 and stdout.startswith("0 frames in ") and "3 skipped" in stdout
    assert os.stat(out / "000000.png").st_mtime_ns == stamp

    bad.unlink()  # fix the scene: a frame missing a camera image is reported, not fatal
    code, stdout, err = run_cli(args + ["--overwrite", "--frame-range", "1:"])
    assert code == 1
    assert "frame 000002: " in err and "frame 000002 has no CAM_BACK image" in err
    assert stdout.startswith("2 frames in ")
    assert os.stat(out / "000000.png").st_mtime_ns == stamp  # outside --frames 1:
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("case", ["no_scene", "no_calib", "frames_syntax", "frames_empty", "png_many", "no_model",
                                  "bad_model", "provider", "cuda", "splat"])
def test_user_errors(case, scene, model_dir, tmp_path, run_cli, monkeypatch):
    args = {"--scene-dir": scene, "--out": tmp_path / "out", "--model": model_dir}
    if case == "no_scene":
        args["--scene-dir"] = tmp_path / "nope"
        expect = f"{tmp_path / 'nope'}: scene dir not found"
    elif case == "no_calib":
        (tmp_path / "empty").mkdir()
        args["--scene-dir"] = tmp_path / "empty"
        expect = f"{tmp_path / 'empty' / 'calib.json'}: calibration file not found"
    elif case == "frames_syntax":
        args["--frame-range"] = "1-3"
        expect = "--frame-range '1-3': expected A:B, A:, :B or A"
    elif case == "frames_empty":
        args["--frame-range"] = "10:20"
        expect = "--frame-range 10:20: selects no frame of the 4 in"
    elif case == "png_many":
        args["--out"] = tmp_path / "x.png"
        expect = f"{tmp_path / 'x.png'}: --out is a .png file but 4 frames are selected; give a directory"
    elif case == "no_model":  # an install without the shipped default model
        import gaussianbev.runtime.engine.options as options

        monkeypatch.setattr(options, "default_model_dir", lambda: None)
        del args["--model"]
        expect = "--model is required"
    elif case == "bad_model":
        args["--model"] = tmp_path
        expect = f"{tmp_path / 'manifest.json'}: not found"
    elif case == "provider":
        args["--provider"] = "tpu"
        expect = "--provider 'tpu': choose from cpu, cuda, tensorrt, auto"
    elif case == "cuda":
        import onnxruntime as ort

        if "CUDAExecutionProvider" in ort.get_available_providers():
            pytest.skip("this onnxruntime ships CUDA")
        args["--provider"] = "cuda"
        expect = "execution provider 'cuda' (CUDAExecutionProvider) is not available in this onnxruntime"
    else:
        args["--splat"] = "gpu"
        expect = "--splat 'gpu': choose from numpy, numba, graph, auto"
    code, _, err = run_cli(["infer", *[x for kv in args.items() for x in kv]])
    assert code == 2
    assert err.startswith("error: ") and expect in err, err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_parse_frames():
    assert parse_frames(None, 5) == slice(None)
    assert list(range(10))[parse_frames("2:4", 10)] == [2, 3]
    assert list(range(10))[parse_frames(":2", 10)] == [0, 1]
    assert list(range(10))[parse_frames("-2:", 10)] == [8, 9]
    assert list(range(10))[parse_frames("-1", 10)] == [9]
    assert list(range(10))[parse_frames("12", 10)] == []
    with pytest.raises(UserError):
        parse_frames("a:b", 10)


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory, write_scene):
    """A root of three scene dirs at two depths (a, b/x, b/y), plus a folder without a calib.json."""
    root = tmp_path_factory.mktemp("root")
    for rel, n in (("a", 3), ("b/x", 2), ("b/y", 2)):
        write_scene(root / rel, n)
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("not a scene dir")
    return root


def test_root_of_scene_dirs_writes_by_relative_path_and_reruns(scene_root, model_dir, tmp_path, run_cli):
    out = tmp_path / "out"
    args = ["infer", "--scene-dir", scene_root, "--out", out, "--model", model_dir, "--save-npz", "--splat", "numpy"]
    code, stdout, err = run_cli(args)
    assert code == 0, err
    assert stdout.startswith("7 frames in ") and "frames/s" in stdout
    want = [f"{rel}/00000{i}.{e}" for rel, n in (("a", 3), ("b/x", 2), ("b/y", 2))
            for i in range(n) for e in ("npz", "png")]
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == sorted(want)
    pipe = Pipeline(model_dir, splat="numpy")
    for rel in ("a", "b/y"):  # each scene's frames are that scene's own results
        sd = SceneDir(scene_root / rel)
        with np.load(out / rel / "000001.npz") as z:
            np.testing.assert_array_equal(z["probs"], pipe.run(sd.load_images("000001"), sd.calib).probs)
    stamp = os.stat(out / "b/x/000000.png").st_mtime_ns
    code, stdout, err = run_cli(args)  # rerun: every frame is done
    assert code == 0 and stdout.startswith("0 frames in ") and "7 skipped" in stdout
    assert os.stat(out / "b/x/000000.png").st_mtime_ns == stamp


def test_root_of_scene_dirs_frames_select_within_each_scene_and_bad_frames(scene_root, model_dir, tmp_path, run_cli,
                                                                            write_scene):
    out = tmp_path / "out"
    code, stdout, err = run_cli(["infer", "--scene-dir", scene_root, "--out", out, "--model", model_dir,
                                 "--frame-range", "1:", "--splat", "numpy", "--no-mosaic"])
    assert code == 0, err
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*.png")) == [
        "a/000001.png", "a/000002.png", "b/x/000001.png", "b/y/000001.png"]
    code, _, err = run_cli(["infer", "--scene-dir", scene_root, "--out", out, "--model", model_dir,
                            "--frame-range", "5:"])
    assert code == 2 and "--frame-range 5:: selects no frame in any of the 3 scene dirs under" in err

    root = tmp_path / "root"  # a bad image in one scene of a root: that frame fails, the others are written
    write_scene(root / "s1", 2, ext=".jpg")
    write_scene(root / "s2", 2, ext=".jpg")
    bad = root / "s2" / "CAM_FRONT" / "000000.jpg"
    bad.write_bytes(b"\xff\xd8 not a jpeg")
    code, stdout, err = run_cli(["infer", "--scene-dir", root, "--out", tmp_path / "o2", "--model", model_dir,
                                 "--splat", "numpy"])
    assert code == 1
    assert f"frame s2/000000: {bad}: not a decodable image" in err
    assert stdout.startswith("3 frames in ") and "1 failed: s2/000000" in stdout
    assert sorted(p.relative_to(tmp_path / "o2").as_posix() for p in (tmp_path / "o2").rglob("*.png")) == [
        "s1/000000.png", "s1/000001.png", "s2/000001.png"]


def test_ray_flags_without_ray_and_ray_not_installed(scene, model_dir, tmp_path, run_cli, monkeypatch):
    base = ["infer", "--scene-dir", scene, "--out", tmp_path / "out", "--model", model_dir]
    code, _, err = run_cli(base + ["--ray-workers", "2"])
    assert code == 2 and "--ray-workers needs --ray" in err
    code, _, err = run_cli(base + ["--workers", "2"])  # the old spelling: one deprecation line, the same error
    assert code == 2 and err.splitlines() == [
        "deprecated: --workers is now --ray-workers (the old spelling goes in a later release)",
        "error: --ray-workers needs --ray"]
    code, _, err = run_cli(base + ["--ray", "--threads", "2"])
    assert code == 2 and "with --ray give --threads-per-worker" in err
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError, as without the extra
    code, _, err = run_cli(base + ["--ray"])
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "--ray needs Ray Data, which is not installed" in err and "pip install -e '.[ray]'" in err
    assert not (tmp_path / "out").exists()
