"""ROS 2 in MCAP files without a ROS install: the message definitions the runtime reads and writes, the
lazy import of the `ros` extra (`mcap`, `mcap-ros2-support`), CDR header stamps, TF poses and a bag
file written whole (temp file beside it, renamed at the end).

Shared by the bag frame source (`bag`), `gbev scene-to-bag` (`bag_write`) and the results writer
(`outputs.mcap_results`). Conventions (docs/robotics.md): ROS quaternions are (x, y, z, w), ours
(w, x, y, z); a ROS camera frame is the optical frame (x right, y down, z forward), the same axes as
ours; ROS's K puts pixel centres at integers, ours at +0.5 (`ros_k_to_ours`, `our_k_to_ros`).
"""

from __future__ import annotations

import os
import struct
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import UserError, WriteError, install_hint
from ..fileio import _create_temp

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"

# Message definitions (ros2msg text, dependencies after `MSG:` separators, as rosbag2 stores them).
_SEP = "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
_QUATERNION = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"


def _msgdef(main: str, *deps: str) -> str:
    return main + "".join(_SEP + d for d in deps)


IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
GRID = "foxglove_msgs/msg/Grid"

MSGDEFS = {
    IMAGE: _msgdef("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
                   "uint32 step\nuint8[] data\n", _HEADER, _TIME),
    COMPRESSED_IMAGE: _msgdef("std_msgs/Header header\nstring format\nuint8[] data\n", _HEADER, _TIME),
    CAMERA_INFO: _msgdef("std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
                         "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
                         "uint32 binning_y\nRegionOfInterest roi\n", _HEADER, _TIME,
                         "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
                         "uint32 width\nbool do_rectify\n"),
    TF_MESSAGE: _msgdef("geometry_msgs/TransformStamped[] transforms\n",
                        "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
                        "Transform transform\n", _HEADER, _TIME,
                        "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n", _VECTOR3,
                        _QUATERNION),
    GRID: _msgdef("builtin_interfaces/Time timestamp\nstring frame_id\ngeometry_msgs/Pose pose\nuint32 column_count\n"
                  "foxglove_msgs/Vector2 cell_size\nuint32 row_stride\nuint32 cell_stride\n"
                  "foxglove_msgs/PackedElementField[] fields\nuint8[] data\n", _TIME,
                  "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n", _POINT, _QUATERNION,
                  "MSG: foxglove_msgs/Vector2\nfloat64 x\nfloat64 y\n",
                  "MSG: foxglove_msgs/PackedElementField\nuint8 UNKNOWN=0\nuint8 UINT8=1\nuint8 INT8=2\n"
                  "uint8 UINT16=3\nuint8 INT16=4\nuint8 UINT32=5\nuint8 INT32=6\nuint8 FLOAT32=7\n"
                  "uint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 type\n"),
}
# schema names as bags spell them (ROS 2 `pkg/msg/Name`; some writers drop the `msg/`)
IMAGE_TYPES = {IMAGE, "sensor_msgs/Image", COMPRESSED_IMAGE, "sensor_msgs/CompressedImage"}
CAMERA_INFO_TYPES = {CAMERA_INFO, "sensor_msgs/CameraInfo"}
TF_TYPES = {TF_MESSAGE, "tf2_msgs/TFMessage"}


def require_ros():
    """(mcap, mcap_ros2) of the `ros` extra, or a UserError with the one-line install hint."""
    try:
        import mcap.reader  # noqa: F401
        import mcap_ros2.decoder  # noqa: F401
        import mcap_ros2.writer  # noqa: F401
    except ImportError:
        raise UserError("ROS 2 bags (MCAP) need the mcap and mcap-ros2-support packages: "
                        + install_hint("ros")) from None
    import mcap
    import mcap_ros2

    return mcap, mcap_ros2


def header_stamp_ns(data: bytes | memoryview) -> int | None:
    """The `header.stamp` of a CDR message whose first field is a std_msgs/Header (Image,
    CompressedImage, CameraInfo), in ns, read from its first 12 bytes without decoding the rest;
    None when the bytes are too short."""
    if len(data) < 12:
        return None
    little = data[1] & 1  # encapsulation kind: 0x0001 CDR_LE, 0x0000 CDR_BE (0x0003 / 0x0002 PL_CDR)
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", data, 4)
    return sec * 1_000_000_000 + nsec


def stamp_parts(ns: int) -> tuple[int, int]:
    """(sec, nanosec) of a ns timestamp, as builtin_interfaces/Time holds it."""
    return ns // 1_000_000_000, ns % 1_000_000_000


def stamp_text(ns: int) -> str:
    """`<sec>.<nanosec, 9 digits>`: how frames of a bag are named (sorted text = time order)."""
    sec, nsec = stamp_parts(ns)
    return f"{sec}.{nsec:09d}"


def ros_k_to_ours(k_ros: np.ndarray) -> np.ndarray:
    """A CameraInfo K (pixel centres at integers) on this runtime's convention (pixel j spans [j, j+1))."""
    k = np.array(k_ros, dtype=np.float64).reshape(3, 3)
    k[0, 2] += 0.5
    k[1, 2] += 0.5
    return k


def our_k_to_ros(k: np.ndarray) -> np.ndarray:
    """The inverse of `ros_k_to_ours` (exact in float64 for any principal point below 2^52 px)."""
    k = np.array(k, dtype=np.float64).reshape(3, 3)
    k[0, 2] -= 0.5
    k[1, 2] -= 0.5
    return k


def quat_ros_to_ours(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([w, x, y, z], dtype=np.float64)


def quat_ours_to_ros(q) -> dict:
    w, x, y, z = (float(v) for v in q)
    return {"x": x, "y": y, "z": z, "w": w}


@contextmanager
def atomic_file(path: str | os.PathLike):
    """An open binary file that becomes `path` only when the block ends without an error: written under
    a hidden temp name beside it (`.NAME.*.tmp`, created with the umask's mode as open() would), renamed
    over `path` at the end, removed on any error or interrupt. A write that fails is a WriteError naming
    `path` (its errno decides whether a batch stops)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _create_temp(path.parent, f".{path.name}.", ".tmp")
    except OSError as e:
        raise WriteError.of(path, e) from None
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
        os.replace(tmp, path)
    except OSError as e:
        _remove(tmp)
        raise WriteError.of(path, e) from None
    except BaseException:
        _remove(tmp)
        raise


def _remove(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
