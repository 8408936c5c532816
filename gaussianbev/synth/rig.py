"""The synthetic camera rig: six pinhole cameras laid out like nuScenes' (positions from its calibration).

Why nuScenes-like: a model trained on this world should meet the same viewing geometry (mount
heights, yaws, fields of view) it would meet on real data. Image size is a parameter; K follows the
pixel convention of docs/architecture.md (pixel j spans [j, j+1), so cx = W / 2 is centred).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaussianbev.runtime.geometry.transforms import camera_rotation, matrix_to_quat, quat_to_matrix
from gaussianbev.runtime.scene.scene_format import Camera


@dataclass(frozen=True)
class CameraSpec:
    name: str
    translation: tuple[float, float, float]  # ego frame, metres
    yaw_deg: float  # azimuth of the optical axis, left positive
    hfov_deg: float  # horizontal field of view
    pitch_deg: float = 2.0  # downward tilt


# Rig order (= calib.json camera order). Positions rounded from nuScenes' calibrated_sensor records.
RIG: tuple[CameraSpec, ...] = (
    CameraSpec("CAM_FRONT", (1.70, 0.00, 1.51), 0.0, 65.0, 1.0),
    CameraSpec("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -55.0, 68.0),
    CameraSpec("CAM_BACK_RIGHT", (1.04, -0.48, 1.56), -110.0, 68.0),
    CameraSpec("CAM_BACK", (0.03, 0.00, 1.57), 180.0, 110.0),
    CameraSpec("CAM_BACK_LEFT", (1.04, 0.48, 1.56), 110.0, 68.0),
    CameraSpec("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0, 68.0),
)
CAMERA_NAMES = tuple(s.name for s in RIG)
DEFAULT_WIDTH, DEFAULT_HEIGHT = 400, 225  # a quarter of nuScenes' 1600x900


def make_camera(spec: CameraSpec, width: int, height: int) -> Camera:
    """A Camera with square pixels whose focal length gives the spec's horizontal field of view."""
    f = (width / 2.0) / np.tan(np.radians(spec.hfov_deg) / 2.0)
    k = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    rot = camera_rotation(np.radians(spec.yaw_deg), np.radians(spec.pitch_deg))
    return Camera(
        name=spec.name,
        width=int(width),
        height=int(height),
        K=k,
        translation=np.array(spec.translation, dtype=np.float64),
        rotation=matrix_to_quat(rot),
    )


def make_rig(width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, specs=RIG) -> list[Camera]:
    if width < 16 or height < 16:
        raise ValueError(f"image size {width}x{height} is too small (at least 16x16)")
    return [make_camera(s, width, height) for s in specs]


@dataclass
class CameraRays:
    """Per-pixel rays of one camera in the ego frame, scaled so the camera-z component is 1.

    With that scaling the ray parameter t of any hit *is* the depth along the camera z axis, which
    is what the depth maps store and what the z-buffer compares.
    """

    origin: np.ndarray  # (3,) float64
    dirs: np.ndarray  # (h, w, 3) float32

    @classmethod
    def of(cls, cam: Camera) -> CameraRays:
        jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        k = np.asarray(cam.K, dtype=np.float64)
        xc = (jj - k[0, 2] - k[0, 1] * (ii - k[1, 2]) / k[1, 1]) / k[0, 0]
        yc = (ii - k[1, 2]) / k[1, 1]
        r = quat_to_matrix(cam.rotation)
        # d_ego = R [xc, yc, 1], written out so no BLAS call can change the bits between runs.
        d = np.stack([r[a, 0] * xc + r[a, 1] * yc + r[a, 2] for a in range(3)], axis=-1)
        return cls(origin=np.asarray(cam.translation, dtype=np.float64), dirs=d.astype(np.float32))
