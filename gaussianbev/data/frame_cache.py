"""Decoded camera images in one memory-mapped uint8 file, so training decodes each JPEG once.

`CachedFrames(source, root)` is a `FrameSource` that answers `load_images(i)` from
`root/pixels.u8` once frame i has been decoded (by any process: DataLoader workers and DDP ranks on
one machine share the file), and from `source` (then stores it) before. The cached pixels are the
decoder's output byte for byte, so every sample is identical to the decode path's
(tests/test_data.py). The cache is keyed on the frame ids, the camera sizes and the ground-truth
files' modification times; anything else that changes the images means deleting `root`.
Size: frames x cameras x height x width x 3 bytes (1.6 MB per synthetic 6 x 400 x 225 frame).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..runtime.fileio import atomic_write_bytes
from ..runtime.scene.frames import FrameSource


def _shapes(source: FrameSource, i: int) -> list[tuple[int, int, int]]:
    return [(c.height, c.width, 3) for c in source.calib(i).cameras]


def _key(source: FrameSource, shapes: list[list[tuple[int, int, int]]]) -> str:
    h = hashlib.sha256()
    for i, fid in enumerate(source.frame_ids):
        where = source.gt_where(i)
        mtime = os.stat(where).st_mtime_ns if os.path.isfile(where) else 0
        h.update(json.dumps([fid, shapes[i], mtime]).encode())
    return h.hexdigest()


class CachedFrames:
    """A FrameSource whose images come from a shared uint8 memmap after their first decode."""

    def __init__(self, source: FrameSource, root: str | os.PathLike) -> None:
        self.source = source
        self.frame_ids = source.frame_ids
        self.root = Path(root)
        self.shapes = [_shapes(source, i) for i in range(len(source))]
        sizes = np.array([sum(int(np.prod(s)) for s in frame) for frame in self.shapes], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(sizes)])
        self.key = _key(source, self.shapes)
        self._maps: tuple[int, np.memmap, np.memmap] | None = None
        self._create_if_stale()

    def _create_if_stale(self) -> None:
        index = self.root / "index.json"
        if index.is_file() and json.loads(index.read_text()).get("key") == self.key:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        for name, size in (("pixels.u8", int(self.offsets[-1])), ("filled.u8", len(self.shapes))):
            tmp = self.root / f".{name}.{os.getpid()}"
            with open(tmp, "wb") as f:
                f.truncate(max(size, 1))  # sparse: disk is used as frames are filled
            os.replace(tmp, self.root / name)
        atomic_write_bytes(index, (json.dumps({"key": self.key, "frames": len(self.shapes)}) + "\n").encode())

    def _open(self) -> tuple[np.memmap, np.memmap]:
        """The maps of this process (reopened after a fork: a DataLoader worker maps the file itself)."""
        if self._maps is None or self._maps[0] != os.getpid():
            pixels = np.memmap(self.root / "pixels.u8", dtype=np.uint8, mode="r+",
                               shape=(max(int(self.offsets[-1]), 1),))
            filled = np.memmap(self.root / "filled.u8", dtype=np.uint8, mode="r+", shape=(max(len(self.shapes), 1),))
            self._maps = (os.getpid(), pixels, filled)
        return self._maps[1], self._maps[2]

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_maps": None}

    def __len__(self) -> int:
        return len(self.source)

    def calib(self, i: int):
        return self.source.calib(i)

    def load_gt(self, i: int) -> dict[str, np.ndarray]:
        return self.source.load_gt(i)

    def gt_where(self, i: int) -> str:
        return self.source.gt_where(i)

    def load_images(self, i: int) -> list[np.ndarray]:
        pixels, filled = self._open()
        views, at = [], int(self.offsets[i])
        for shape in self.shapes[i]:
            n = int(np.prod(shape))
            views.append(pixels[at:at + n].reshape(shape))
            at += n
        if not filled[i]:
            images = self.source.load_images(i)
            if [im.shape for im in images] != self.shapes[i] or any(im.dtype != np.uint8 for im in images):
                return images  # not what the calibration says: serve it uncached (the loader's checks apply)
            for view, im in zip(views, images):
                view[...] = im
            filled[i] = 1  # after the pixels: a reader that sees the flag sees the frame
        out = []
        for view in views:
            view = np.asarray(view)
            view.flags.writeable = False  # a consumer writing in place would corrupt the cache
            out.append(view)
        return out
