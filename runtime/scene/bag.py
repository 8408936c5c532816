"""A ROS 2 bag (MCAP) as a frame source: `gbev infer --bag drive.mcap` (docs/robotics.md).

`BagFrames(path, cameras=None, sync_tolerance=50 (ms), ego_frame="base_link", ignore_distortion=False)`
is a `FrameSource` like `SceneFrames`, so `Pipeline.stream`, skip-done and the run records work
unchanged. Opening reads the bag's summary and one index pass over the chunks that hold the chosen
topics: each image message's header stamp and place (12 bytes read per message where a chunk is
uncompressed and indexed; the chunk decompressed otherwise), the first CameraInfo of each camera
(K, size, distortion) and the TF messages. No image is decoded then, and none is kept: a frame's
images are read from the file when the frame is loaded, so memory stays flat however long the bag.

- Cameras: `--cameras` (image topics, comma-separated, shell globs allowed), by default one image
  topic beside each CameraInfo topic (`<ns>/camera_info` -> the first image topic under `<ns>/`).
  The camera's name is its namespace (`/CAM_FRONT/...` -> `CAM_FRONT`, `/cam/front/...` -> `cam_front`).
- K from CameraInfo (`P`'s left 3x3 for `image_rect*` topics, which are rectified), shifted by +0.5 px
  to this runtime's pixel convention; a non-zero distortion is refused unless `ignore_distortion`.
- Poses from `/tf_static` (and `/tf`, whose first value of each link is taken as fixed): the camera's
  optical frame (CameraInfo's `frame_id`) in the ego frame.
- Frames: the camera sets closest in time. Image messages sorted by header stamp (0: the log time)
  are grouped greedily: a set closes when it holds every camera, when a camera comes again, or when
  a message is more than `sync_tolerance` ms after the set's first; sets missing a camera are
  skipped and counted in `notes`. A frame's time is its first camera's stamp; its id
  `<sec>.<nanosec>` (`ros2.stamp_text`).

May import: the scene format, `ros2`, `geometry` and the runtime's base modules (like all of `scene`).
"""

from __future__ import annotations

import fnmatch
import hashlib
import io
import os
import re
import struct
import threading
from collections import Counter, OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ParameterError, warn
from ..geometry.transforms import quat_multiply, quat_to_matrix
from ..text import plural
from . import ros2
from .scene_format import MAX_IMAGE_SIDE, Calib, Camera, SceneFormatError

DEFAULT_SYNC_MS = 50.0  # a 10-12 Hz rig's cameras fire within ~45 ms (nuScenes: as the lidar sweeps past)
DEFAULT_EGO_FRAME = "base_link"
_MESSAGE = 0x05
_MESSAGE_INDEX = 0x07
_MESSAGE_FIXED = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel id, sequence, log time, publish time
_CHUNK_CACHE = 4  # decompressed chunks kept for loads (a frame's images are usually in one or two)


class BagError(SceneFormatError):
    """A bag that cannot be used as given; the message names the file and, where one is at fault, the topic."""


@dataclass(frozen=True, slots=True)
class _Loc:
    """Where one message lies: its chunk (index into the summary's chunk indexes) and its offset in the
    chunk's records, with its log time and data size."""

    chunk: int
    offset: int
    log_time: int
    size: int


@dataclass(frozen=True)
class BagCamera:
    name: str
    image_topic: str
    info_topic: str
    frame: str  # the optical frame (CameraInfo header.frame_id)


def camera_name(namespace: str) -> str:
    """A scene-format camera name from a topic namespace (`/cam/front` -> `cam_front`)."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", namespace.strip("/").replace("/", "_"))
    return name if name[:1].isalnum() else f"cam{name}"


class BagFrames:
    """The synchronised camera frames of one MCAP bag (see the module docstring)."""

    def __init__(self, path: str | os.PathLike, cameras: str | list[str] | None = None,
                 sync_tolerance: float = DEFAULT_SYNC_MS, ego_frame: str = DEFAULT_EGO_FRAME,
                 ignore_distortion: bool = False):
        mcap, _ = ros2.require_ros()
        if not sync_tolerance > 0:
            raise ParameterError("sync_tolerance", f"{{name}} must be > 0 (ms), got {sync_tolerance}")
        self.path = _bag_file(Path(path))
        self.root = self.path  # what `Pipeline.stream` names in messages
        self.ego_frame = ego_frame
        self.tolerance_ns = int(round(sync_tolerance * 1e6))
        self._fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        try:
            self._open(mcap, cameras, ignore_distortion)
        except BaseException:
            self.close()
            raise

    # -- opening ------------------------------------------------------------------------------------
    def _open(self, mcap, cameras, ignore_distortion: bool) -> None:
        st = os.fstat(self._fd)
        self._identity = f"{st.st_size}:{st.st_mtime_ns}"
        summary = _read_summary(self.path, self._fd, st.st_size)
        self._chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self._channels = summary.channels
        self._schemas = summary.schemas
        self._ids = {ch.topic: cid for cid, ch in sorted(self._channels.items(), reverse=True)}  # first id wins
        self._decoders: dict[int, object] = {}
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        self._lock = threading.Lock()
        by_type = self._topics_by_type()
        self.cameras = self._choose_cameras(cameras, by_type)
        image_ids = {self._topic_id(c.image_topic): c for c in self.cameras}
        info_ids = {self._topic_id(c.info_topic): c for c in self.cameras}
        tf_ids = {cid for cid, ch in self._channels.items() if self._type(cid) in ros2.TF_TYPES}
        stamps, infos, tf = self._index(image_ids, info_ids, tf_ids)
        self.cameras = [BagCamera(c.name, c.image_topic, c.info_topic, infos[c.info_topic].header.frame_id)
                        if c.info_topic in infos else c for c in self.cameras]
        missing = [c for c in self.cameras if c.info_topic not in infos]
        if missing:
            raise BagError(f"{self.path}: {missing[0].info_topic} has no message (the CameraInfo of "
                           f"{missing[0].image_topic})")
        poses = _Tf(self, tf, tf_ids).poses(self.cameras)
        self.calib_ = Calib(cameras=[self._camera(c, infos[c.info_topic], poses[c.name], ignore_distortion)
                                     for c in self.cameras], meta={"bag": str(self.path)})
        self._frames, self.notes = self._sync(stamps)
        self.frame_ids = [ros2.stamp_text(f[0][0]) for f in self._frames]
        with self._lock:
            self._cache.clear()  # the index pass's chunks: the loads fill it with their own

    def _type(self, channel_id: int) -> str:
        ch = self._channels[channel_id]
        schema = self._schemas.get(ch.schema_id)
        return schema.name if schema is not None else ""

    def _topic_id(self, topic: str) -> int:
        return self._ids[topic]

    def _topics_by_type(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {"image": [], "info": []}
        for cid in sorted(self._channels):  # channel order = the order the recorder first saw the topics
            kind = self._type(cid)
            topic = self._channels[cid].topic
            if kind in ros2.IMAGE_TYPES:
                out["image"].append(topic)
            elif kind in ros2.CAMERA_INFO_TYPES:
                out["info"].append(topic)
        return out

    def _choose_cameras(self, cameras, by_type) -> list[BagCamera]:
        images, infos = by_type["image"], by_type["info"]
        if not images:
            raise BagError(f"{self.path}: no sensor_msgs/msg/Image or CompressedImage topic in the bag")
        if cameras:
            chosen = _select_topics(cameras, images, self.path)
        else:
            if not infos:
                raise BagError(f"{self.path}: no sensor_msgs/msg/CameraInfo topic (K comes from CameraInfo); "
                               f"image topics: {', '.join(images)}")
            chosen = []
            for info in infos:
                ns = info.rsplit("/", 1)[0]
                under = sorted(t for t in images if t.startswith(ns + "/"))
                if not under:
                    continue
                if len(under) > 1:
                    warn(f"{self.path}: {info} has {len(under)} image topics ({', '.join(under)}); using "
                         f"{under[0]} (--cameras chooses)")
                chosen.append(under[0])
            if not chosen:
                raise BagError(f"{self.path}: no image topic beside the CameraInfo topics ({', '.join(infos)})")
        out, names = [], set()
        for topic in chosen:
            if self._channels[self._topic_id(topic)].message_encoding != "cdr":
                raise BagError(f"{self.path}: {topic} is {self._channels[self._topic_id(topic)].message_encoding} "
                               "encoded; ROS 2 bags hold cdr messages")
            info = _camera_info_topic(topic, infos)
            if info is None:
                raise BagError(f"{self.path}: {topic} has no sensor_msgs/msg/CameraInfo topic beside it "
                               f"(looked for {_info_candidates(topic)[0]})")
            name = camera_name(info.rsplit("/", 1)[0] or topic)
            while name in names:
                name += "_"
            names.add(name)
            out.append(BagCamera(name, topic, info, ""))
        return out

    def _camera(self, cam: BagCamera, info, pose, ignore_distortion: bool) -> Camera:
        where = f"{self.path}: {cam.info_topic}"
        w, h = int(info.width), int(info.height)
        if not (0 < w <= MAX_IMAGE_SIDE and 0 < h <= MAX_IMAGE_SIDE):
            raise BagError(f"{where}: image size {w}x{h} is not usable")
        if max(int(info.binning_x), 1) != 1 or max(int(info.binning_y), 1) != 1:
            raise BagError(f"{where}: binning {info.binning_x}x{info.binning_y} is not supported "
                           "(give full-resolution images)")
        rectified = "image_rect" in cam.image_topic
        k = np.array(info.p, dtype=np.float64).reshape(3, 4)[:, :3] if rectified else np.asarray(info.k, np.float64)
        d = np.asarray(info.d, dtype=np.float64)
        if not rectified and d.size and np.any(d != 0) and not ignore_distortion:
            raise BagError(f"{where}: distortion_model {info.distortion_model or '(none)'} with non-zero "
                           f"coefficients; gbev does not undistort: give rectified images (an image_rect topic) "
                           "or pass --ignore-distortion")
        k = ros2.ros_k_to_ours(k)
        if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0 or not np.allclose(k[2], [0, 0, 1]):
            raise BagError(f"{where}: K {k.tolist()} is not a pinhole camera matrix")
        translation, rotation = pose
        return Camera(name=cam.name, width=w, height=h, K=k, translation=translation, rotation=rotation)

    # -- the index pass -----------------------------------------------------------------------------
    def _index(self, image_ids: dict, info_ids: dict, tf_ids: set):
        wanted = set(image_ids) | set(info_ids) | tf_ids
        stamps: dict[str, list[tuple[int, _Loc]]] = {c.image_topic: [] for c in self.cameras}
        infos: dict[str, object] = {}
        tf: list[tuple[int, int, _Loc]] = []  # (log time, channel, place): decoded when resolving poses
        for k, ci in enumerate(self._chunks):
            ids = set(ci.message_index_offsets)
            if ids and not ids & wanted:
                continue
            for cid, log_time, offset, head in self._chunk_messages(k, ci, wanted, image_ids):
                loc = _Loc(k, offset, log_time, head[1])
                if cid in image_ids:
                    stamp = ros2.header_stamp_ns(head[0])
                    stamps[image_ids[cid].image_topic].append((stamp or log_time, loc))
                elif cid in info_ids:
                    topic = info_ids[cid].info_topic
                    if topic not in infos:
                        infos[topic] = self._decode(cid, self._read(loc), topic)
                else:
                    tf.append((log_time, cid, loc))
        return stamps, infos, tf

    def _chunk_messages(self, k: int, ci, wanted: set, heads_only: dict):
        """(channel, log time, offset in the chunk's records, (leading bytes, data size)) of the wanted
        messages of chunk k; for `heads_only` channels the leading bytes are the first 12 of the data
        (the header stamp), else the whole data."""
        if ci.compression == "" and ci.message_index_offsets:
            base = self._records_start(ci)
            entries = []
            for cid, idx in self._message_indexes(ci).items():
                if cid in wanted:
                    entries += [(offset, cid, t) for t, offset in idx]
            for offset, cid, log_time in sorted(entries):
                fixed = self._pread(base + offset, _MESSAGE_FIXED + (12 if cid in heads_only else 0))
                size = struct.unpack_from("<Q", fixed, 1)[0] - (_MESSAGE_FIXED - 9)
                lead = (fixed[_MESSAGE_FIXED:] if cid in heads_only
                        else self._pread(base + offset + _MESSAGE_FIXED, size))
                yield cid, log_time, offset, (lead, size)
            return
        records = self._chunk_records(k)
        for offset, cid, log_time, data in _walk_records(records, self.path):
            if cid in wanted:
                yield cid, log_time, offset, (data[:12] if cid in heads_only else data, len(data))

    def _records_start(self, ci) -> int:
        # chunk record: opcode, length, start time, end time, uncompressed size, crc, compression, records length
        return ci.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len(ci.compression.encode()) + 8

    def _message_indexes(self, ci) -> dict[int, list[tuple[int, int]]]:
        start = min(ci.message_index_offsets.values())
        blob = self._pread(start, ci.message_index_length)
        out, pos = {}, 0
        while pos + 15 <= len(blob):
            opcode, length = blob[pos], struct.unpack_from("<Q", blob, pos + 1)[0]
            if opcode == _MESSAGE_INDEX:
                cid, n = struct.unpack_from("<HI", blob, pos + 9)
                out[cid] = list(struct.iter_unpack("<QQ", blob[pos + 15:pos + 15 + n]))
            pos += 9 + length
        return out

    def _chunk_records(self, k: int) -> bytes:
        """The decompressed records of chunk k (a few kept for the loads that follow)."""
        with self._lock:
            if k in self._cache:
                self._cache.move_to_end(k)
                return self._cache[k]
        ci = self._chunks[k]
        raw = self._pread(ci.chunk_start_offset, ci.chunk_length)
        try:
            from mcap.data_stream import ReadDataStream
            from mcap.records import Chunk
            from mcap.stream_reader import get_chunk_data_stream

            chunk = Chunk.read(ReadDataStream(io.BytesIO(raw[9:])))
            stream, n = get_chunk_data_stream(chunk)
            records = stream.read(n)
        except Exception as e:  # noqa: BLE001 - lz4 / zstandard / struct raise their own types
            raise BagError(f"{self.path}: chunk at byte {ci.chunk_start_offset} does not decompress "
                           f"({type(e).__name__}: {str(e)[:80]}); the bag is damaged") from None
        with self._lock:
            self._cache[k] = records
            while len(self._cache) > _CHUNK_CACHE:
                self._cache.popitem(last=False)
        return records

    def _pread(self, offset: int, n: int) -> bytes:
        data = os.pread(self._fd, n, offset)
        if len(data) != n:
            raise BagError(f"{self.path}: truncated (a record at byte {offset} runs past the end of the file)")
        return data

    def _read(self, loc: _Loc) -> bytes:
        """The data of the message at `loc`."""
        ci = self._chunks[loc.chunk]
        if ci.compression == "":
            return self._pread(self._records_start(ci) + loc.offset + _MESSAGE_FIXED, loc.size)
        records = self._chunk_records(loc.chunk)
        start = loc.offset + _MESSAGE_FIXED
        return records[start:start + loc.size]

    def _decode(self, cid: int, data: bytes, what: str):
        dec = self._decoders.get(cid)
        if dec is None:
            from mcap_ros2.decoder import DecoderFactory

            ch = self._channels[cid]
            try:
                dec = DecoderFactory().decoder_for(ch.message_encoding, self._schemas.get(ch.schema_id))
            except Exception as e:  # noqa: BLE001 - the ros2msg parser raises its own types
                raise BagError(f"{self.path}: {ch.topic}: its message definition does not parse ({e})") from None
            if dec is None:
                raise BagError(f"{self.path}: {ch.topic}: no ROS 2 decoder for its {ch.message_encoding} messages")
            self._decoders[cid] = dec
        try:
            return dec(data)
        except Exception as e:  # noqa: BLE001 - a malformed CDR payload raises struct / index errors
            raise BagError(f"{self.path}: {what}: message does not decode ({type(e).__name__})") from None

    # -- frames -------------------------------------------------------------------------------------
    def _sync(self, stamps: dict[str, list[tuple[int, _Loc]]]):
        """Group the image messages into camera sets (see the module docstring); (frames, notes)."""
        order = {c.image_topic: j for j, c in enumerate(self.cameras)}
        events, duplicates = [], 0
        for topic, msgs in stamps.items():
            msgs.sort(key=lambda m: (m[0], m[1].log_time))
            for k, (stamp, loc) in enumerate(msgs):
                if k and stamp == msgs[k - 1][0]:
                    duplicates += 1  # the same camera twice at one stamp: the first is kept
                    continue
                events.append((stamp, order[topic], loc))
        events.sort(key=lambda e: (e[0], e[1]))
        n = len(self.cameras)
        frames: list[list[tuple[int, _Loc]]] = []
        missing: Counter[str] = Counter()
        current: dict[int, tuple[int, _Loc]] = {}

        def close() -> None:
            if len(current) == n:
                frames.append([current[j] for j in range(n)])
            elif current:
                for j in range(n):
                    if j not in current:
                        missing[self.cameras[j].name] += 1
                missing["(sets)"] += 1
            current.clear()

        for stamp, j, loc in events:
            if current and (j in current or stamp - min(s for s, _ in current.values()) > self.tolerance_ns):
                close()
            current[j] = (stamp, loc)
            if len(current) == n:
                close()
        close()
        notes = []
        sets = missing.pop("(sets)", 0)
        if sets:
            why = ", ".join(f"{k} without {name}" for name, k in sorted(missing.items(), key=lambda x: (-x[1], x[0])))
            notes.append(f"{plural(sets, 'camera set')} skipped (missing a camera within "
                         f"{self.tolerance_ns / 1e6:g} ms: {why})")
        if duplicates:
            notes.append(f"{plural(duplicates, 'duplicate image message')} ignored (a camera twice at one stamp)")
        if not frames:
            raise BagError(f"{self.path}: no complete camera set of {', '.join(c.image_topic for c in self.cameras)} "
                           f"within {self.tolerance_ns / 1e6:g} ms" + (f" ({notes[0]})" if notes else ""))
        return frames, notes

    # -- the FrameSource face -----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._frames)

    def calib(self, i: int) -> Calib:
        return self.calib_

    def stamp_ns(self, i: int) -> int:
        """Frame i's time: its first camera's header stamp (ns)."""
        return self._frames[i][0][0]

    def load_images(self, i: int) -> list[np.ndarray]:
        """BGR uint8 images of frame i, in camera order, read and decoded from the bag now."""
        return [self._image(j, stamp, loc) for j, (stamp, loc) in enumerate(self._frames[i])]

    def _image(self, j: int, stamp: int, loc: _Loc) -> np.ndarray:
        cam, topic = self.calib_.cameras[j], self.cameras[j].image_topic
        where = f"{self.path}: {topic} at {ros2.stamp_text(stamp)}"
        cid = self._topic_id(topic)
        msg = self._decode(cid, self._read(loc), f"{topic} at {ros2.stamp_text(stamp)}")
        if self._type(cid) in (ros2.COMPRESSED_IMAGE, "sensor_msgs/CompressedImage"):
            img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR) if len(msg.data) else None
            if img is None:
                raise BagError(f"{where}: compressed image ({msg.format or 'no format'}) does not decode "
                               "(corrupt or unsupported)")
        else:
            img = _raw_image(msg, where)
        if img.shape[:2] != (cam.height, cam.width):
            raise BagError(f"{where}: image is {img.shape[1]}x{img.shape[0]} but its CameraInfo says "
                           f"{cam.width}x{cam.height}")
        return img

    def load_gt(self, i: int) -> dict[str, np.ndarray]:
        raise BagError(f"{self.path}: a bag holds no BeV ground truth")

    def gt_where(self, i: int) -> str:
        return f"{self.path} (no ground truth)"

    def input_of(self, i: int) -> dict:
        """What frame i is made from, as outputs record it: the bag, each camera's topic and stamp, and a
        digest of the bag file's size and mtime and of the frame's messages (log time, size)."""
        frame = self._frames[i]
        parts = [self._identity] + [f"{c.image_topic}:{s}:{loc.log_time}:{loc.size}" for c, (s, loc) in
                                    zip(self.cameras, frame)]
        return {"scene": str(self.path.resolve()), "frame": self.frame_ids[i],
                "topics": [c.image_topic for c in self.cameras], "stamps": [s for s, _ in frame],
                "digest": hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]}

    def close(self) -> None:
        fd, self._fd = getattr(self, "_fd", -1), -1
        if fd >= 0:
            os.close(fd)

    def __del__(self):
        self.close()


class _Tf:
    """The TF tree of a bag: /tf_static first, then /tf where a link is only there (its first value)."""

    def __init__(self, bag: BagFrames, tf: list[tuple[int, int, _Loc]], tf_ids: set):
        self.bag = bag
        self.tf = sorted(tf, key=lambda m: m[0])
        self.static_ids = {cid for cid in tf_ids if bag._channels[cid].topic.endswith("tf_static")}
        self.links: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}  # child -> (parent, t, q wxyz)
        self.frames: set[str] = set()
        self._read(static=True)
        self._dynamic_read = False

    def _read(self, static: bool) -> None:
        seen_dynamic: set[str] = set()
        for _, cid, loc in self.tf:
            if (cid in self.static_ids) != static:
                continue
            topic = self.bag._channels[cid].topic
            msg = self.bag._decode(cid, self.bag._read(loc), topic)
            for t in msg.transforms:
                child, parent = t.child_frame_id.strip("/"), t.header.frame_id.strip("/")
                self.frames |= {child, parent}
                if not static and (child in self.links or child in seen_dynamic):
                    continue  # static links win; a dynamic link keeps its first value
                seen_dynamic.add(child)
                tr, r = t.transform.translation, t.transform.rotation
                q = ros2.quat_ros_to_ours(r.x, r.y, r.z, r.w)
                norm = float(np.linalg.norm(q))
                if not abs(norm - 1.0) <= 1e-3:
                    raise BagError(f"{self.bag.path}: {topic}: the rotation of {parent} -> {child} has norm {norm:.4f}")
                self.links[child] = (parent, np.array([tr.x, tr.y, tr.z], np.float64),
                                     q if abs(norm - 1.0) <= 1e-12 else q / norm)

    def poses(self, cameras: list[BagCamera]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """camera name -> (translation, rotation wxyz) of its optical frame in the ego frame."""
        if not self.tf:
            raise BagError(f"{self.bag.path}: no /tf_static or /tf topic: the camera poses come from TF "
                           f"({', '.join(c.image_topic for c in cameras)} have none)")
        out = {}
        for cam in cameras:
            if not cam.frame:
                raise BagError(f"{self.bag.path}: {cam.info_topic}: header.frame_id is empty "
                               "(TF cannot place the camera)")
            pose = self._pose(cam.frame)
            if pose is None and not self._dynamic_read:
                self._dynamic_read = True
                self._read(static=False)
                pose = self._pose(cam.frame)
            if pose is None:
                raise BagError(f"{self.bag.path}: {cam.image_topic}: no TF from {self.bag.ego_frame} to its frame "
                               f"{cam.frame!r} in /tf_static or /tf "
                               f"(frames: {', '.join(sorted(self.frames)) or 'none'}; "
                               "--ego-frame names the ego frame)")
            out[cam.name] = pose
        return out

    def _chain(self, frame: str) -> list[str]:
        chain, seen = [frame], {frame}
        while chain[-1] in self.links:
            parent = self.links[chain[-1]][0]
            if parent in seen:
                break  # a loop in the tree: stop at the repeat
            chain.append(parent)
            seen.add(parent)
        return chain

    def _in_root(self, chain: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(t, q) of chain[0] in chain[-1], composed down the chain."""
        t, q = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
        for child in reversed(chain[:-1]):
            _, tc, qc = self.links[child]
            t, q = t + quat_to_matrix(q) @ tc, quat_multiply(q, qc)
        return t, q

    def _pose(self, frame: str) -> tuple[np.ndarray, np.ndarray] | None:
        ego = self.bag.ego_frame.strip("/")
        if frame == ego:
            return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
        if frame in self.links and self.links[frame][0] == ego:  # one link: taken as is (exact round trips)
            _, t, q = self.links[frame]
            return t.copy(), q.copy()
        cam_chain, ego_chain = self._chain(frame), self._chain(ego)
        if cam_chain[-1] != ego_chain[-1]:
            return None
        t_cam, q_cam = self._in_root(cam_chain)
        t_ego, q_ego = self._in_root(ego_chain)
        r_ego = quat_to_matrix(q_ego)
        q_inv = q_ego * np.array([1.0, -1.0, -1.0, -1.0])
        q = quat_multiply(q_inv, q_cam)
        return r_ego.T @ (t_cam - t_ego), q / np.linalg.norm(q)


def _bag_file(path: Path) -> Path:
    """The MCAP file of `path` (a file, or a rosbag2 directory holding one), or a BagError saying why not."""
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if len(files) != 1:
            db3 = sorted(path.glob("*.db3"))
            if db3:
                raise BagError(f"{path}: a rosbag2 SQLite bag ({db3[0].name}); convert it to MCAP first "
                               "(`ros2 bag convert`, or rosbags-convert)")
            raise BagError(f"{path}: a bag directory must hold exactly one .mcap file, found {len(files)}"
                           + (" (split bags: give one file)" if files else ""))
        path = files[0]
    if not path.is_file():
        raise BagError(f"{path}: bag not found")
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(ros2.SQLITE_MAGIC[:15]):
        raise BagError(f"{path}: a rosbag2 SQLite bag; convert it to MCAP first "
                       "(`ros2 bag convert`, or rosbags-convert)")
    if not head.startswith(ros2.MCAP_MAGIC):
        raise BagError(f"{path}: not an MCAP file (no MCAP magic at its start)")
    return path


def _read_summary(path: Path, fd: int, size: int):
    """The summary section (schemas, channels, chunk indexes) of an MCAP file, or a BagError for a
    truncated file (no footer: a recording cut off) or one without an index."""
    from mcap.reader import SeekingReader

    tail = os.pread(fd, 8, max(0, size - 8))
    if tail != ros2.MCAP_MAGIC or size < 8 + 8 + 29:
        raise BagError(f"{path}: truncated (no MCAP footer at its end: a recording that was cut off); "
                       f"`mcap recover {path.name} -o fixed.mcap` rewrites what it holds")
    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f).get_summary()
    except Exception as e:  # noqa: BLE001 - the mcap reader raises many types for damaged files
        raise BagError(f"{path}: damaged MCAP summary ({type(e).__name__}: {str(e)[:80]}); "
                       f"`mcap recover {path.name} -o fixed.mcap` rewrites what it holds") from None
    if summary is None or not summary.chunk_indexes:
        has_messages = summary is not None and summary.statistics is not None and summary.statistics.message_count
        if summary is None or has_messages:
            raise BagError(f"{path}: unindexed (no summary with chunk indexes, so frames cannot be found without "
                           f"reading it all); `mcap recover {path.name} -o indexed.mcap` writes an indexed copy")
        raise BagError(f"{path}: holds no messages")
    return summary


def _walk_records(records: bytes, path: Path):
    """(offset, channel id, log time, data) of each Message record in a chunk's records."""
    pos, end = 0, len(records)
    while pos + 9 <= end:
        opcode, length = records[pos], struct.unpack_from("<Q", records, pos + 1)[0]
        if pos + 9 + length > end:
            raise BagError(f"{path}: a chunk's record at offset {pos} runs past the chunk; the bag is damaged")
        if opcode == _MESSAGE:
            cid, _, log_time = struct.unpack_from("<HIQ", records, pos + 9)
            yield pos, cid, log_time, records[pos + _MESSAGE_FIXED:pos + 9 + length]
        pos += 9 + length


def _info_candidates(topic: str) -> list[str]:
    """The CameraInfo topics an image topic may have: `<ns>/camera_info` for each namespace above it
    (`/cam/image_raw/compressed` -> /cam/image_raw/camera_info, /cam/camera_info)."""
    parts = topic.rstrip("/").split("/")
    return ["/".join(parts[:k]) + "/camera_info" for k in range(len(parts) - 1, 0, -1) if "/".join(parts[:k])]


def _camera_info_topic(topic: str, infos: list[str]) -> str | None:
    return next((c for c in _info_candidates(topic) if c in infos), None)


def _select_topics(cameras: str | list[str], images: list[str], path: Path) -> list[str]:
    items = [c.strip() for c in (cameras.split(",") if isinstance(cameras, str) else cameras) if c.strip()]
    chosen: list[str] = []
    for item in items:
        if any(ch in item for ch in "*?["):
            hits = sorted(t for t in images if fnmatch.fnmatchcase(t, item))
            if not hits:
                raise ParameterError("cameras", f"{{name}} {item!r} matches no image topic of {path} "
                                                f"(image topics: {', '.join(images)})")
        elif item in images:
            hits = [item]
        else:
            raise ParameterError("cameras", f"{{name}} {item!r}: {path} has no such image topic "
                                            f"(image topics: {', '.join(images)})")
        chosen += [t for t in hits if t not in chosen]
    if not chosen:
        raise ParameterError("cameras", "{name} names no topic")
    return chosen


def _raw_image(msg, where: str) -> np.ndarray:
    """A sensor_msgs/Image as BGR uint8 (bgr8, rgb8, bgra8, rgba8, mono8)."""
    channels = {"bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}
    enc = msg.encoding.lower()
    if enc not in channels:
        raise BagError(f"{where}: encoding {msg.encoding!r} is not supported (bgr8, rgb8, bgra8, rgba8, mono8)")
    h, w, c, step = int(msg.height), int(msg.width), channels[enc], int(msg.step)
    if step < w * c or len(msg.data) < step * h:
        raise BagError(f"{where}: {len(msg.data)} bytes of data for a {w}x{h} {msg.encoding} image (step {step})")
    img = np.frombuffer(msg.data, np.uint8, count=step * h).reshape(h, step)[:, :w * c].reshape(h, w, c)
    if c == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if enc.startswith("rgb"):
        return np.ascontiguousarray(img[..., 2::-1])
    return np.ascontiguousarray(img[..., :3])
