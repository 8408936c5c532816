"""A small nuScenes-format dataset from synthetic-world frames: the adapter's test data and a demo.

What it writes is what the devkit reads: `<out>/<version>/*.json` (the 13 tables), the keyframe
images `samples/CAM_*/...jpg`, LIDAR_TOP sweeps `samples/LIDAR_TOP/...pcd.bin` (float32 x, y, z,
intensity, ring), the map expansion `maps/expansion/<location>.json` (map_writer.py), a placeholder
basemap PNG per location (the devkit only checks that it exists) and `<version>/splits.json`.

Each synthetic frame is its own world, so every frame gets its own place on the map: sample k stands
at its own global position and heading, far enough from the others that their roads never meet
within the BeV range. Annotations, map geometry and LiDAR points are the synthetic world's, moved
into the global frame through that pose, so the adapter must undo exactly these transforms to
get the synthetic ground truth back. An optional per-scene `lidar_motion` moves the ego between the
camera exposures and the sweep, to test the motion-compensated projection.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gaussianbev.data.synth.ground_truth import visibility_token
from gaussianbev.runtime.errors import ParameterError, UserError
from gaussianbev.runtime.fileio import atomic_write_bytes, encode_image
from gaussianbev.runtime.geometry.transforms import invert_pose, pose_matrix, transform_points, yaw_matrix
from gaussianbev.runtime.scene.scene_format import Camera
from gaussianbev.runtime.staging import staging_dir

from .map_writer import MapExpansionBuilder, cut_dividers, require_shapely
from .tables import CAMERA_CHANNELS, LIDAR_CHANNEL, VISIBILITY, make_token, pose_fields, write_table

# LIDAR_TOP mount of nuScenes' calibration (rounded): 0.94 m ahead of the rear axle, 1.84 m up,
# x axis pointing to the ego's right (a -90 degree yaw) with a slight tilt.
LIDAR_TRANSLATION = (0.943713, 0.0, 1.84023)
LIDAR_ROTATION = (0.7077955119163518, -0.006492242056004365, 0.010646214713995808, -0.7063073142877817)
LIDAR_RANGE = 120.0  # metres: points further from the sensor are dropped
CATEGORY = {"car": "vehicle.car", "van": "vehicle.car", "truck": "vehicle.truck", "bus": "vehicle.bus.rigid",
            "adult": "human.pedestrian.adult"}
SAMPLE_PERIOD_US = 500_000  # keyframes at 2 Hz
PLACE_SPACING = 700.0  # metres between two frames' ego positions: roads reach 200 m (+70 m junctions)


@dataclass(frozen=True)
class SceneSpec:
    """How many consecutive frames form one scene, where, and the ego motion (dx, dy, dyaw rad) to the sweep."""

    frames: int
    location: str = "boston-seaport"
    lidar_motion: tuple[float, float, float] = (0.0, 0.0, 0.0)


def frame_pose(k: int, location_index: int) -> np.ndarray:
    """Ego -> global pose of the k-th frame at a location: its own spot and a heading that is not axis-aligned."""
    x = 400.0 + PLACE_SPACING * (location_index % 3)
    y = 400.0 + PLACE_SPACING * (location_index // 3)
    return pose_matrix(np.array([x, y, 0.0]), _yaw_quat(0.45 + 2.3 * k))


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _motion(m: tuple[float, float, float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = yaw_matrix(m[2])
    t[:2, 3] = m[:2]
    return t


def lidar_points(frame, cameras: list[Camera], ego_to_lidar: np.ndarray, stride: int = 3,
                 max_range: float = LIDAR_RANGE) -> np.ndarray:
    """(P, 5) float32 x, y, z, intensity, ring: the rendered surfaces at every `stride`-th pixel, LiDAR frame.

    Each chosen pixel centre is back-projected with its rendered depth (camera z), so the point is on
    the surface that camera sees; `ego_to_lidar` maps the render's ego frame into the sensor frame.
    """
    out = []
    for n, cam in enumerate(cameras):
        depth = frame.depth[n]
        rows = np.arange(stride // 2, cam.height, stride)
        cols = np.arange(stride // 2, cam.width, stride)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        z = depth[rr, cc].astype(np.float64)
        keep = z > 0
        rr, cc, z = rr[keep], cc[keep], z[keep]
        kinv = np.linalg.inv(cam.K)
        rays = np.stack([cc + 0.5, rr + 0.5, np.ones_like(z)], axis=-1) @ kinv.T
        p_cam = rays * (z / rays[:, 2])[:, None]
        p = transform_points(ego_to_lidar @ cam.cam2ego, p_cam)
        gray = cv2.cvtColor(frame.images[n], cv2.COLOR_BGR2GRAY)[rr, cc].astype(np.float64)
        rng = np.linalg.norm(p, axis=1)
        ok = rng <= max_range
        elev = np.degrees(np.arcsin(np.clip(p[:, 2] / np.maximum(rng, 1e-9), -1, 1)))
        ring = np.clip(np.floor((elev + 30.67) / 1.333), 0, 31)  # 32 rings over [-30.67, +10.67] degrees
        out.append(np.c_[p, gray, ring][ok])
    pts = np.concatenate(out) if out else np.zeros((0, 5))
    return pts.astype(np.float32)


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ParameterError("overwrite", f"{out}: directory exists and is not empty (pass {{name}} to replace it)",
                             python="overwrite=True")


def write_nuscenes(out: str | os.PathLike, frames: list, cameras: list[Camera], scenes: list[SceneSpec],
                   version: str = "v1.0-mini", splits: dict[str, list[str]] | None = None, lidar_stride: int = 3,
                   jpeg_quality: int = 92, overwrite: bool = False) -> dict:
    """Write synthetic `frames` ((world, rendered frame) pairs, rig order `cameras`) as a nuScenes dataset.

    `scenes` splits the frames, in order, into scenes. Returns what was written: scene names, and per
    sample its token, scene, camera ego pose and LiDAR ego pose.
    """
    out = Path(out)
    if sum(s.frames for s in scenes) != len(frames):
        raise ValueError(f"scenes hold {sum(s.frames for s in scenes)} frames, {len(frames)} given")
    if [c.name for c in cameras] != list(CAMERA_CHANNELS):
        raise ValueError(f"cameras must be the rig {CAMERA_CHANNELS}")
    require_shapely()  # before anything is written
    _check_out(out, overwrite)
    with staging_dir(out) as tmp:  # renamed onto `out` when whole; on any error nothing is left there
        return _write_dataset(tmp, frames, cameras, scenes, version, splits, lidar_stride, jpeg_quality)


def _write_dataset(out: Path, frames: list, cameras: list[Camera], scenes: list[SceneSpec], version: str,
                   splits: dict[str, list[str]] | None, lidar_stride: int, jpeg_quality: int) -> dict:
    vdir = out / version
    t = {name: [] for name in ("category", "attribute", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
                               "scene", "sample", "sample_data", "sample_annotation", "map")}
    sensors = {}
    for ch in CAMERA_CHANNELS + (LIDAR_CHANNEL,):
        sensors[ch] = make_token("sensor", ch)
        t["sensor"].append({"token": sensors[ch], "channel": ch,
                            "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"})
    categories = {}
    for name in sorted(set(CATEGORY.values())):
        categories[name] = make_token("category", name)
        t["category"].append({"token": categories[name], "name": name, "description": f"synthetic {name}"})
    lidar2ego = pose_matrix(np.array(LIDAR_TRANSLATION), np.array(LIDAR_ROTATION))
    maps: dict[str, MapExpansionBuilder] = {}
    logs_at: dict[str, list[str]] = {}
    placed: dict[str, int] = {}
    info = {"scenes": [], "samples": []}
    k = 0
    for j, spec in enumerate(scenes):
        scene_name = f"synth-{j:04d}"
        logfile = f"n000-2025-01-01-00-00-{j:02d}+0000"
        log_token = make_token("log", j)
        t["log"].append({"token": log_token, "logfile": logfile, "vehicle": "n000", "date_captured": "2025-01-01",
                         "location": spec.location})
        logs_at.setdefault(spec.location, []).append(log_token)
        builder = maps.setdefault(spec.location, MapExpansionBuilder(spec.location))
        calib = {}
        for cam in cameras:
            k_nus = np.array(cam.K, np.float64)
            k_nus[0, 2] -= 0.5  # our K: pixel centres at +0.5; nuScenes': on integers
            k_nus[1, 2] -= 0.5
            calib[cam.name] = make_token("calibrated_sensor", j, cam.name)
            t["calibrated_sensor"].append({"token": calib[cam.name], "sensor_token": sensors[cam.name],
                                           "translation": [float(v) for v in cam.translation],
                                           "rotation": [float(v) for v in cam.rotation],
                                           "camera_intrinsic": k_nus.tolist()})
        calib[LIDAR_CHANNEL] = make_token("calibrated_sensor", j, LIDAR_CHANNEL)
        t["calibrated_sensor"].append({"token": calib[LIDAR_CHANNEL], "sensor_token": sensors[LIDAR_CHANNEL],
                                       **pose_fields(lidar2ego), "camera_intrinsic": []})
        scene_token = make_token("scene", j)
        sample_tokens = [make_token("sample", j, i) for i in range(spec.frames)]
        t["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": spec.frames,
                           "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                           "name": scene_name, "description": f"synthetic world, {spec.location}"})
        info["scenes"].append(scene_name)
        sd_prev = {ch: "" for ch in calib}
        sd_tokens = {ch: [make_token("sample_data", j, i, ch) for i in range(spec.frames)] for ch in calib}
        for i in range(spec.frames):
            world, frame = frames[k]
            ts = 1_735_689_600_000_000 + SAMPLE_PERIOD_US * k
            ego = frame_pose(k, placed.setdefault(spec.location, 0))
            placed[spec.location] += 1
            ego_lidar = ego @ _motion(spec.lidar_motion)
            tok = sample_tokens[i]
            t["sample"].append({"token": tok, "timestamp": ts, "scene_token": scene_token,
                                "prev": sample_tokens[i - 1] if i else "",
                                "next": sample_tokens[i + 1] if i + 1 < spec.frames else ""})
            ego_to_lidar = invert_pose(lidar2ego) @ invert_pose(ego_lidar) @ ego  # render frame -> sensor
            pts = lidar_points(frame, cameras, ego_to_lidar, lidar_stride)
            for ch, cs_token in calib.items():
                pose = ego_lidar if ch == LIDAR_CHANNEL else ego
                pose_token = make_token("ego_pose", j, i, ch)
                t["ego_pose"].append({"token": pose_token, "timestamp": ts, **pose_fields(pose)})
                if ch == LIDAR_CHANNEL:
                    name = f"samples/{ch}/{logfile}__{ch}__{ts}.pcd.bin"
                    atomic_write_bytes(out / name, pts.tobytes())
                    size, fmt = (0, 0), "pcd"
                else:
                    n = CAMERA_CHANNELS.index(ch)
                    name = f"samples/{ch}/{logfile}__{ch}__{ts}.jpg"
                    atomic_write_bytes(out / name, encode_image(name, frame.images[n], jpeg_quality))
                    size, fmt = (cameras[n].width, cameras[n].height), "jpg"
                t["sample_data"].append({
                    "token": sd_tokens[ch][i], "sample_token": tok, "ego_pose_token": pose_token,
                    "calibrated_sensor_token": cs_token, "timestamp": ts, "fileformat": fmt, "is_key_frame": True,
                    "width": size[0], "height": size[1], "filename": name, "prev": sd_prev[ch],
                    "next": sd_tokens[ch][i + 1] if i + 1 < spec.frames else ""})
                sd_prev[ch] = sd_tokens[ch][i]
            pts_ego = transform_points(invert_pose(ego_to_lidar), pts[:, :3].astype(np.float64))
            _annotations(t, world, frame, ego, tok, categories, (j, i), pts_ego)
            _map_records(builder, world, ego)
            info["samples"].append({"token": tok, "scene": scene_name, "frame": k, "ego_pose": ego,
                                    "lidar_ego_pose": ego_lidar})
            k += 1
    for loc, builder in maps.items():
        builder.write(out)
        map_token = make_token("map", loc)
        png = f"maps/{map_token}.png"
        atomic_write_bytes(out / png, encode_image(png, np.zeros((8, 8), np.uint8)))
        t["map"].append({"token": map_token, "log_tokens": logs_at[loc], "category": "semantic_prior", "filename": png})
    for name, records in t.items():
        write_table(vdir, name, records)
    write_table(vdir, "visibility", [dict(v) for v in VISIBILITY])
    if splits is None:
        names = info["scenes"]
        splits = {"train": names[:-1] or names, "val": names[-1:]}
    atomic_write_bytes(vdir / "splits.json", (json.dumps(splits, indent=1) + "\n").encode())
    return info


def _annotations(t: dict, world, frame, ego: np.ndarray, sample_token: str, categories: dict, where,
                 pts_ego: np.ndarray) -> None:
    """One instance + sample_annotation per synthetic object, boxes in the global frame."""
    tokens = visibility_token(frame.visibility)
    yaw_ego = float(np.arctan2(ego[1, 0], ego[0, 0]))
    for o, obj in enumerate(world.objects):
        x, y, z0, length, width, height, yaw = (float(v) for v in obj.box)
        center = transform_points(ego, np.array([x, y, z0 + height / 2]))
        ann = make_token("sample_annotation", *where, o)
        inst = make_token("instance", *where, o)
        local = (pts_ego[:, :2] - [x, y]) @ np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        inside = (np.abs(local[:, 0]) <= length / 2) & (np.abs(local[:, 1]) <= width / 2) & \
                 (pts_ego[:, 2] >= z0) & (pts_ego[:, 2] <= z0 + height)
        cat = CATEGORY[obj.subclass]
        t["instance"].append({"token": inst, "category_token": categories[cat], "nbr_annotations": 1,
                              "first_annotation_token": ann, "last_annotation_token": ann})
        t["sample_annotation"].append({
            "token": ann, "sample_token": sample_token, "instance_token": inst,
            "visibility_token": str(int(tokens[o])), "attribute_tokens": [],
            "translation": [float(v) for v in center], "size": [width, length, height],
            "rotation": [float(v) for v in _yaw_quat(yaw_ego + yaw)], "prev": "", "next": "",
            "num_lidar_pts": int(inside.sum()), "num_radar_pts": 0})


def _map_records(builder: MapExpansionBuilder, world, ego: np.ndarray) -> None:
    """The frame's roads, dividers and crossings, moved into the global frame."""
    def g(xy):
        xy = np.asarray(xy, np.float64)
        return transform_points(ego, np.c_[xy, np.zeros(len(xy))])[:, :2]

    builder.add_drivable_area([builder.add_polygon(g(r.polygon())) for r in world.roads])
    for layer, line in cut_dividers(world.roads):
        builder.add_divider(layer, g(line))
    for cw in world.crosswalks:
        builder.add_ped_crossing(g(cw.band()))


def write_synthetic_nuscenes(out: str | os.PathLike, frames: int = 4, seed: int = 0, frames_per_scene: int = 2,
                             width: int = 400, height: int = 225, overwrite: bool = False) -> dict:
    """Demo: `frames` synthetic frames of `seed` as a v1.0-mini nuScenes dataset (scenes alternate locations)."""
    from gaussianbev.data.synth import SynthParams, make_frame
    from gaussianbev.data.synth.rig import make_rig

    if frames < 1:
        raise ParameterError("frames", f"{{name}} must be at least 1, got {frames}")
    require_shapely()  # before the frames are rendered
    _check_out(Path(out), overwrite)
    params = SynthParams(width=width, height=height)
    made = [make_frame(seed, i, params)[:2] for i in range(frames)]
    sizes = [min(frames_per_scene, frames - s) for s in range(0, frames, frames_per_scene)]
    locs = ("boston-seaport", "singapore-onenorth")
    specs = [SceneSpec(n, locs[j % 2]) for j, n in enumerate(sizes)]
    return write_nuscenes(out, made, make_rig(width, height), specs, overwrite=overwrite)


def main(argv: list[str] | None = None) -> int:
    """`python -m gaussianbev.data.nuscenes.writer OUT [--frames N]`: the demo dataset; a mistake is one line."""
    import argparse
    import sys

    from gaussianbev.runtime.text import plural

    ap = argparse.ArgumentParser(prog="python -m gaussianbev.data.nuscenes.writer",
                                 description="Write synthetic-world frames as a small nuScenes-format dataset.")
    ap.add_argument("out", help="dataset root to write (must not exist or be empty)")
    ap.add_argument("--frames", type=int, default=4, help="frames, two per scene (default 4)")
    ap.add_argument("--seed", type=int, default=0, help="synthetic world seed (default 0)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing dataset at OUT")
    args = ap.parse_args(argv)
    try:
        info = write_synthetic_nuscenes(args.out, args.frames, args.seed, overwrite=args.overwrite)
    except UserError as e:
        print(f"error: {e.message_for('--' + e.param) if isinstance(e, ParameterError) else e}", file=sys.stderr)
        return 2
    print(f"wrote {plural(len(info['samples']), 'sample')} in {plural(len(info['scenes']), 'scene')} to {args.out} "
          "(nuScenes v1.0-mini)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
