"""Every writer of scene dirs names frames with the one `frame_id` and writes through the one
`write_frame`: the synthetic world, the nuScenes adapter's ids and the nuScenes converter, whose
full-size images are copied byte for byte as `EncodedImage`s."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gaussianbev.runtime.fileio import encode_image
from gaussianbev.runtime.scene.scene_format import (
    Calib,
    Camera,
    EncodedImage,
    SceneDir,
    frame_id,
    write_calib,
    write_frame,
)

REPO = Path(__file__).resolve().parent.parent


def _calib(names=("CAM_A", "CAM_B"), w=8, h=6) -> Calib:
    k = np.array([[8.0, 0, w / 2], [0, 8.0, h / 2], [0, 0, 1]])
    return Calib([Camera(n, w, h, k, np.zeros(3), np.array([1.0, 0, 0, 0])) for n in names])


def test_frame_ids_are_spelled_once():
    assert [frame_id(i) for i in (0, 7, 123456)] == ["000000", "000007", "123456"]
    spelled = sorted(str(p.relative_to(REPO)) for root in ("gaussianbev", "runtime")
                     for p in (REPO / root).rglob("*.py") if re.search(r":06d\}", p.read_text()))
    assert spelled == ["runtime/scene/scene_format.py"]


def test_write_frame_copies_encoded_images_as_they_are(tmp_path):
    calib = _calib()
    png = encode_image(Path("x.png"), np.full((6, 8, 3), 200, np.uint8))
    write_calib(tmp_path / "calib.json", calib)
    write_frame(tmp_path, calib, frame_id(3), [EncodedImage(png, ".png"), EncodedImage(b"not decoded", ".jpg")])
    assert (tmp_path / "CAM_A" / "000003.png").read_bytes() == png
    assert (tmp_path / "CAM_B" / "000003.jpg").read_bytes() == b"not decoded"
    assert SceneDir(tmp_path, strict=False).image_path("000003", "CAM_A") == tmp_path / "CAM_A" / "000003.png"
    with pytest.raises(ValueError, match=r"^CAM_A: image extension '\.webp' is not one of \.jpg, \.jpeg, \.png$"):
        write_frame(tmp_path, calib, "000004", [EncodedImage(png, ".webp"), EncodedImage(png, ".png")])


class _FullSizeFrames:
    """A converter source at full size (image_scale 1): two cameras whose files are copied, one a .JPG
    and one without a known extension (named .jpg, as nuScenes' files are)."""

    scene_names = ["scene-0007"]
    image_scale = 1.0
    root, version = Path("/nonexistent"), "v1.0-fake"

    def __init__(self, src: Path):
        self._calib = _calib(("CAM_FRONT", "CAM_BACK"))
        img = np.zeros((6, 8, 3), np.uint8)
        self.files = []
        for i in range(2):
            a, b = src / f"front{i}.JPG", src / f"back{i}.raw"
            a.write_bytes(encode_image(Path("a.jpg"), img + i))
            b.write_bytes(encode_image(Path("b.png"), img + 10 * i))
            self.files.append([a, b])
        self.samples = [SimpleNamespace(cam_calib="same", token=f"tok{i}", index=i + 4) for i in range(2)]
        self.gt = {"depth": np.ones((2, 6, 8), np.float32)}

    def scene_indices(self, scene):
        return [0, 1]

    def calib(self, i):
        return self._calib

    def image_paths(self, i):
        return self.files[i]

    def load_images(self, i):
        raise AssertionError("a full-size conversion copies the files")

    def load_gt(self, i):
        return self.gt


def test_nuscenes_conversion_writes_through_the_scene_dir_writer(tmp_path, monkeypatch):
    from gaussianbev.data.nuscenes import convert

    (tmp_path / "src").mkdir()
    frames = _FullSizeFrames(tmp_path / "src")
    calls = []
    real = convert.write_frame
    monkeypatch.setattr(convert, "write_frame", lambda *a, **k: (calls.append(a[2]), real(*a, **k))[1])
    convert.convert_to_scene_dirs(frames, tmp_path / "out")
    assert calls == ["000004", "000005"]
    scene = SceneDir(tmp_path / "out" / "scene-0007")
    assert scene.frame_ids == ["000004", "000005"] and scene.calib.meta["samples"] == {"000004": "tok0",
                                                                                       "000005": "tok1"}
    for i, fid in enumerate(scene.frame_ids):
        front, back = scene.image_path(fid, "CAM_FRONT"), scene.image_path(fid, "CAM_BACK")
        assert (front.name, back.name) == (f"{fid}.jpg", f"{fid}.jpg")
        assert front.read_bytes() == frames.files[i][0].read_bytes()
        assert back.read_bytes() == frames.files[i][1].read_bytes()
        with np.load(scene.gt_path(fid)) as gt:
            np.testing.assert_array_equal(gt["depth"], frames.gt["depth"])
