"""Run a gaussianbev model.onnx with ONNX Runtime alone: no gaussianbev import, no torch.

What a C++ or other-language integration has to reproduce, written out in ~100 lines: read a scene
dir (calib.json + one image per camera), apply the preprocessing the model dir's manifest.json
documents (`input`: resize to cover, crop at crop_y or with the principal point on principal_row, RGB,
ImageNet mean / std; K adjusted to match), build cam2ego from each camera's translation and (w, x, y, z)
quaternion, run model.onnx, and write the class probabilities (sigmoid of `seg`).

    python examples/ort_python/run_model.py MODEL_DIR_OR_MODEL_ONNX SCENE_DIR FRAME_ID OUT.npz

A model.onnx on its own works too: it carries the same preprocessing rule in its metadata
(`gaussianbev.input`). Requires numpy, opencv-python and onnxruntime.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

USAGE = "usage: python examples/ort_python/run_model.py MODEL_DIR_OR_MODEL_ONNX SCENE_DIR FRAME_ID OUT.npz"


def load_rule(model: Path) -> tuple[Path, dict]:
    """(model.onnx, the input rule): from a model dir's manifest.json, or from model.onnx's own metadata."""
    if model.is_dir():
        return model / "model.onnx", json.loads((model / "manifest.json").read_text())["input"]
    meta = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"]).get_modelmeta()
    return model, json.loads(meta.custom_metadata_map["gaussianbev.input"])


def plan(src_w: int, src_h: int, cy: float, rule: dict) -> tuple[int, int, int, int]:
    """Resize to cover the network input, then crop at (crop_x, crop_y): (resized w, h, left, top). With
    `principal_row` in the rule, the crop's top instead puts the principal point (row cy) on that row."""
    out_h, out_w = rule["height"], rule["width"]
    scale = max(out_h / src_h, out_w / src_w)
    rw, rh = max(1, int(round(src_w * scale))), max(1, int(round(src_h * scale)))
    top = int(round((rh - out_h) * rule["crop_y"]))
    if rule.get("principal_row") is not None:  # rounded half up, inside the resized image
        top = min(max(math.floor(cy * rh / src_h - rule["principal_row"] + 0.5), 0), max(rh - out_h, 0))
    return rw, rh, int(round((rw - out_w) * rule["crop_x"])), top


def preprocess(image_bgr: np.ndarray, k: np.ndarray, rule: dict) -> tuple[np.ndarray, np.ndarray]:
    """(3, H, W) float32 network input and its 3x3 K (pixel j spans [j, j+1), so K scales with the size)."""
    h, w = image_bgr.shape[:2]
    rw, rh, left, top = plan(w, h, float(k[1][2]), rule)
    img = cv2.resize(image_bgr, (rw, rh), interpolation=cv2.INTER_LINEAR) if (rw, rh) != (w, h) else image_bgr
    out = np.zeros((rule["height"], rule["width"], 3), np.uint8)
    x0, y0, x1, y1 = max(left, 0), max(top, 0), min(left + rule["width"], rw), min(top + rule["height"], rh)
    out[y0 - top:y1 - top, x0 - left:x1 - left] = img[y0:y1, x0:x1]
    rgb = out[:, :, ::-1].astype(np.float32) * (1.0 / 255.0)
    rgb = (rgb - np.float32(rule["mean"])) / np.float32(rule["std"])
    k = np.array(k, np.float64)
    k[0] *= rw / w
    k[1] *= rh / h
    k[0, 2] -= left
    k[1, 2] -= top
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), np.float32), k


def cam2ego(translation, quaternion) -> np.ndarray:
    """4x4 camera-to-ego pose from a translation and a (w, x, y, z) quaternion (normalised)."""
    w, x, y, z = np.asarray(quaternion, np.float64) / np.linalg.norm(quaternion)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, translation
    return t


def frame_inputs(scene: Path, frame_id: str, rule: dict) -> dict[str, np.ndarray]:
    """images (N, 3, H, W), K (N, 3, 3), cam2ego (N, 4, 4) float32 of one frame, in calib.json's camera order."""
    calib = json.loads((scene / "calib.json").read_text())
    images, ks, poses = [], [], []
    for cam in calib["cameras"]:
        path = next(p for p in (scene / cam["name"]).glob(f"{frame_id}.*")
                    if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        x, k = preprocess(cv2.imread(str(path), cv2.IMREAD_COLOR), cam["K"], rule)
        images.append(x)
        ks.append(k)
        poses.append(cam2ego(cam["translation"], cam["rotation"]))
    return {"images": np.stack(images), "K": np.stack(ks).astype(np.float32),
            "cam2ego": np.stack(poses).astype(np.float32)}


def main(argv: list[str]) -> int:
    if len(argv) != 4:
        print(USAGE, file=sys.stderr)
        return 2
    model, scene, frame_id, out = Path(argv[0]), Path(argv[1]), argv[2], Path(argv[3])
    onnx_path, rule = load_rule(model)
    feeds = frame_inputs(scene, frame_id, rule)
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    seg, center, offset = session.run(["seg", "center", "offset"], feeds)
    probs = 1.0 / (1.0 + np.exp(-seg[0].astype(np.float64)))
    np.savez(out, probs=probs.astype(np.float32), seg=seg[0], center=center[0], offset=offset[0])
    print(f"{out}: probs {probs.shape} (vehicle, pedestrian, drivable_area, lane_boundary)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
