"""BeV ground truth of a nuScenes sample, through the synthetic world's own rasterisation code.

Boxes (global frame) are moved into the reference ego frame, turned into the synthetic world's box
layout (x, y, z bottom centre, length, width, height, yaw) and handed to
`synth.ground_truth.bev_ground_truth`, so vehicle / pedestrian masks (cells whose centres lie in the
footprint, i.e. the box's bottom corners), instance ids, visibility map, centre heatmap and offsets
are computed by exactly the code that labels the synthetic world. The map channels come from
`map_layers`. Tilted boxes (ego roll / pitch of a degree or so) keep their heading; their footprint
is the l x w rectangle, which differs from the projected bottom corners by under a millimetre.
"""

from __future__ import annotations

import numpy as np

from gaussianbev.data.synth.ground_truth import bev_ground_truth
from gaussianbev.data.synth.world import Thing, World
from gaussianbev.runtime.geometry.bev_grid import CLASSES, BevGrid
from gaussianbev.runtime.geometry.transforms import quat_to_matrix

from .tables import VISIBILITY_MIDPOINT

_KINDS = ("vehicle", "pedestrian")


def boxes_to_ego(center: np.ndarray, wlh: np.ndarray, quat: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """(K, 7) ego-frame boxes (x, y, z bottom centre, length, width, height, yaw) of global annotations.

    center (K, 3) box centres, wlh (K, 3) nuScenes sizes (width, length, height), quat (K, 4) w x y z,
    ego_pose the 4x4 ego -> global pose of the reference frame (what `get_sample_data` undoes).
    """
    k = len(center)
    out = np.zeros((k, 7), np.float64)
    if k == 0:
        return out
    r, t = ego_pose[:3, :3], ego_pose[:3, 3]
    c = (np.asarray(center, np.float64) - t) @ r  # r^T (c - t), row-wise
    rot = np.einsum("ji,kjl->kil", r, quat_to_matrix(np.asarray(quat, np.float64)))  # r^T R_box
    wlh = np.asarray(wlh, np.float64)
    out[:, 0:2] = c[:, :2]
    out[:, 2] = c[:, 2] - wlh[:, 2] / 2
    out[:, 3], out[:, 4], out[:, 5] = wlh[:, 1], wlh[:, 0], wlh[:, 2]
    out[:, 6] = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    return out


def sample_ground_truth(boxes: np.ndarray, classes: np.ndarray, vis_tokens: np.ndarray, grid: BevGrid,
                        drivable: np.ndarray | None, lane_boundary: np.ndarray | None,
                        depth: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of `runtime.scene.scene_format.GT_KEYS` for one sample.

    boxes (K, 7) ego frame, classes (K,) 0 vehicle / 1 pedestrian, vis_tokens (K,) 1..4; drivable and
    lane_boundary masks on `grid` (None: left empty); depth (N, h, w) sparse camera-z metres.
    """
    tokens = np.asarray(vis_tokens, np.int64)
    bad = ~np.isin(tokens, list(VISIBILITY_MIDPOINT))
    if bad.any():
        raise ValueError(f"visibility tokens must be 1..4, got {sorted(set(tokens[bad].tolist()))}")
    objects = [Thing(_KINDS[int(c)], [], np.asarray(b, np.float64)) for b, c in zip(boxes, classes)]
    fraction = np.array([VISIBILITY_MIDPOINT[int(t)] for t in tokens], np.float64)
    gt = bev_ground_truth(World(objects=objects), grid, fraction, depth)
    gt["obj_vis_token"] = tokens.astype(np.uint8)
    if drivable is not None:
        gt["masks"][CLASSES.index("drivable_area")] = drivable > 0
    if lane_boundary is not None:
        gt["masks"][CLASSES.index("lane_boundary")] = lane_boundary > 0
    return gt
