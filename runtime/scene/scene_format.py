"""The scene-dir format: one camera rig's frames, its calibration and optional ground truth.

See docs/scene-format.md. Everything a user can get wrong is checked here and reported as a
SceneFormatError whose message names the offending file, so the CLI can print one line.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import UserError, warn
from ..fileio import atomic_write_bytes, read_json, write_image, write_npz
from ..geometry.bev_grid import BevGrid
from ..geometry.transforms import pose_matrix, quat_to_matrix
from .image_header import image_kind, image_size

FORMAT_TAG = "gaussianbev-scene/1"
EGO_FRAME = "x forward, y left, z up; origin on the ground plane under the rear axle"
PIXEL_CONVENTION = "pixel (i, j) spans [j, j+1) x [i, i+1); K maps onto these continuous coordinates"
IMAGE_EXTS = (".jpg", ".jpeg", ".png")
QUAT_TOLERANCE = 1e-3
# What a camera's numbers can mean (finite float64 values beyond these overflowed the runtime's float32 cast):
MAX_PIXELS = 1e6  # |K| entries: focal lengths and principal points, in pixels
MAX_TRANSLATION_M = 1000.0  # |translation| per axis: a camera mounted on the vehicle, in metres
MAX_IMAGE_SIDE = 1 << 20  # OpenCV's default limit on a decodable image's width and height
_TOP_KEYS = {"format", "ego_frame", "pixel_convention", "bev_grid", "cameras", "meta"}
_CAM_KEYS = {"name", "width", "height", "K", "translation", "rotation"}
_GRID_KEYS = {"x_min", "x_max", "y_min", "y_max", "resolution"}
_FRAME_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")

# Ground-truth arrays of gt/<frame_id>.npz (docs/scene-format.md); shapes use the BeV grid (H, W),
# the camera count N, image size (h, w) and the object count K.
GT_KEYS = {
    "masks": "(4, H, W) uint8 vehicle, pedestrian, drivable_area, lane_boundary",
    "visibility": "(H, W) uint8 nuScenes visibility token 1..4 of the object covering the cell, 0 none",
    "instance": "(H, W) int32 object index + 1 covering the cell, 0 none",
    "center": "(H, W) float32 instance-centre heatmap in [0, 1]",
    "offset": "(2, H, W) float32 (row, column) offset in cells from the cell to its instance centre",
    "depth": "(N, h, w) float16 metres along the camera z axis, 0 where unknown",
    "obj_class": "(K,) int8 0 = vehicle, 1 = pedestrian",
    "obj_box": "(K, 7) float32 x, y, z (bottom centre), length, width, height, yaw in the ego frame",
    "obj_visibility": "(K,) float32 visible fraction of the object's surface pixels",
    "obj_vis_token": "(K,) uint8 nuScenes visibility token 1..4",
    "grid": "(5,) float64 x_min, x_max, y_min, y_max, resolution",
}


class SceneFormatError(UserError, ValueError):
    """A scene dir, calibration or image a user supplied is not usable; the message names the file."""


@dataclass
class Camera:
    name: str
    width: int
    height: int
    K: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray  # (w, x, y, z), unit

    @property
    def cam2ego(self) -> np.ndarray:
        return pose_matrix(self.translation, self.rotation)

    @property
    def rotation_matrix(self) -> np.ndarray:
        return quat_to_matrix(self.rotation)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "width": int(self.width),
            "height": int(self.height),
            "K": np.asarray(self.K, dtype=float).tolist(),
            "translation": np.asarray(self.translation, dtype=float).tolist(),
            "rotation": np.asarray(self.rotation, dtype=float).tolist(),
        }


@dataclass
class Calib:
    cameras: list[Camera]
    bev_grid: BevGrid | None = None
    meta: dict = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def intrinsics(self) -> np.ndarray:
        return np.stack([c.K for c in self.cameras]).astype(np.float64)

    def cam2ego(self) -> np.ndarray:
        return np.stack([c.cam2ego for c in self.cameras])

    def to_dict(self) -> dict:
        d = {
            "format": FORMAT_TAG,
            "ego_frame": EGO_FRAME,
            "pixel_convention": PIXEL_CONVENTION,
            "cameras": [c.to_dict() for c in self.cameras],
        }
        if self.bev_grid is not None:
            d["bev_grid"] = self.bev_grid.to_dict()
        if self.meta:
            d["meta"] = self.meta
        return d


def _show(value, limit: int = 60) -> str:
    """repr of a user's value for a one-line message, shortened (a list may be huge or nest deeply)."""
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # an int over Python's 4300-digit str limit; deep nesting
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_keys(d: dict, allowed: set[str], where: str, path: Path) -> None:
    unknown = sorted((k for k in d if k not in allowed), key=str)
    if unknown:
        raise SceneFormatError(
            f"{path}: unknown key {_show(str(unknown[0]))} in {where} (allowed: {', '.join(sorted(allowed))})"
        )


def _nested_shape(value, max_depth: int) -> tuple[int, ...] | None:
    """Shape of `value` as a regular nest of lists (at most `max_depth` deep) of JSON numbers, else None.

    Breadth-first, so a deeply nested or huge value costs no recursion; booleans and strings are not numbers.
    """
    shape: list[int] = []
    level = [value]
    while level and all(isinstance(v, list) for v in level):
        lengths = {len(v) for v in level}
        if len(lengths) != 1 or len(shape) == max_depth:
            return None
        shape.append(lengths.pop())
        level = [x for v in level for x in v]
    return tuple(shape) if all(_is_number(v) for v in level) else None


def _matrix(value, shape: tuple[int, ...], what: str, path: Path) -> np.ndarray:
    got = _nested_shape(value, len(shape) + 1)
    if got is None:
        raise SceneFormatError(f"{path}: {what} must be a {list(shape)} list of numbers, got {_show(value)}")
    if got != shape:
        raise SceneFormatError(f"{path}: {what} has shape {list(got)}, expected {list(shape)}")
    try:
        arr = np.array(value, dtype=np.float64)
    except OverflowError:  # an integer literal beyond float64
        raise SceneFormatError(f"{path}: {what} has a number beyond the float64 range") from None
    if not np.all(np.isfinite(arr)):
        raise SceneFormatError(f"{path}: {what} contains non-finite values")
    return arr


def parse_camera(d: dict, path: Path, index: int) -> Camera:
    if not isinstance(d, dict):
        raise SceneFormatError(f"{path}: cameras[{index}] is not an object")
    where = f"cameras[{index}]"
    _check_keys(d, _CAM_KEYS, where, path)
    missing = sorted(_CAM_KEYS - set(d))
    if missing:
        raise SceneFormatError(f"{path}: {where} lacks key '{missing[0]}'")
    name = d["name"]
    if not isinstance(name, str) or not _FRAME_ID.fullmatch(name):  # match: `$` passes a trailing newline
        raise SceneFormatError(f"{path}: {where} has an invalid camera name {_show(name)}")
    where = f"camera {name}"
    w, h = d["width"], d["height"]
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= MAX_IMAGE_SIDE for v in (w, h)):
        raise SceneFormatError(
            f"{path}: {where} width/height must be integers in 1..{MAX_IMAGE_SIDE}, got {_show(w)}x{_show(h)}"
        )
    k = _matrix(d["K"], (3, 3), f"{where} K", path)
    big = np.abs(k[:2]).max()
    if big > MAX_PIXELS:  # 1e300 passed here, then overflowed the float32 cast: the camera saw nothing
        raise SceneFormatError(f"{path}: {where} K has an entry of {big:.3g} px; focal lengths and principal "
                               f"points are under {MAX_PIXELS:.0e} px")
    with np.errstate(all="ignore"):  # entries near the float64 limit overflow the determinant: not a warning
        det = np.linalg.det(k)
    if not abs(det) >= 1e-9 or k[0, 0] <= 0 or k[1, 1] <= 0:  # `not >=`: a NaN determinant is refused too
        raise SceneFormatError(f"{path}: {where} K is singular or has non-positive focal lengths")
    if not np.allclose(k[2], [0.0, 0.0, 1.0]):
        raise SceneFormatError(f"{path}: {where} K last row must be [0, 0, 1], got {k[2].tolist()}")
    t = _matrix(d["translation"], (3,), f"{where} translation", path)
    if np.abs(t).max() > MAX_TRANSLATION_M:
        raise SceneFormatError(f"{path}: {where} translation {_show(d['translation'])} m is more than "
                               f"{MAX_TRANSLATION_M:g} m from the ego origin (a camera on the vehicle)")
    q = _matrix(d["rotation"], (4,), f"{where} rotation", path)
    with np.errstate(all="ignore"):
        norm = float(np.linalg.norm(q))
    if not abs(norm - 1.0) <= QUAT_TOLERANCE:
        raise SceneFormatError(
            f"{path}: {where} rotation quaternion has norm {norm:.6f}; it must be unit (within {QUAT_TOLERANCE})"
        )
    return Camera(name=name, width=w, height=h, K=k, translation=t, rotation=q / norm)


def _parse_grid(g, path: Path) -> BevGrid:
    if not isinstance(g, dict):
        raise SceneFormatError(f"{path}: bev_grid must be an object")
    _check_keys(g, _GRID_KEYS, "bev_grid", path)
    values = {}
    for key in ("x_min", "x_max", "y_min", "y_max", "resolution"):
        if key not in g:
            raise SceneFormatError(f"{path}: bev_grid lacks key '{key}'")
        v = g[key]
        if not _is_number(v):
            raise SceneFormatError(f"{path}: bev_grid {key} must be a number, got {_show(v)}")
        try:
            values[key] = float(v)
        except OverflowError:
            raise SceneFormatError(f"{path}: bev_grid {key} has a number beyond the float64 range") from None
        if not math.isfinite(values[key]):
            raise SceneFormatError(f"{path}: bev_grid {key} is not finite")
    try:
        grid = BevGrid(**values)
    except ValueError as e:
        raise SceneFormatError(f"{path}: bad bev_grid: {e}") from None
    except OverflowError:  # extent / resolution overflows to infinity
        raise SceneFormatError(
            f"{path}: bev_grid covers too many cells ({values['x_max'] - values['x_min']} m x "
            f"{values['y_max'] - values['y_min']} m at {values['resolution']} m)"
        ) from None
    if grid.height < 1 or grid.width < 1:  # BevGrid takes an extent far below the resolution as 0 steps
        raise SceneFormatError(
            f"{path}: bev_grid has {grid.height}x{grid.width} cells; each extent must be at least the resolution"
        )
    return grid


def parse_calib(d: dict, path: Path) -> Calib:
    if not isinstance(d, dict):
        raise SceneFormatError(f"{path}: top level must be a JSON object")
    _check_keys(d, _TOP_KEYS, "the top level", path)
    if d.get("format", FORMAT_TAG) != FORMAT_TAG:
        raise SceneFormatError(f"{path}: format {_show(d.get('format'))} is not {FORMAT_TAG!r}")
    cams = d.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise SceneFormatError(f"{path}: 'cameras' must be a non-empty list")
    cameras = [parse_camera(c, path, i) for i, c in enumerate(cams)]
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise SceneFormatError(f"{path}: duplicate camera names in {names}")
    grid = _parse_grid(d["bev_grid"], path) if "bev_grid" in d else None
    meta = d.get("meta", {})
    if not isinstance(meta, dict):
        raise SceneFormatError(f"{path}: meta must be an object")
    return Calib(cameras=cameras, bev_grid=grid, meta=meta)


def read_calib(path: str | os.PathLike) -> Calib:
    path = Path(path)
    if not path.is_file():
        raise SceneFormatError(f"{path}: calibration file not found")
    return parse_calib(read_json(path, SceneFormatError), path)


def write_calib(path: str | os.PathLike, calib: Calib) -> None:
    atomic_write_bytes(path, (json.dumps(calib.to_dict(), indent=2) + "\n").encode())


def decode_image(path: Path, data: bytes | None = None) -> np.ndarray:
    """Decode a BGR uint8 image, raising SceneFormatError on unreadable or corrupt files."""
    try:
        raw = path.read_bytes() if data is None else data
    except OSError as e:
        raise SceneFormatError(f"{path}: cannot read image ({e.strerror})") from None
    img = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_COLOR) if raw else None
    if img is None:
        raise SceneFormatError(f"{path}: not a decodable image (corrupt or unsupported)")
    return img


class SceneDir:
    """A scene dir on disk: calibration, per-camera image folders, optional gt/."""

    def __init__(self, root: str | os.PathLike, strict: bool = True):
        self.root = Path(root)
        if not self.root.is_dir():
            raise SceneFormatError(f"{self.root}: scene dir not found")
        try:  # hashed before it is parsed: a file edited in between gives a digest that no longer matches
            self.calib_sha256 = hashlib.sha256((self.root / "calib.json").read_bytes()).hexdigest()
        except OSError:
            self.calib_sha256 = ""  # read_calib names the problem
        self.calib = read_calib(self.root / "calib.json")
        self._files: dict[str, dict[str, Path]] = {}
        for cam in self.calib.cameras:
            folder = self.root / cam.name
            if not folder.is_dir():
                raise SceneFormatError(f"{folder}: camera folder listed in calib.json is missing")
            for p in sorted(folder.iterdir()):
                if p.suffix.lower() not in IMAGE_EXTS or p.name.startswith("."):
                    continue
                per_cam = self._files.setdefault(p.stem, {})
                if cam.name in per_cam:
                    raise SceneFormatError(f"{p}: frame {p.stem} has two images for {cam.name}")
                per_cam[cam.name] = p
        self.frame_ids = sorted(self._files)
        self._warn_unlisted_cameras()
        self.incomplete = {f: [c for c in self.calib.names if c not in cams] for f, cams in self._files.items()}
        self.incomplete = {f: m for f, m in self.incomplete.items() if m}
        if strict and self.incomplete:
            f = sorted(self.incomplete)[0]
            raise SceneFormatError(f"{self.root / self.incomplete[f][0] / f}.*: frame {f} has no "
                                   f"{self.incomplete[f][0]} image")

    def _warn_unlisted_cameras(self) -> None:
        """A folder of images beside the listed cameras is most likely a camera calib.json dropped."""
        listed = set(self.calib.names) | {"gt"}
        for p in sorted(self.root.iterdir()):
            if p.is_dir() and p.name not in listed and not p.name.startswith(".") and any(
                    q.suffix.lower() in IMAGE_EXTS for q in p.iterdir()):
                warn(f"{p}: folder of images that {self.root / 'calib.json'} does not list as a camera "
                     "(its images are not used)")

    @property
    def cameras(self) -> list[Camera]:
        return self.calib.cameras

    def __len__(self) -> int:
        return len(self.frame_ids)

    def image_path(self, frame_id: str, camera: str) -> Path:
        try:
            return self._files[frame_id][camera]
        except KeyError:
            raise SceneFormatError(f"{self.root / camera / frame_id}.*: frame {frame_id} has no {camera} "
                                   "image") from None

    def load_image(self, frame_id: str, camera: Camera) -> np.ndarray:
        path = self.image_path(frame_id, camera.name)
        try:
            raw = path.read_bytes()
        except OSError as e:
            raise SceneFormatError(f"{path}: cannot read image ({e.strerror})") from None
        kind = image_kind(raw)
        if kind not in (None, "PNG", "JPEG"):  # only PNG and JPEG headers are read: refuse the others undecoded
            raise SceneFormatError(f"{path}: is {kind} data, not JPEG or PNG (scene images must be one of them; "
                                   "their size is checked from the header before decoding)")
        size = image_size(raw)
        if size is not None and size != (camera.width, camera.height):  # refused before a possibly huge decode
            raise SceneFormatError(
                f"{path}: image is {size[0]}x{size[1]} but calib.json says {camera.width}x{camera.height}"
            )
        img = decode_image(path, raw)
        if img.shape[:2] != (camera.height, camera.width):
            raise SceneFormatError(
                f"{path}: image is {img.shape[1]}x{img.shape[0]} but calib.json says {camera.width}x{camera.height}"
            )
        return img

    def input_digest(self, frame_id: str) -> str:
        """A cheap digest of what frame `frame_id` is made from: calib.json's sha256 (as this SceneDir read
        it) and each camera image's name, size and mtime (stat only, no read), in camera order.

        Taken before the images are decoded, so an image replaced in between makes the digest stale
        (a rerun then refuses) rather than vouch for bytes it did not see."""
        parts = [self.calib_sha256]
        for cam in self.calib.names:
            path = self._files.get(frame_id, {}).get(cam)
            try:
                st = os.stat(path) if path is not None else None
            except OSError:
                st = None
            parts.append(f"{cam}:{path.name if path else '-'}:{st.st_size if st else -1}:"
                         f"{st.st_mtime_ns if st else -1}")
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]

    def input_bytes_digest(self, frame_id: str) -> str:
        """What `input_digest` cannot see: calib.json's sha256 and each camera image's name and sha256 of its
        bytes, in camera order (a read of every image, `--verify-inputs`), so a file rewritten with the same
        size and mtime is noticed. Taken before the decode, as `input_digest`."""
        parts = [self.calib_sha256]
        for cam in self.calib.names:
            path = self._files.get(frame_id, {}).get(cam)
            try:
                digest = hashlib.sha256(path.read_bytes()).hexdigest() if path is not None else "-"
            except OSError:
                digest = "unreadable"  # the decode names the problem
            parts.append(f"{cam}:{path.name if path else '-'}:{digest}")
        return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]

    def load_images(self, frame_id: str) -> list[np.ndarray]:
        """BGR uint8 images of one frame, in calib.json camera order."""
        return [self.load_image(frame_id, cam) for cam in self.calib.cameras]

    def gt_path(self, frame_id: str) -> Path:
        return self.root / "gt" / f"{frame_id}.npz"

    def has_gt(self, frame_id: str) -> bool:
        return self.gt_path(frame_id).is_file()

    def load_gt(self, frame_id: str) -> dict[str, np.ndarray]:
        return read_gt(self.gt_path(frame_id))


def read_gt(path: str | os.PathLike) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise SceneFormatError(f"{path}: ground-truth file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            gt = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - numpy raises many types for corrupt zips
        raise SceneFormatError(f"{path}: not a readable .npz ({e})") from None
    unknown = sorted(set(gt) - set(GT_KEYS))
    if unknown:
        raise SceneFormatError(f"{path}: unknown ground-truth array '{unknown[0]}'")
    if "masks" not in gt or "grid" not in gt:
        raise SceneFormatError(f"{path}: ground truth needs at least 'masks' and 'grid'")
    grid = BevGrid.from_array(gt["grid"])
    if gt["masks"].shape != (4,) + grid.shape:
        raise SceneFormatError(f"{path}: masks shape {gt['masks'].shape} does not match grid {grid.shape}")
    return gt


def write_gt(path: str | os.PathLike, gt: dict[str, np.ndarray]) -> None:
    unknown = sorted(set(gt) - set(GT_KEYS))
    if unknown:
        raise ValueError(f"unknown ground-truth array '{unknown[0]}'")
    write_npz(path, gt)


def frame_id(index: int) -> str:
    """The id of a written scene dir's `index`-th frame (000000, 000001, ...): every writer names frames so."""
    return f"{index:06d}"


@dataclass(frozen=True)
class EncodedImage:
    """An image file's bytes and its extension (one of IMAGE_EXTS), written as they are: a converter copies
    its sources byte for byte."""

    data: bytes
    ext: str


def write_frame(
    root: str | os.PathLike,
    calib: Calib,
    frame_id: str,
    images: list[np.ndarray | EncodedImage],
    gt: dict[str, np.ndarray] | None = None,
    ext: str = ".jpg",
    jpeg_quality: int = 92,
) -> None:
    """Write one frame's images (calib camera order; arrays are encoded as `ext`) and optional ground truth
    into a scene dir."""
    if not _FRAME_ID.match(frame_id):
        raise ValueError(f"invalid frame id {frame_id!r}")
    if len(images) != len(calib.cameras):
        raise ValueError(f"{len(images)} images for {len(calib.cameras)} cameras")
    root = Path(root)
    for cam, img in zip(calib.cameras, images):
        if isinstance(img, EncodedImage):
            if img.ext not in IMAGE_EXTS:
                raise ValueError(f"{cam.name}: image extension {img.ext!r} is not one of {', '.join(IMAGE_EXTS)}")
            atomic_write_bytes(root / cam.name / f"{frame_id}{img.ext}", img.data)
            continue
        if img.shape[:2] != (cam.height, cam.width):
            raise ValueError(f"{cam.name}: image {img.shape[:2]} does not match calib {(cam.height, cam.width)}")
        write_image(root / cam.name / f"{frame_id}{ext}", img, jpeg_quality)
    if gt is not None:
        write_gt(root / "gt" / f"{frame_id}.npz", gt)
