"""Rig files: a JSON list of cameras, in the calib.json conventions (docs/scene-format.md, docs/rigs.md).

Why its own reader: a rig file is written by hand, so it takes what a person has at hand - fx, fy, cx, cy
or a K matrix; a quaternion or yaw / pitch / roll in degrees - and every mistake is one line naming the
file and the camera. A scene dir's calib.json is a rig file too (its `cameras` with K and quaternions),
so any recorded rig can be re-rendered.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.fileio import read_json
from gaussianbev.runtime.geometry.transforms import matrix_to_quat
from gaussianbev.runtime.scene.scene_format import QUAT_TOLERANCE, Camera

from .rig import Rig, rotation_ypr

# calib.json's own top-level keys are allowed, so a scene dir's calibration reads as a rig file
_TOP_KEYS = {"name", "description", "cameras", "format", "ego_frame", "pixel_convention", "bev_grid", "meta"}
_CAM_KEYS = {"name", "width", "height", "K", "fx", "fy", "cx", "cy", "translation", "rotation", "yaw_deg",
             "pitch_deg", "roll_deg"}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # a camera folder's name, as calib.json's


class RigFileError(UserError, ValueError):
    """A rig file that cannot be used; the message names the file (and the camera)."""


def _number(value, what: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RigFileError(f"{path}: {what} must be a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:
        raise RigFileError(f"{path}: {what} is beyond the float64 range") from None
    if not math.isfinite(x):
        raise RigFileError(f"{path}: {what} is not a finite number ({value!r})")
    return x


def _vector(value, n: int, what: str, path: Path) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise RigFileError(f"{path}: {what} must be a list of {n} numbers, got {value!r}")
    return np.array([_number(v, f"{what}[{i}]", path) for i, v in enumerate(value)])


def _intrinsics(d: dict, where: str, path: Path, width: int, height: int) -> np.ndarray:
    given = [k for k in ("fx", "fy", "cx", "cy") if k in d]
    if "K" in d:
        if given:
            raise RigFileError(f"{path}: {where} gives both K and {given[0]}; give one of them")
        if not isinstance(d["K"], list) or len(d["K"]) != 3:
            raise RigFileError(f"{path}: {where} K must be a 3x3 list of numbers")
        k = np.stack([_vector(row, 3, f"{where} K[{i}]", path) for i, row in enumerate(d["K"])])
        if not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[1, 0] != 0:
            raise RigFileError(f"{path}: {where} K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {k.tolist()}")
        fx, fy = k[0, 0], k[1, 1]
    else:
        for key in ("fx", "fy"):
            if key not in d:
                raise RigFileError(f"{path}: {where} lacks '{key}' (or a K matrix)")
        fx, fy = _number(d["fx"], f"{where} fx", path), _number(d["fy"], f"{where} fy", path)
        cx = _number(d["cx"], f"{where} cx", path) if "cx" in d else width / 2.0
        cy = _number(d["cy"], f"{where} cy", path) if "cy" in d else height / 2.0
        k = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    for key, f in (("fx", fx), ("fy", fy)):
        if not f > 0:
            raise RigFileError(f"{path}: {where} {key} must be > 0, got {f:g}")
    return k


def _rotation(d: dict, where: str, path: Path) -> np.ndarray:
    angles = [k for k in ("yaw_deg", "pitch_deg", "roll_deg") if k in d]
    if "rotation" in d:
        if angles:
            raise RigFileError(f"{path}: {where} gives both rotation and {angles[0]}; give one of them")
        q = _vector(d["rotation"], 4, f"{where} rotation", path)
        norm = float(np.linalg.norm(q))
        if norm == 0:
            raise RigFileError(f"{path}: {where} rotation quaternion is zero")
        if abs(norm - 1.0) > QUAT_TOLERANCE:
            raise RigFileError(f"{path}: {where} rotation quaternion (w, x, y, z) has norm {norm:.6f}; "
                               f"it must be unit (within {QUAT_TOLERANCE})")
        return q / norm
    if "yaw_deg" not in d:
        raise RigFileError(f"{path}: {where} lacks 'rotation' (a w, x, y, z quaternion) or 'yaw_deg'")
    yaw, pitch, roll = (_number(d.get(k, 0.0), f"{where} {k}", path) for k in ("yaw_deg", "pitch_deg", "roll_deg"))
    return matrix_to_quat(rotation_ypr(yaw, pitch, roll))


def parse_rig_camera(d, path: Path, index: int) -> Camera:
    if not isinstance(d, dict):
        raise RigFileError(f"{path}: cameras[{index}] is not an object")
    unknown = sorted(k for k in d if k not in _CAM_KEYS)
    if unknown:
        raise RigFileError(f"{path}: cameras[{index}] has unknown key {unknown[0]!r} "
                           f"(allowed: {', '.join(sorted(_CAM_KEYS))})")
    name = d.get("name")
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise RigFileError(f"{path}: cameras[{index}] needs a name of letters, digits, '_', '.', '-' "
                           f"(a folder name), got {name!r}")
    where = f"camera {name}"
    size = []
    for key in ("width", "height"):
        v = d.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise RigFileError(f"{path}: {where} {key} must be a positive integer, got {v!r}")
        size.append(v)
    if "translation" not in d:
        raise RigFileError(f"{path}: {where} lacks 'translation' (x, y, z in metres, ego frame)")
    k = _intrinsics(d, where, path, *size)
    t = _vector(d["translation"], 3, f"{where} translation", path)
    return Camera(name=name, width=size[0], height=size[1], K=k, translation=t, rotation=_rotation(d, where, path))


def read_rig(path: str | Path) -> Rig:
    """The rig of a rig file or a scene dir's calib.json; RigFileError naming the file on any mistake.

    The geometric checks that need the BeV grid (a camera that sees none of it) are `Rig.check`'s."""
    path = Path(path)
    d = read_json(path, RigFileError)
    if not isinstance(d, dict):
        raise RigFileError(f"{path}: a rig file is a JSON object with a 'cameras' list")
    unknown = sorted(str(k) for k in d if k not in _TOP_KEYS)
    if unknown:
        raise RigFileError(f"{path}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(_TOP_KEYS))})")
    cams = d.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise RigFileError(f"{path}: 'cameras' must be a non-empty list")
    name = d.get("name", path.parent.name if path.name == "calib.json" else path.stem)
    if not isinstance(name, str) or not name:
        raise RigFileError(f"{path}: 'name' must be a non-empty string")
    cameras = [parse_rig_camera(c, path, i) for i, c in enumerate(cams)]
    names = [c.name for c in cameras]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise RigFileError(f"{path}: camera name {dup[0]} is used twice (names must be unique)")
    return Rig.of(name, cameras, str(path))
