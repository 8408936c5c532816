"""Camera rigs the synthetic world renders with: the default nuScenes-like six, or any `Rig`.

Why nuScenes-like by default: a model trained on this world should meet the same viewing geometry
(mount heights, yaws, fields of view) it would meet on real data. Why any rig: what a model does on
cameras it was not trained on can only be measured on frames rendered exactly for them (docs/rigs.md).
Image size is a parameter; K follows the pixel convention of docs/architecture.md (pixel j spans
[j, j+1), so cx = W / 2 is centred). Named presets live in `rig_presets.py`, rig files in `rig_file.py`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np

from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.geometry.transforms import camera_rotation, matrix_to_quat, quat_to_matrix
from gaussianbev.runtime.scene.scene_format import Camera


@dataclass(frozen=True)
class CameraSpec:
    name: str
    translation: tuple[float, float, float]  # ego frame, metres
    yaw_deg: float  # azimuth of the optical axis, left positive
    hfov_deg: float  # horizontal field of view
    pitch_deg: float = 2.0  # downward tilt
    roll_deg: float = 0.0  # about the optical axis, positive turns the camera's right side down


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
    rot = rotation_ypr(spec.yaw_deg, spec.pitch_deg, spec.roll_deg)
    return Camera(
        name=spec.name,
        width=int(width),
        height=int(height),
        K=k,
        translation=np.array(spec.translation, dtype=np.float64),
        rotation=matrix_to_quat(rot),
    )


def rotation_ypr(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """cam2ego rotation of a camera at azimuth `yaw` (left positive), tilted down by `pitch`, rolled by `roll`
    about its optical axis (positive turns its right side down), all in degrees."""
    rot = camera_rotation(np.radians(yaw_deg), np.radians(pitch_deg))
    if roll_deg == 0:  # no product with the identity: the default rig's quaternions stay bit for bit
        return rot
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    return rot @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # camera frame: x right, y down, z forward


def make_rig(width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, specs=RIG) -> list[Camera]:
    if width < 16 or height < 16:
        raise ValueError(f"image size {width}x{height} is too small (at least 16x16)")
    return [make_camera(s, width, height) for s in specs]


MIN_IMAGE_SIDE = 16
JITTER_SHIFT_M = 0.10  # what re-mounting, or another car of the same model, does to a camera
JITTER_ROT_DEG = 3.0
_COVERAGE_SAMPLES = 33  # rays per image side for the "does it see the grid" check
_COVERAGE_FAR = 1000.0  # metres: ground beyond this is sky to the renderer (renderer.FAR)


@dataclass(frozen=True, eq=False)
class Rig:
    """A named camera rig: the calib.json cameras (in order) the renderer casts rays from.

    `source` says where it came from (a rig file, a preset) so that every complaint about it names it.
    """

    name: str
    cameras: tuple[Camera, ...]
    source: str = ""

    @classmethod
    def of(cls, name: str, cameras, source: str = "") -> Rig:
        return cls(name, tuple(cameras), source or f"rig {name}")

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) shared by all cameras (`check` refuses a rig that mixes sizes)."""
        return self.cameras[0].width, self.cameras[0].height

    def key(self) -> str:
        """The geometry as text: equal keys render equal frames (the renderer cache's key)."""
        return json.dumps([c.to_dict() for c in self.cameras])

    def jittered(self, seed: int, shift_m: float = JITTER_SHIFT_M, rot_deg: float = JITTER_ROT_DEG) -> Rig:
        """Every camera moved by up to +-shift_m along x, y, z and turned by up to +-rot_deg in yaw, pitch and
        roll (uniform, independent), reproducibly from `seed`; K and image sizes unchanged."""
        rng = np.random.default_rng([int(seed), 0x416])
        cams = []
        for cam in self.cameras:
            shift = rng.uniform(-shift_m, shift_m, 3)
            yaw, pitch, roll = rng.uniform(-rot_deg, rot_deg, 3)
            rot = camera_turn(cam.rotation_matrix, yaw, pitch, roll)
            cams.append(replace(cam, translation=np.asarray(cam.translation, np.float64) + shift,
                                rotation=matrix_to_quat(rot)))
        return Rig(f"{self.name}+jitter{int(seed)}", tuple(cams), f"{self.source} jittered (seed {int(seed)})")

    def check(self, grid: BevGrid) -> None:
        """UserError naming the rig's source: duplicated names, mixed or tiny image sizes, a camera at or
        below the ground, a camera that sees no ground inside `grid`."""
        if not self.cameras:
            raise UserError(f"{self.source}: the rig has no cameras")
        names = self.names
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise UserError(f"{self.source}: camera name {dup[0]} is used twice (names must be unique)")
        sizes = sorted({(c.width, c.height) for c in self.cameras})
        if len(sizes) > 1:
            raise UserError(f"{self.source}: cameras have different image sizes "
                            f"{', '.join(f'{w}x{h}' for w, h in sizes)}; "
                            f"a scene dir's depth ground truth is one (N, h, w) array, so a rig has one size")
        w, h = sizes[0]
        if w < MIN_IMAGE_SIDE or h < MIN_IMAGE_SIDE:
            raise UserError(f"{self.source}: image size {w}x{h} is too small "
                            f"(at least {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE})")
        for cam in self.cameras:
            if not cam.translation[2] > 0:
                raise UserError(f"{self.source}: camera {cam.name} is at height {cam.translation[2]:g} m, "
                                f"at or below the ground plane (z = 0)")
            if not sees_grid(cam, grid):
                raise UserError(f"{self.source}: camera {cam.name} sees no ground inside the BeV grid "
                                f"(x in [{grid.x_min:g}, {grid.x_max:g}] m, y in [{grid.y_min:g}, {grid.y_max:g}] m): "
                                f"it looks above the horizon or away from the grid")


def camera_turn(rot: np.ndarray, yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """A cam2ego rotation turned by small angles: yaw about the ego up axis, then pitch (down positive) about
    the camera's own x axis and roll about its optical axis (right side down positive)."""
    c, s = np.cos(np.radians(pitch_deg)), np.sin(np.radians(pitch_deg))
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])  # +pitch: the optical axis turns to +y (down)
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    roll = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # about ego z
    return yaw @ np.asarray(rot, np.float64) @ pitch @ roll


def sees_grid(cam: Camera, grid: BevGrid) -> bool:
    """Whether any of a lattice of the camera's pixel rays meets the ground (z = 0) inside the grid."""
    u = np.linspace(0.0, cam.width, _COVERAGE_SAMPLES)
    v = np.linspace(0.0, cam.height, _COVERAGE_SAMPLES)
    uu, vv = np.meshgrid(u, v)
    rays = np.linalg.solve(np.asarray(cam.K, np.float64), np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)]))
    d = cam.rotation_matrix @ rays  # ego-frame directions, camera-z component 1
    o = np.asarray(cam.translation, np.float64)
    down = d[2] < 0
    t = -o[2] / d[2, down]
    x, y = o[0] + t * d[0, down], o[1] + t * d[1, down]
    near = t * np.linalg.norm(d[:, down], axis=0) < _COVERAGE_FAR
    inside = (x >= grid.x_min) & (x <= grid.x_max) & (y >= grid.y_min) & (y <= grid.y_max)
    return bool(np.any(near & inside & (t > 0)))


def default_rig(width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> Rig:
    """nuscenes6: the six cameras of `RIG` at this image size (what `gbev synth` renders without --rig)."""
    return Rig.of("nuscenes6", make_rig(width, height), "rig nuscenes6")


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
