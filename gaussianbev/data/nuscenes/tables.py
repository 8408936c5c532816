"""The nuScenes JSON tables as this package reads and writes them: names, tokens, poses, classes.

Kept devkit-free (plain JSON + NumPy) so the writer, the adapter and the tests agree on one set of
constants: the camera order, the category -> BeV class rule, the visibility tokens and how a
(translation, rotation) record becomes a 4x4 pose.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from gaussianbev.runtime.fileio import atomic_write_bytes
from gaussianbev.runtime.geometry.transforms import matrix_to_quat, pose_matrix

# The rig order of every tensor the model sees (= the synthetic rig's, = calib.json's camera order).
CAMERA_CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
LIDAR_CHANNEL = "LIDAR_TOP"

# Tables NuScenes(...) loads from <dataroot>/<version>/ (nuscenes-devkit 1.2.0).
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")

# The four nuScenes map locations: NuScenesMap accepts no other name.
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
MAP_CANVAS = {  # [width, height] metres of each map (devkit docs); canvas_edge of the expansion JSON
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}

# visibility.json of nuScenes v1.0: token -> visible fraction of the object over all six cameras.
VISIBILITY = (
    {"token": "1", "level": "v0-40", "description": "visibility of whole object is between 0 and 40%"},
    {"token": "2", "level": "v40-60", "description": "visibility of whole object is between 40 and 60%"},
    {"token": "3", "level": "v60-80", "description": "visibility of whole object is between 60 and 80%"},
    {"token": "4", "level": "v80-100", "description": "visibility of whole object is between 80 and 100%"},
)
# nuScenes gives only the bin; obj_visibility of the ground truth takes the bin's midpoint.
VISIBILITY_MIDPOINT = {1: 0.2, 2: 0.5, 3: 0.7, 4: 0.9}


def object_class(category_name: str) -> int | None:
    """BeV object class of a nuScenes category (PointBeV / Simple-BEV): 0 vehicle.*, 1 human.pedestrian.*."""
    if category_name.startswith("vehicle."):
        return 0
    if category_name.startswith("human.pedestrian."):
        return 1
    return None


def make_token(*parts) -> str:
    """A deterministic 32-hex token (nuScenes tokens are 32 hex digits) from any printable parts."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def record_pose(record: dict) -> np.ndarray:
    """4x4 pose of an ego_pose / calibrated_sensor record (translation, rotation w x y z)."""
    return pose_matrix(np.asarray(record["translation"], dtype=np.float64),
                       np.asarray(record["rotation"], dtype=np.float64))


def pose_fields(pose: np.ndarray) -> dict:
    """The translation / rotation fields of a record for a 4x4 pose."""
    return {"translation": [float(v) for v in pose[:3, 3]],
            "rotation": [float(v) for v in matrix_to_quat(pose[:3, :3])]}


def yaw_of(rotation: np.ndarray) -> float:
    """Heading (rotation about +z) of a 3x3 rotation: the angle of its x axis in the xy plane."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def write_table(version_dir: str | os.PathLike, name: str, records: list[dict]) -> None:
    atomic_write_bytes(Path(version_dir) / f"{name}.json", (json.dumps(records, indent=0) + "\n").encode())


def read_json(path: str | os.PathLike):
    with open(path) as f:
        return json.load(f)
