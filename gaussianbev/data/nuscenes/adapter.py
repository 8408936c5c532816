"""nuScenes as a frame source: per keyframe sample, what a scene-dir frame gives.

`NuScenesFrames(dataroot, version, split)` reads the tables with the official devkit once, keeps
what each sample needs (file names, calibration, ego poses, annotation boxes and visibility tokens)
as plain arrays and lets the devkit go, so the object is small and pickles into DataLoader workers.
Per frame it serves:

- `calib(i)`: a `runtime.scene.scene_format.Calib` in rig order (CAM_FRONT, CAM_FRONT_RIGHT,
  CAM_BACK_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_FRONT_LEFT); K = camera_intrinsic with +0.5 on
  cx, cy (nuScenes puts pixel centres on integers, we at +0.5), cam2ego = calibrated_sensor;
- `load_images(i)`: the six BGR images;
- `load_gt(i)`: the arrays of `runtime.scene.scene_format.GT_KEYS` on the requested grid;
- `gt_where(i)`: names that ground truth in messages (it has no file).

That is the `runtime.scene.frames.FrameSource` protocol, so training and evaluation read it like scene dirs.

The BeV frame is the ego pose of the keyframe's `ref_channel` sample_data, LIDAR_TOP by default as
in Simple-BEV / PointBeV. Like them, cam2ego is the calibration alone: the ego motion between the
sweep and each exposure (tens of milliseconds) is not folded into the camera poses, which keeps the
calibration constant over a scene. LiDAR depth does compensate it (see lidar_depth.py).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.geometry.preprocess import ResizeCrop, apply_resize_crop
from gaussianbev.runtime.scene.scene_format import Calib, Camera, decode_image, frame_id

from .devkit import check_dataroot, check_map_expansion, open_map, open_nuscenes, split_scenes
from .ground_truth import boxes_to_ego, sample_ground_truth
from .lidar_depth import MIN_DEPTH, DepthCamera, read_lidar_points, sparse_depth
from .map_layers import MapLayers, lane_boundary_mask
from .tables import CAMERA_CHANNELS, LIDAR_CHANNEL, object_class, record_pose

SPEC_PREFIX = "nuscenes:"


def is_nuscenes_spec(data: str | os.PathLike) -> bool:
    """Whether a --data value names a nuScenes data root (`nuscenes:/path/to/nuscenes`)."""
    return str(data).startswith(SPEC_PREFIX)


def spec_root(data: str | os.PathLike) -> str:
    s = str(data)
    return s[len(SPEC_PREFIX):] if is_nuscenes_spec(s) else s


@dataclass
class SampleInfo:
    """Everything one keyframe needs, extracted from the tables (no devkit objects)."""

    token: str
    scene: str
    index: int  # position in its scene
    timestamp: int
    location: str
    cam_files: tuple[str, ...]  # relative to the data root, rig order
    cam_calib: tuple[str, ...]  # calibrated_sensor tokens, rig order
    cam_ego_poses: np.ndarray  # (6, 4, 4) ego -> global at each exposure
    lidar_file: str
    lidar2ego: np.ndarray
    lidar_ego_pose: np.ndarray
    ref_pose: np.ndarray  # ego -> global of the BeV frame
    ann_tokens: tuple[str, ...]
    ann_center: np.ndarray  # (K, 3) global
    ann_wlh: np.ndarray  # (K, 3)
    ann_quat: np.ndarray  # (K, 4)
    ann_class: np.ndarray  # (K,) 0 vehicle, 1 pedestrian
    ann_vis: np.ndarray  # (K,) visibility token 1..4


class NuScenesFrames:
    """Keyframe samples of a nuScenes version (optionally one split / some scenes) as a `FrameSource`."""

    def __init__(self, dataroot: str | os.PathLike, version: str = "v1.0-trainval", split: str | None = None,
                 scenes: list[str] | None = None, grid: BevGrid = BevGrid(), ref_channel: str = LIDAR_CHANNEL,
                 map_layers: bool = True, road_edges: bool = True, depth: bool = True, image_scale: float = 1.0,
                 min_depth: float = MIN_DEPTH):
        self.root = check_dataroot(spec_root(dataroot), version)
        self.version = version
        self.split = split
        self.grid = grid
        self.ref_channel = ref_channel
        self.map_layers, self.road_edges, self.depth = bool(map_layers), bool(road_edges), bool(depth)
        self.min_depth = float(min_depth)
        if ref_channel not in CAMERA_CHANNELS + (LIDAR_CHANNEL,):
            raise UserError(f"reference channel {ref_channel!r} is not LIDAR_TOP or a camera channel")
        if not 0 < image_scale <= 1:
            raise UserError(f"image scale must be in (0, 1], got {image_scale}")
        self.image_scale = float(image_scale)
        nusc = open_nuscenes(self.root, version)
        table_names = [s["name"] for s in nusc.scene]
        if scenes:
            unknown = [s for s in scenes if s not in table_names]
            if unknown:
                raise UserError(f"{self.root / version}/scene.json: no scene named {unknown[0]!r}")
            chosen = [s for s in table_names if s in set(scenes)]
        else:
            chosen = split_scenes(self.root, version, split, table_names)
        self._cams: dict[str, dict] = {}
        self.samples: list[SampleInfo] = []
        by_name = {s["name"]: s for s in nusc.scene}
        for name in chosen:
            self._read_scene(nusc, by_name[name])
        if not self.samples:
            raise UserError(f"{self.root / version}: the selected scenes have no samples")
        if self.map_layers:
            for loc, log in sorted({(s.location, s.scene) for s in self.samples}):
                check_map_expansion(self.root, loc, f"of scene {log}")
        self.frame_ids = [f"{s.scene}/{frame_id(s.index)}" for s in self.samples]
        self.scene_names = list(dict.fromkeys(s.scene for s in self.samples))
        self._calibs: dict[tuple[str, ...], Calib] = {}
        self._maps: dict[str, MapLayers] = {}

    # -- reading the tables ------------------------------------------------------------------
    def _camera(self, nusc, token: str) -> dict:
        if token not in self._cams:
            self._cams[token] = dict(nusc.get("calibrated_sensor", token))
        return self._cams[token]

    def _read_scene(self, nusc, scene: dict) -> None:
        log = nusc.get("log", scene["log_token"])
        token, index = scene["first_sample_token"], 0
        while token:
            sample = nusc.get("sample", token)
            data = sample["data"]
            missing = [c for c in CAMERA_CHANNELS + (LIDAR_CHANNEL,) if c not in data]
            if missing:
                raise UserError(f"{self.root / self.version}/sample_data.json: sample {token} of {scene['name']} "
                                f"has no {missing[0]} keyframe")
            sds = {c: nusc.get("sample_data", data[c]) for c in CAMERA_CHANNELS + (LIDAR_CHANNEL,)}
            poses = {c: record_pose(nusc.get("ego_pose", sd["ego_pose_token"])) for c, sd in sds.items()}
            for c in CAMERA_CHANNELS:
                cs = self._camera(nusc, sds[c]["calibrated_sensor_token"])
                cs["_size"] = (int(sds[c]["width"]), int(sds[c]["height"]))
            anns = [nusc.get("sample_annotation", a) for a in sample["anns"]]
            anns = [a for a in anns if object_class(a["category_name"]) is not None]
            lidar = sds[LIDAR_CHANNEL]
            self.samples.append(SampleInfo(
                token=token,
                scene=scene["name"],
                index=index,
                timestamp=int(sample["timestamp"]),
                location=log["location"],
                cam_files=tuple(sds[c]["filename"] for c in CAMERA_CHANNELS),
                cam_calib=tuple(sds[c]["calibrated_sensor_token"] for c in CAMERA_CHANNELS),
                cam_ego_poses=np.stack([poses[c] for c in CAMERA_CHANNELS]),
                lidar_file=lidar["filename"],
                lidar2ego=record_pose(nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])),
                lidar_ego_pose=poses[LIDAR_CHANNEL],
                ref_pose=poses[self.ref_channel],
                ann_tokens=tuple(a["token"] for a in anns),
                ann_center=np.array([a["translation"] for a in anns], np.float64).reshape(-1, 3),
                ann_wlh=np.array([a["size"] for a in anns], np.float64).reshape(-1, 3),
                ann_quat=np.array([a["rotation"] for a in anns], np.float64).reshape(-1, 4),
                ann_class=np.array([object_class(a["category_name"]) for a in anns], np.int8),
                ann_vis=np.array([int(a["visibility_token"] or 0) for a in anns], np.uint8),
            ))
            token, index = sample["next"], index + 1

    # -- the frame-source face ---------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.samples)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_maps"] = {}  # map geometry is rebuilt lazily in each process
        return state

    def sample_token(self, i: int) -> str:
        return self.samples[i].token

    def scene_indices(self, scene: str) -> list[int]:
        return [i for i, s in enumerate(self.samples) if s.scene == scene]

    def image_paths(self, i: int) -> list[Path]:
        return [self.root / f for f in self.samples[i].cam_files]

    def _plan(self, size: tuple[int, int]) -> ResizeCrop:
        w, h = size
        rw, rh = max(1, round(w * self.image_scale)), max(1, round(h * self.image_scale))
        return ResizeCrop(rw, rh, 0, 0, rw, rh, w, h)

    def calib(self, i: int) -> Calib:
        """Cameras of frame i (constant within a scene: one calibrated_sensor record per channel)."""
        key = self.samples[i].cam_calib
        if key not in self._calibs:
            cams = []
            for name, token in zip(CAMERA_CHANNELS, key):
                cs = self._cams[token]
                k = np.array(cs["camera_intrinsic"], np.float64)
                if k.shape != (3, 3):
                    raise UserError(f"{self.root / self.version}/calibrated_sensor.json: {token} ({name}) has no 3x3 "
                                    "camera_intrinsic")
                k[0, 2] += 0.5  # nuScenes: pixel centres on integers; ours: at +0.5
                k[1, 2] += 0.5
                plan = self._plan(cs["_size"])
                cams.append(Camera(name=name, width=plan.out_w, height=plan.out_h, K=plan.adjust_k(k),
                                   translation=np.array(cs["translation"], np.float64),
                                   rotation=np.array(cs["rotation"], np.float64) / np.linalg.norm(cs["rotation"])))
            meta = {"source": "nuscenes", "version": self.version, "scene": self.samples[i].scene,
                    "location": self.samples[i].location, "bev_frame": f"ego pose of the keyframe's {self.ref_channel}",
                    "image_scale": self.image_scale}
            self._calibs[key] = Calib(cameras=cams, bev_grid=self.grid, meta=meta)
        return self._calibs[key]

    def load_images(self, i: int) -> list[np.ndarray]:
        """The six BGR uint8 images of frame i, in rig order (resized by image_scale)."""
        out = []
        for path, token in zip(self.image_paths(i), self.samples[i].cam_calib):
            img = decode_image(path)
            size = self._cams[token]["_size"]
            if (img.shape[1], img.shape[0]) != size:
                raise UserError(f"{path}: image is {img.shape[1]}x{img.shape[0]} but sample_data says "
                                f"{size[0]}x{size[1]}")
            plan = self._plan(size)
            if plan.scale_x != 1 or plan.scale_y != 1:
                img, _ = apply_resize_crop(img, np.eye(3), plan)
            out.append(img)
        return out

    def map_layers_of(self, location: str) -> MapLayers:
        if location not in self._maps:
            self._maps[location] = MapLayers(open_map(self.root, location))
        return self._maps[location]

    def lidar_depth(self, i: int) -> np.ndarray:
        """(6, h, w) float32 sparse LiDAR depth of frame i on its (scaled) images, 0 = unknown."""
        s = self.samples[i]
        cal = self.calib(i)
        cams = [DepthCamera(c.K, c.cam2ego, pose, c.width, c.height) for c, pose in zip(cal.cameras, s.cam_ego_poses)]
        points = read_lidar_points(self.root / s.lidar_file)
        return sparse_depth(points, s.lidar2ego, s.lidar_ego_pose, cams, self.min_depth)

    def boxes(self, i: int) -> np.ndarray:
        """(K, 7) vehicle / pedestrian boxes of frame i in its BeV frame (synthetic-world layout)."""
        s = self.samples[i]
        return boxes_to_ego(s.ann_center, s.ann_wlh, s.ann_quat, s.ref_pose)

    def load_gt(self, i: int) -> dict[str, np.ndarray]:
        s = self.samples[i]
        drivable = lane = None
        if self.map_layers:
            drivable, dividers = self.map_layers_of(s.location).rasterize(s.ref_pose, self.grid)
            lane = lane_boundary_mask(drivable, dividers, self.road_edges)
        depth = self.lidar_depth(i) if self.depth else np.zeros((0, 0, 0), np.float32)
        gt = sample_ground_truth(self.boxes(i), s.ann_class, s.ann_vis, self.grid, drivable, lane, depth)
        if not self.depth:
            del gt["depth"]
        return gt

    def has_gt(self, i: int) -> bool:
        return True

    def gt_where(self, i: int) -> str:
        """No file holds it: the ground truth is drawn from the tables of this sample."""
        return f"{self.frame_ids[i]} ground truth (nuScenes {self.version} sample {self.samples[i].token})"
