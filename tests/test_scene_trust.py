"""Scene dirs: image sizes are checked from the header before decoding; dropped cameras are warned about."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from gaussianbev.runtime.errors import GbevWarning
from gaussianbev.runtime.scene.image_header import image_size
from gaussianbev.runtime.scene.scene_format import SceneDir, SceneFormatError, read_calib, write_calib


@pytest.mark.parametrize("ext,params", [(".jpg", []), (".jpg", [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]), (".png", [])])
@pytest.mark.parametrize("wh", [(1, 1), (96, 54), (1600, 900)])
def test_image_size_reads_the_header(ext, params, wh):
    ok, buf = cv2.imencode(ext, np.zeros((wh[1], wh[0], 3), np.uint8), params)
    assert image_size(buf.tobytes()) == wh


@pytest.mark.parametrize("data", [b"", b"garbage", b"\xff\xd8 not a jpeg", b"\x89PNG\r\n\x1a\n", b"BM\x00\x00"])
def test_image_size_of_other_bytes_is_unknown(data):
    assert image_size(data) is None


def test_a_huge_jpeg_is_refused_without_decoding(tmp_path, write_scene, monkeypatch):
    write_scene(tmp_path, 1, ext=".jpg")
    path = tmp_path / "CAM_FRONT" / "000000.jpg"
    # a valid JPEG header claiming 20000x20000 (SOF0), as a huge photo dropped into the rig would have
    sof = b"\xff\xc0\x00\x11\x08" + (20000).to_bytes(2, "big") * 2 + b"\x03" + b"\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    path.write_bytes(b"\xff\xd8" + sof + b"\xff\xd9")
    scene = SceneDir(tmp_path)
    import gaussianbev.runtime.scene.scene_format as sf

    def no_decode(*a, **k):
        raise AssertionError("decoded")

    monkeypatch.setattr(sf, "decode_image", no_decode)
    cam = next(c for c in scene.cameras if c.name == "CAM_FRONT")
    with pytest.raises(SceneFormatError, match=r"000000\.jpg: image is 20000x20000 but calib\.json says 96x54"):
        scene.load_image("000000", cam)


def test_a_camera_folder_the_calibration_drops_is_warned_about(tmp_path, write_scene):
    write_scene(tmp_path, 2)
    calib = read_calib(tmp_path / "calib.json")
    calib.cameras = [c for c in calib.cameras if c.name != "CAM_BACK"]
    write_calib(tmp_path / "calib.json", calib)
    with pytest.warns(GbevWarning, match=r"CAM_BACK: folder of images that .*calib\.json does not list as a camera"):
        scene = SceneDir(tmp_path)
    assert "CAM_BACK" not in scene.calib.names and len(scene.frame_ids) == 2
    (tmp_path / "notes").mkdir()  # a folder without images is nobody's camera
    (tmp_path / "notes" / "readme.txt").write_text("x")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        SceneDir(tmp_path)
    assert [str(w.message) for w in seen if "notes" in str(w.message)] == []


def test_cli_prints_a_warning_as_one_line(tmp_path, write_scene, exported, run_cli):
    write_scene(tmp_path / "s", 1)
    calib = read_calib(tmp_path / "s" / "calib.json")
    calib.cameras = [c for c in calib.cameras if c.name != "CAM_BACK"]
    write_calib(tmp_path / "s" / "calib.json", calib)
    code, _, err = run_cli(["infer", "--scene-dir", tmp_path / "s", "--out", tmp_path / "o", "--model",
                            exported.model_dir, "--splat", "numpy"])
    lines = [ln for ln in err.splitlines() if "CAM_BACK" in ln]
    assert lines and lines[0].startswith("warning: ") and "Traceback" not in err
