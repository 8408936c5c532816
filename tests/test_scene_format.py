"""Scene-dir reader/writer: round trip and every bad input the format promises to reject."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.geometry.transforms import camera_rotation, matrix_to_quat
from gaussianbev.runtime.scene.scene_format import (
    Calib,
    Camera,
    SceneDir,
    SceneFormatError,
    read_calib,
    read_gt,
    write_calib,
    write_frame,
)


def _calib(n: int = 2, w: int = 32, h: int = 20) -> Calib:
    cams = []
    for i in range(n):
        k = np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])
        q = matrix_to_quat(camera_rotation(np.deg2rad(60 * i)))
        cams.append(Camera(f"CAM_{i}", w, h, k, np.array([1.0, 0.0, 1.6]), q))
    return Calib(cams, bev_grid=BevGrid(-4, 4, -4, 4, 0.5), meta={"generator": "test"})


def _gt(grid: BevGrid) -> dict:
    rng = np.random.default_rng(0)
    return {
        "masks": (rng.random((4,) + grid.shape) > 0.5).astype(np.uint8),
        "grid": grid.as_array(),
        "depth": rng.random((2, 20, 32)).astype(np.float16),
    }


@pytest.fixture
def scene(tmp_path):
    calib = _calib()
    root = tmp_path / "scene"
    write_calib(root / "calib.json", calib)
    rng = np.random.default_rng(1)
    for f in ("000001", "000000"):
        imgs = [rng.integers(0, 255, (20, 32, 3), dtype=np.uint8) for _ in calib.cameras]
        write_frame(root, calib, f, imgs, gt=_gt(calib.bev_grid), ext=".png")
    return root


def _edit_calib(root, fn):
    path = root / "calib.json"
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))
    return path


def test_round_trip(scene):
    sd = SceneDir(scene)
    assert sd.frame_ids == ["000000", "000001"]
    calib = _calib()
    assert sd.calib.names == calib.names
    np.testing.assert_allclose(sd.calib.intrinsics(), calib.intrinsics())
    np.testing.assert_allclose(sd.calib.cam2ego(), calib.cam2ego(), atol=1e-12)
    assert sd.calib.bev_grid == calib.bev_grid
    assert sd.calib.meta == {"generator": "test"}
    imgs = sd.load_images("000000")
    assert [im.shape for im in imgs] == [(20, 32, 3)] * 2
    gt = sd.load_gt("000001")
    ref = _gt(calib.bev_grid)
    np.testing.assert_array_equal(gt["masks"], ref["masks"])
    assert gt["depth"].dtype == np.float16


def test_png_pixels_round_trip_exactly(tmp_path):
    calib = _calib(1)
    img = np.random.default_rng(3).integers(0, 255, (20, 32, 3), dtype=np.uint8)
    write_calib(tmp_path / "calib.json", calib)
    write_frame(tmp_path, calib, "a", [img], ext=".png")
    np.testing.assert_array_equal(SceneDir(tmp_path).load_images("a")[0], img)


def test_gt_bytes_deterministic(tmp_path):
    grid = BevGrid(-4, 4, -4, 4, 0.5)
    calib = _calib()
    imgs = [np.zeros((20, 32, 3), np.uint8)] * 2
    write_frame(tmp_path / "a", calib, "f", imgs, gt=_gt(grid))
    write_frame(tmp_path / "b", calib, "f", imgs, gt=_gt(grid))
    assert (tmp_path / "a/gt/f.npz").read_bytes() == (tmp_path / "b/gt/f.npz").read_bytes()
    assert (tmp_path / "a/CAM_0/f.jpg").read_bytes() == (tmp_path / "b/CAM_0/f.jpg").read_bytes()


def test_missing_calib(tmp_path):
    (tmp_path / "s").mkdir()
    with pytest.raises(SceneFormatError, match=r"calib\.json: calibration file not found"):
        SceneDir(tmp_path / "s")


def test_missing_scene_dir(tmp_path):
    with pytest.raises(SceneFormatError, match="scene dir not found"):
        SceneDir(tmp_path / "nope")


def test_invalid_json(scene):
    (scene / "calib.json").write_text("{not json")
    with pytest.raises(SceneFormatError, match=r"calib\.json: not valid JSON"):
        SceneDir(scene)


def test_camera_folder_missing(scene):
    shutil.rmtree(scene / "CAM_1")
    with pytest.raises(SceneFormatError, match=r"CAM_1: camera folder listed in calib.json is missing"):
        SceneDir(scene)


def test_frame_missing_camera(scene):
    (scene / "CAM_1" / "000001.png").unlink()
    with pytest.raises(SceneFormatError, match=r"CAM_1/000001\.\*: frame 000001 has no CAM_1 image"):
        SceneDir(scene)
    sd = SceneDir(scene, strict=False)
    assert sd.incomplete == {"000001": ["CAM_1"]}
    assert len(sd.load_images("000000")) == 2
    with pytest.raises(SceneFormatError, match="frame 000001 has no CAM_1 image"):
        sd.load_images("000001")


def test_corrupt_image(scene):
    (scene / "CAM_0" / "000000.png").write_bytes(b"\x89PNG garbage, not an image")
    sd = SceneDir(scene)
    with pytest.raises(SceneFormatError, match=r"CAM_0/000000\.png: not a decodable image"):
        sd.load_images("000000")


def test_empty_image_file(scene):
    (scene / "CAM_0" / "000000.png").write_bytes(b"")
    with pytest.raises(SceneFormatError, match=r"000000\.png: not a decodable image"):
        SceneDir(scene).load_images("000000")


def test_image_size_mismatch(scene):
    import cv2

    cv2.imwrite(str(scene / "CAM_1" / "000001.png"), np.zeros((21, 32, 3), np.uint8))
    with pytest.raises(SceneFormatError, match=r"CAM_1/000001\.png: image is 32x21 but calib.json says 32x20"):
        SceneDir(scene).load_images("000001")


def test_two_images_for_one_camera(scene):
    shutil.copy(scene / "CAM_0" / "000000.png", scene / "CAM_0" / "000000.jpg")
    with pytest.raises(SceneFormatError, match="frame 000000 has two images for CAM_0"):
        SceneDir(scene)


@pytest.mark.parametrize(
    "value, message",
    [
        ([[30, 0, 16], [0, float("nan"), 10], [0, 0, 1]], "camera CAM_0 K contains non-finite values"),
        ([[0, 0, 16], [0, 0, 10], [0, 0, 1]], "camera CAM_0 K is singular"),
        ([[30, 0, 16], [0, 30, 10]], r"camera CAM_0 K has shape \[2, 3\], expected \[3, 3\]"),
        ([[30, 0, 16], [0, 30, 10], [0, 1, 1]], r"camera CAM_0 K last row must be \[0, 0, 1\]"),
    ],
)
def test_bad_intrinsics(scene, value, message):
    def edit(d):
        d["cameras"][0]["K"] = value

    path = _edit_calib(scene, edit)
    with pytest.raises(SceneFormatError, match=f"{path}: {message}"):
        read_calib(path)


def test_non_finite_k_in_json_text(scene):
    # json.dumps writes NaN/Infinity literals, which Python's reader accepts: they must still be refused.
    def edit(d):
        d["cameras"][1]["K"][0][0] = float("inf")

    _edit_calib(scene, edit)
    with pytest.raises(SceneFormatError, match="camera CAM_1 K contains non-finite values"):
        SceneDir(scene)


def test_quaternion_normalized_within_tolerance(scene):
    def edit(d):
        d["cameras"][0]["rotation"] = [v * (1 + 5e-4) for v in d["cameras"][0]["rotation"]]

    path = _edit_calib(scene, edit)
    cam = read_calib(path).cameras[0]
    assert abs(np.linalg.norm(cam.rotation) - 1) < 1e-12


def test_quaternion_rejected_beyond_tolerance(scene):
    def edit(d):
        d["cameras"][0]["rotation"] = [v * 1.01 for v in d["cameras"][0]["rotation"]]

    path = _edit_calib(scene, edit)
    with pytest.raises(SceneFormatError, match=r"camera CAM_0 rotation quaternion has norm 1\.010000; it must be unit"):
        read_calib(path)


def test_unknown_top_level_key(scene):
    path = _edit_calib(scene, lambda d: d.update(extrinsics=[]))
    with pytest.raises(SceneFormatError, match=f"{path}: unknown key 'extrinsics' in the top level"):
        read_calib(path)


def test_unknown_camera_key(scene):
    path = _edit_calib(scene, lambda d: d["cameras"][1].update(distortion=[0, 0]))
    with pytest.raises(SceneFormatError, match=r"unknown key 'distortion' in cameras\[1\]"):
        read_calib(path)


def test_missing_camera_key(scene):
    path = _edit_calib(scene, lambda d: d["cameras"][0].pop("translation"))
    with pytest.raises(SceneFormatError, match=r"cameras\[0\] lacks key 'translation'"):
        read_calib(path)


def test_duplicate_camera_names(scene):
    path = _edit_calib(scene, lambda d: d["cameras"][1].update(name="CAM_0"))
    with pytest.raises(SceneFormatError, match="duplicate camera names"):
        read_calib(path)


def test_bad_gt(scene):
    (scene / "gt" / "000000.npz").write_bytes(b"nonsense")
    with pytest.raises(SceneFormatError, match=r"gt/000000\.npz: not a readable \.npz"):
        SceneDir(scene).load_gt("000000")
    with pytest.raises(SceneFormatError, match="ground-truth file not found"):
        read_gt(scene / "gt" / "missing.npz")
