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
no half-written bag. Its messages come from `rig_messages` and go through `write_messages`, which the
tests' fault bags and scripts/bag_rss.py's long bag use too (frame ids may repeat: a long bag cycles a
short scene).

May import: the scene format, `ros2` and the runtime's base modules.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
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


@dataclass(frozen=True)
class BagMessage:
    """One message of a rig bag: log time = publish time = header stamp; `frame` (the index in the bag)
    and `camera` say what it belongs to (-1 / None for /tf_static)."""

    log_time: int
    topic: str
    schema: str
    msg: dict
    frame: int = -1
    camera: str | None = None


def tf_static(cams, stamp: int, ego_frame: str = DEFAULT_EGO_FRAME) -> dict:
    """The /tf_static message: `ego_frame` -> each camera's optical frame (calib.json's camera-to-ego
    pose)."""
    return {"transforms": [{"header": _header(stamp, ego_frame), "child_frame_id": optical_frame(c.name),
                            "transform": {"translation": dict(zip("xyz", map(float, c.translation))),
                                          "rotation": ros2.quat_ours_to_ros(c.rotation)}} for c in cams]}


def rig_messages(scene: SceneDir, frame_ids: Sequence[str], *, raw: bool = False,
                 start_ns: int = DEFAULT_START_NS, period_ns: int = DEFAULT_PERIOD_NS,
                 ego_frame: str = DEFAULT_EGO_FRAME) -> Iterator[BagMessage]:
    """A bag's messages in log-time order: /tf_static, then per frame (frame k of `frame_ids` at
    `start_ns + k * period_ns`) per camera its CameraInfo and its image. Each image is checked as the
    scene dir's reader checks it (size, decodable) the first time its (frame id, camera) comes."""
    cams = scene.calib.cameras
    yield BagMessage(start_ns, "/tf_static", ros2.TF_MESSAGE, tf_static(cams, start_ns, ego_frame))
    checked: set[tuple[str, str]] = set()
    for k, fid in enumerate(frame_ids):
        stamp = start_ns + k * period_ns
        for cam in cams:
            head = _header(stamp, optical_frame(cam.name))
            info = _camera_info(cam, head)
            yield BagMessage(stamp, info_topic(cam.name), ros2.CAMERA_INFO, info, k, cam.name)
            if raw:
                img = scene.load_image(fid, cam)
                msg = {"header": head, "height": img.shape[0], "width": img.shape[1], "encoding": "bgr8",
                       "is_bigendian": 0, "step": img.shape[1] * 3, "data": img.tobytes()}
                yield BagMessage(stamp, image_topic(cam.name, raw=True), ros2.IMAGE, msg, k, cam.name)
                continue
            path = scene.image_path(fid, cam.name)
            if (fid, cam.name) not in checked:
                scene.load_image(fid, cam)
                checked.add((fid, cam.name))
            msg = {"header": head, "format": "png" if path.suffix.lower() == ".png" else "jpeg",
                   "data": path.read_bytes()}
            yield BagMessage(stamp, image_topic(cam.name), ros2.COMPRESSED_IMAGE, msg, k, cam.name)


def write_messages(writer, messages: Iterable[BagMessage], *, schemas: Sequence[str] = (),
                   on_frame: Callable[[int], None] | None = None) -> None:
    """Write `messages` with an mcap_ros2 `Writer` (not finished here). `schemas` are registered first, in
    this order, the others at their first message; sequence numbers are the frame index;
    `on_frame(k)` is called once frame k's messages are all written."""
    ids = {name: writer.register_msgdef(name, ros2.MSGDEFS[name]) for name in schemas}
    frame = -1
    for m in messages:
        if m.schema not in ids:
            ids[m.schema] = writer.register_msgdef(m.schema, ros2.MSGDEFS[m.schema])
        if on_frame is not None and m.frame != frame and frame >= 0:
            on_frame(frame)
        frame = m.frame
        writer.write_message(m.topic, ids[m.schema], m.msg, log_time=m.log_time, publish_time=m.log_time,
                             **({"sequence": m.frame} if m.frame >= 0 else {}))
    if on_frame is not None and frame >= 0:
        on_frame(frame)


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
    with ros2.atomic_file(out) as f:
        w = Writer(f, compression=kinds[compression])
        messages = rig_messages(scene, ids, raw=raw, start_ns=start_ns, period_ns=period_ns,
                                ego_frame=ego_frame)
        image = ros2.IMAGE if raw else ros2.COMPRESSED_IMAGE
        write_messages(w, messages, on_frame=on_frame, schemas=(ros2.CAMERA_INFO, image, ros2.TF_MESSAGE))
        w.add_metadata("gaussianbev", {"source": str(scene.root.resolve()), "frames": ",".join(ids)})
        w.finish()
    return BagSummary(out, len(ids), len(scene.calib.cameras), out.stat().st_size)


def _camera_info(cam, header: dict) -> dict:
    k = ros2.our_k_to_ros(cam.K)
    p = np.zeros((3, 4))
    p[:, :3] = k
    return {"header": header, "height": int(cam.height), "width": int(cam.width), "distortion_model": "plumb_bob",
            "d": [0.0] * 5, "k": k.ravel().tolist(), "r": np.eye(3).ravel().tolist(), "p": p.ravel().tolist(),
            "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
