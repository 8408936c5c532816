"""Rig augmentation: train on cameras turned, moved, refocused and dropped, so that a model
meets other rigs than the one its frames were recorded with. Off by default (the shipped recipe).

What each part does to a sample, and how exact it is:

- **turn** (yaw, pitch, roll per camera): exact. A pinhole camera turned about its centre sees the same
  rays, so its image is warped by the homography K dR K^-1 (`CameraTurn.warp`), its pose becomes
  R' = `camera_turn(R, ...)` (the convention of `synth.rig`: yaw about the ego up axis, pitch and roll
  about the camera's own axes), and its depth targets follow the ray (z' = z / (dR r')_z).
- **shift** (x, y, z per camera): the pose only. An image cannot follow a translation without being
  rendered again (parallax), so this teaches tolerance of a calibration that is a few centimetres off,
  not new viewpoints; depth targets and the ground truth stay those of the true camera.
- **focal / principal point**: exact, through the resize / crop plan (`data.draw_augment`): resizing
  scales f, moving the crop window moves (cx, cy), and K follows both.
- **camera dropout**: each sample draws a camera order and a count in [min, N]; `dataset.collate` keeps the
  first `count` cameras of every sample's own order, with the count of the batch's first sample (a
  batch is one tensor, so its samples need one camera count). The ground truth is left as it is: the
  BeV behind a dropped camera is still to be predicted, as on a rig without that camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .synth.rig import camera_turn

# Pixel convention: our K puts pixel centres at +0.5, cv2's warps at integers; S maps cv2 -> ours.
_CV2_TO_OURS = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
_OURS_TO_CV2 = np.linalg.inv(_CV2_TO_OURS)
PER_CAMERA_KEYS = ("images", "intrinsics", "cam2ego", "depth", "depth_object")  # what camera dropout slices


@dataclass(frozen=True)
class CameraTurn:
    """One camera turned about its centre: `delta` maps the new camera frame into the old (X_old = delta X_new)."""

    k: np.ndarray  # (3, 3) the source image's K (unchanged by a turn)
    delta: np.ndarray  # (3, 3)

    @classmethod
    def of(cls, k: np.ndarray, rot: np.ndarray, yaw_deg: float, pitch_deg: float, roll_deg: float) -> CameraTurn:
        rot = np.asarray(rot, np.float64)
        return cls(np.asarray(k, np.float64), rot.T @ camera_turn(rot, yaw_deg, pitch_deg, roll_deg))

    def rotation(self, rot: np.ndarray) -> np.ndarray:
        """The turned camera's cam2ego rotation."""
        return np.asarray(rot, np.float64) @ self.delta

    @property
    def homography(self) -> np.ndarray:
        """New-image pixel -> old-image pixel (continuous coordinates, homogeneous)."""
        return self.k @ self.delta @ np.linalg.inv(self.k)

    def warp(self, image: np.ndarray) -> np.ndarray:
        """The image the turned camera sees (bilinear; black where the old image has no pixel)."""
        h, w = image.shape[:2]
        m = _OURS_TO_CV2 @ self.homography @ _CV2_TO_OURS
        return cv2.warpPerspective(image, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def to_old(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Old-image pixel (u, v) seen along each new pixel's ray, and the factor new depth / old depth
        (NaN where the ray points behind the old camera)."""
        rays = np.linalg.solve(self.k, np.stack([np.ravel(u), np.ravel(v), np.ones(np.size(u))]))
        old = self.delta @ rays  # old-camera direction of the new ray (new camera z = 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(old[2] > 1e-9, old[2], np.nan)
            px = self.k @ (old / z)
        shape = np.shape(u)
        return px[0].reshape(shape), px[1].reshape(shape), (1.0 / z).reshape(shape)

    def from_old(self, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """New-image pixel and new depth of old-image pixels at their old depth (depth <= 0 where behind)."""
        pts = np.linalg.solve(self.k, np.stack([u, v, np.ones_like(u)])) * depth  # old camera frame
        new = self.delta.T @ pts
        with np.errstate(divide="ignore", invalid="ignore"):
            px = self.k @ (new / new[2])
        return px[0], px[1], new[2]


def jittered_poses(cameras, turns_deg: np.ndarray | None, shifts_m: np.ndarray | None):
    """Per camera its `CameraTurn` (None when not turned), the true cam2ego (turned) and the one the model is
    told (turned and shifted): (turns, true (N, 4, 4), told (N, 4, 4))."""
    true = np.stack([c.cam2ego for c in cameras])
    turns = [None] * len(cameras)
    if turns_deg is not None:
        for n, cam in enumerate(cameras):
            turns[n] = CameraTurn.of(cam.K, cam.rotation_matrix, *turns_deg[n])
            true[n, :3, :3] = turns[n].rotation(cam.rotation_matrix)
    told = true.copy()
    if shifts_m is not None:
        told[:, :3, 3] += shifts_m
    return turns, true, told


def drop_cameras(samples: list[dict]) -> list[dict]:
    """Camera dropout at collate time: every sample keeps `count` of its cameras (its own random order,
    kept in rig order), `count` being the batch's first sample's; the order / count keys are removed."""
    if "camera_order" not in samples[0]:
        return samples
    count = int(samples[0]["camera_count"])
    out = []
    for s in samples:
        keep = np.sort(s["camera_order"][:count])
        kept = {k: v for k, v in s.items() if k not in ("camera_order", "camera_count")}
        kept.update({k: s[k][keep] for k in PER_CAMERA_KEYS if k in s})
        out.append(kept)
    return out
