"""Atomic, deterministic file writing: no half-written outputs, byte-identical reruns."""

from __future__ import annotations

import io
import os
import secrets
import zipfile
from pathlib import Path

import cv2
import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def current_umask() -> int:
    """The process umask, read from /proc where it can be: os.umask(0) (the fallback) briefly lets
    files that other threads create in that instant be world-writable."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return _umask()


def file_mode() -> int:
    """The mode open() creates a file with under the current umask."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """The mode mkdir creates a directory with under the current umask."""
    return 0o777 & ~current_umask()


FILE_MODE = file_mode()  # what open() would create (umask at import; file_mode() follows later changes)
DIR_MODE = dir_mode()  # what mkdir would create (umask at import; dir_mode() follows later changes)


def _create_temp(directory: Path, prefix: str, suffix: str) -> tuple[int, str]:
    """mkstemp, but created with 0o666 so the kernel applies the umask as open() would (mkstemp: 0600)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        name = os.path.join(directory, f"{prefix}{secrets.token_hex(4)}{suffix}")
        try:
            return os.open(name, flags, 0o666), name
        except FileExistsError:
            continue
    raise FileExistsError(f"{directory}: no unused temporary name {prefix}*{suffix}")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temp file in the same directory, then rename over `path` (mode as open() would give)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(path.parent, f".{path.name}.", ".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def encode_image(path: str | os.PathLike, image: np.ndarray, jpeg_quality: int = 92) -> bytes:
    ext = Path(path).suffix.lower()
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode a {ext} image")
    return buf.tobytes()


def write_image(path: str | os.PathLike, image: np.ndarray, jpeg_quality: int = 92) -> None:
    """Encode a BGR uint8 image by the path's extension and write it atomically."""
    atomic_write_bytes(path, encode_image(path, image, jpeg_quality))


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A compressed .npz with fixed timestamps (np.savez stamps the current time into the zip)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            arr_buf = io.BytesIO()
            np.lib.format.write_array(arr_buf, np.asarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, arr_buf.getvalue())
    return buf.getvalue()


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    atomic_write_bytes(path, npz_bytes(arrays))


def read_json(path: Path, error: type[Exception]):
    """Parsed JSON of `path`; `error` (a UserError type) naming the file when it is not valid JSON."""
    import json

    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise error(f"{path}: not valid JSON ({e})") from None
    except (ValueError, RecursionError) as e:  # an int over Python's 4300-digit limit; nesting past the stack
        first = (str(e).splitlines() or [""])[0][:200]
        raise error(f"{path}: not valid JSON ({type(e).__name__}: {first})") from None
