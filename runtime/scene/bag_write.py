"""A scene dir as a ROS 2 bag (MCAP) with the topics a real rig publishes: `gbev scene-to-bag`.

Per camera `<CAM>` of calib.json, per frame (frame k at `start_ns + k * period_ns`, header stamp = log
time):
- `/<CAM>/image_raw/compressed` (sensor_msgs/msg/CompressedImage: the scene dir's JPEG / PNG bytes as
  they are), or with `raw=True` `/<CAM>/image_raw` (sensor_msgs/msg/Image, bgr8, the decoded pixels);
- `/<CAM>/camera_info` (sensor_msgs/msg/CameraInfo: K on ROS's pixel-centre convention, `P` = [K | 0],
  no distortion, frame `<cam>_optical_frame`);
and once, at the first stamp, `/tf_static` (tf2_msgs/msg/TFMessage) with `ego_frame` -> each optical
frame (calib.json's camera-to-ego pose). Cameras are registered in calib.json's order, which is the
order `BagFrames` gives them back.

The bag is written whole (temp file beside it, renamed at the end): a failed or interrupted run leaves
no half-written bag.

May import: the scene format, `ros2` and the runtime's base modules.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError
from . import ros2
from .bag import DEFAULT_EGO_FRAME
from .frames import select_frames
from .scene_format import SceneDir

DEFAULT_START_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z: any fixed start keeps reruns byte-identical
DEFAULT_PERIOD_NS = 100_000_000  # 10 Hz


@dataclass(frozen=True)
class BagSummary:
    path: Path
    frames: int
    cameras: int
    bytes: int

    def line(self) -> str:
        return (f"{self.path}: {self.frames} frames x {self.cameras} cameras "
                f"({self.bytes / 2**20:.1f} MiB)")


def optical_frame(camera: str) -> str:
    return f"{camera.lower()}_optical_frame"


def image_topic(camera: str, raw: bool = False) -> str:
    return f"/{camera}/image_raw" + ("" if raw else "/compressed")


def info_topic(camera: str) -> str:
    return f"/{camera}/camera_info"


def _header(stamp: int, frame: str) -> dict:
    sec, nsec = ros2.stamp_parts(stamp)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame}


def scene_to_bag(scene_dir: str | os.PathLike, out: str | os.PathLike, *, raw: bool = False,
                 frame_range: str | None = None, start_ns: int = DEFAULT_START_NS,
                 period_ns: int = DEFAULT_PERIOD_NS, ego_frame: str = DEFAULT_EGO_FRAME, overwrite: bool = False,
                 compression: str = "zstd", on_frame: Callable[[int], None] | None = None) -> BagSummary:
    """Write the frames of a scene dir (all, or `frame_range` `A:B`) as a ROS 2 bag at `out`."""
    _, mcap_ros2 = ros2.require_ros()
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    out = Path(out)
    if out.suffix.lower() != ".mcap":
        raise UserError(f"{out}: give a .mcap path (the bag is one MCAP file)")
    if out.exists() and not overwrite:
        raise UserError(f"{out}: exists; --overwrite replaces it")
    scene = SceneDir(scene_dir)
    ids = [scene.frame_ids[i] for i in select_frames(frame_range, len(scene.frame_ids), "frame_range")]
    if not ids:
        raise UserError(f"{scene.root}: no frames to write" + (f" in {frame_range}" if frame_range else ""))
    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if compression not in kinds:
        raise UserError(f"compression {compression!r}: choose zstd, lz4 or none")
    cams = scene.calib.cameras
    with ros2.atomic_file(out) as f:
        w = Writer(f, compression=kinds[compression])
        schemas = {name: w.register_msgdef(name, ros2.MSGDEFS[name])
                   for name in (ros2.CAMERA_INFO, ros2.IMAGE if raw else ros2.COMPRESSED_IMAGE, ros2.TF_MESSAGE)}
        tf = {"transforms": [{"header": _header(start_ns, ego_frame), "child_frame_id": optical_frame(c.name),
                              "transform": {"translation": dict(zip("xyz", map(float, c.translation))),
                                            "rotation": ros2.quat_ours_to_ros(c.rotation)}} for c in cams]}
        w.write_message("/tf_static", schemas[ros2.TF_MESSAGE], tf, log_time=start_ns, publish_time=start_ns)
        for k, fid in enumerate(ids):
            stamp = start_ns + k * period_ns
            for cam in cams:
                head = _header(stamp, optical_frame(cam.name))
                w.write_message(info_topic(cam.name), schemas[ros2.CAMERA_INFO], _camera_info(cam, head),
                                log_time=stamp, publish_time=stamp, sequence=k)
                if raw:
                    img = scene.load_image(fid, cam)
                    msg = {"header": head, "height": img.shape[0], "width": img.shape[1], "encoding": "bgr8",
                           "is_bigendian": 0, "step": img.shape[1] * 3, "data": img.tobytes()}
                    w.write_message(image_topic(cam.name, raw=True), schemas[ros2.IMAGE], msg, log_time=stamp,
                                    publish_time=stamp, sequence=k)
                else:
                    path = scene.image_path(fid, cam.name)
                    fmt = "png" if path.suffix.lower() == ".png" else "jpeg"
                    scene.load_image(fid, cam)  # the checks a scene dir's reader makes (size, decodable)
                    msg = {"header": head, "format": fmt, "data": path.read_bytes()}
                    w.write_message(image_topic(cam.name), schemas[ros2.COMPRESSED_IMAGE], msg, log_time=stamp,
                                    publish_time=stamp, sequence=k)
            if on_frame is not None:
                on_frame(k)
        w.add_metadata("gaussianbev", {"source": str(scene.root.resolve()), "frames": ",".join(ids)})
        w.finish()
    return BagSummary(out, len(ids), len(cams), out.stat().st_size)


def _camera_info(cam, header: dict) -> dict:
    k = ros2.our_k_to_ros(cam.K)
    p = np.zeros((3, 4))
    p[:, :3] = k
    return {"header": header, "height": int(cam.height), "width": int(cam.width), "distortion_model": "plumb_bob",
            "d": [0.0] * 5, "k": k.ravel().tolist(), "r": np.eye(3).ravel().tolist(), "p": p.ravel().tolist(),
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
