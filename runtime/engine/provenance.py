"""What made an output file, recorded inside it, so a rerun skips only what the same settings made.

Every `gbev infer` PNG carries a `tEXt` chunk and every npz a `run` entry holding the same small JSON
record (model sha256s, threshold, splat backend, precision, runtime version, picture layout, and the
input: the scene dir, the frame id and a digest of the frame's calib.json and image files). A rerun
treats a frame as done only when its files exist, decode, and carry the record of the current run
for that same input; a record that differs is reported field by field.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .manifest import Manifest
    from .settings import InferSettings

RECORD_FORMAT = "gaussianbev-output/2"  # /2: the input is recorded
PNG_KEY = b"gaussianbev-run"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


FIELDS = ("input", "model", "threshold", "splat", "precision", "picture", "runtime", "format")  # in message order
OPTIONAL = ("input",)  # may be absent in a record (a frame source that does not know its files)


@dataclass(frozen=True)
class RunRecord:
    """The settings that decide an output's bytes."""

    model: dict  # ONNX file name -> sha256 (the verified manifest's `files`)
    threshold: float
    splat: str  # the backend that ran (numpy / numba)
    precision: str  # of the graphs, e.g. "float32"
    picture: str  # what the PNG shows: "bev" or "bev+cameras"
    runtime: str = ""
    format: str = RECORD_FORMAT
    # what the output was made from: {"scene": absolute scene dir, "frame": id, "digest": calib.json sha256 +
    # image names, sizes, mtimes (`SceneDir.input_digest`), and with verify_inputs "bytes": calib.json and image
    # sha256s (`SceneDir.input_bytes_digest`)}; None for a run-level record or an unknown source
    input: dict | None = None

    def for_input(self, source: dict | None) -> RunRecord:
        """This run's record for one frame made from `source` (`frames.frame_input`)."""
        return replace(self, input=dict(source) if source is not None else None)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> RunRecord | None:
        try:
            d = json.loads(text)
            return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k not in OPTIONAL or k in d})
        except (ValueError, KeyError, TypeError):
            return None

    def differing(self, other: RunRecord) -> list[tuple[str, object, object]]:
        """(field, other's value, this record's value) for every field where the two differ (the input as
        `same_input` compares it)."""
        return [(k, getattr(other, k), getattr(self, k)) for k in FIELDS
                if not (same_input(other.input, self.input) if k == "input" else getattr(other, k) == getattr(self, k))]

    def differences(self, other: RunRecord) -> list[str]:
        """`field old (now new)` for every field where `other` (what made a file) differs from this run."""
        return [_input_difference(a, b) if k == "input"
                else "a different model" if k == "model"
                else f"{k} {a} (now {b})"
                for k, a, b in self.differing(other)]


def same_input(old: dict | None, new: dict | None) -> bool:
    """Whether an output made from `old` was made from this run's input `new`. A run that verifies inputs
    (`new` holds "bytes") compares their bytes and not the size-and-mtime "digest" (a file touched, its
    bytes the same, is still done); one that does not ignores the "bytes" an output may hold."""
    if old is None or new is None:
        return old == new
    skip = "digest" if "bytes" in new else "bytes"
    return {k: v for k, v in old.items() if k != skip} == {k: v for k, v in new.items() if k != skip}


def _input_difference(old: dict | None, new: dict | None) -> str:
    old, new = old or {}, new or {}
    if not old:
        return "no record of its input"
    if old.get("scene") != new.get("scene"):
        return f"scene dir {old.get('scene')} (now {new.get('scene')})"
    if old.get("frame") != new.get("frame"):
        return f"frame {old.get('frame')} (now {new.get('frame')})"
    if "bytes" in new and "bytes" not in old:
        return "no hash of its input's bytes (made without --verify-inputs)"
    if old.get("digest") == new.get("digest") and old.get("truth") != new.get("truth"):
        gt = f"gt/{old.get('frame')}.npz"
        if not old.get("truth"):  # an output of a gbev that drew no truth panel reads the same way
            return (f"no ground truth of frame {old.get('frame')} ({gt} added since, or the output is from a gbev "
                    "that drew no truth panel)")
        return (f"other ground truth of frame {old.get('frame')} "
                f"({gt} {'removed' if not new.get('truth') else 'changed'} since)")
    how = "bytes" if "bytes" in new else "size or mtime"
    return f"other contents of frame {old.get('frame')}'s images or calib.json (their {how} changed since)"


def run_record(manifest: Manifest, settings: InferSettings) -> RunRecord:
    """The record of a run of `settings` on the verified `manifest`: its graphs' sha256s and precision, the
    threshold, the splat backend that runs (`auto` resolved here as `Pipeline` resolves it), the picture
    layout. Needs no sessions: a driver that only plans (`gbev infer --ray`) gets the record its workers
    give, and each worker checks its own against it."""
    from ..splat import resolve_splat
    from ..version import runtime_version

    precision = getattr(manifest, "precision", None) or "float32"
    return RunRecord(model=dict(manifest.files), threshold=float(settings.threshold),
                     splat=resolve_splat(settings.splat) if settings.splat == "auto" else settings.splat,
                     precision=precision if isinstance(precision, str) else json.dumps(precision, sort_keys=True),
                     picture="bev+cameras" if settings.mosaic else "bev", runtime=runtime_version())


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_with_record(png: bytes, record: RunRecord) -> bytes:
    """The PNG with a tEXt chunk holding the record, inserted right after IHDR (decoders ignore it)."""
    if not png.startswith(PNG_SIGNATURE):
        raise ValueError("not a PNG")
    end_ihdr = 8 + 8 + struct.unpack(">I", png[8:12])[0] + 4
    return png[:end_ihdr] + _chunk(b"tEXt", PNG_KEY + b"\x00" + record.to_json().encode("latin-1")) + png[end_ihdr:]


def png_record(data: bytes) -> RunRecord | None:
    """The record in a PNG's tEXt chunk, or None (no record, not a PNG, or a damaged chunk list)."""
    if not data.startswith(PNG_SIGNATURE):
        return None
    pos = 8
    while pos + 12 <= len(data):
        n = struct.unpack(">I", data[pos:pos + 4])[0]
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        if len(body) != n:
            return None
        if kind == b"tEXt" and body.startswith(PNG_KEY + b"\x00"):
            crc = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0]
            if crc != zlib.crc32(kind + body) & 0xFFFFFFFF:
                return None
            return RunRecord.from_json(body[len(PNG_KEY) + 1:].decode("latin-1"))
        if kind in (b"IDAT", b"IEND"):
            return None
        pos += 12 + n
    return None


def png_intact(data: bytes) -> bool:
    """Whether PNG bytes are whole (signature, IHDR first, every chunk's CRC, a complete IDAT zlib stream, IEND):
    checked before OpenCV decodes an output, whose libpng prints `libpng error: IDAT: CRC error` on stderr."""
    if not data.startswith(PNG_SIGNATURE):
        return False
    pos, idat = 8, zlib.decompressobj()
    while pos + 12 <= len(data):
        n = struct.unpack(">I", data[pos:pos + 4])[0]
        kind, end = data[pos + 4:pos + 8], pos + 12 + n
        body = data[pos + 8:pos + 8 + n]
        if end > len(data) or (pos == 8 and kind != b"IHDR") \
                or struct.unpack(">I", data[end - 4:end])[0] != zlib.crc32(kind + body) & 0xFFFFFFFF:
            return False
        if kind == b"IDAT":
            try:
                while body:  # decompressed in bounded pieces, thrown away: only the stream's integrity counts
                    idat.decompress(body, 1 << 20)
                    body = idat.unconsumed_tail
            except zlib.error:
                return False
        elif kind == b"IEND":
            return idat.eof
        pos = end
    return False


def record_array(record: RunRecord) -> np.ndarray:
    """The record as an npz entry (a 0-d unicode array: loadable without pickle)."""
    return np.array(record.to_json())


def existing_output(path: Path) -> tuple[str, RunRecord | None]:
    """("missing" | "corrupt" | "ok", its record) of an output file a previous run may have written."""
    import cv2

    try:
        data = path.read_bytes()
    except IsADirectoryError:
        return "corrupt", None
    except OSError:
        return "missing", None
    if path.suffix.lower() == ".png":
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if png_intact(data) else None
        return ("corrupt", None) if img is None else ("ok", png_record(data))
    try:
        import io

        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            for name in z.files:
                z[name]  # reads (and CRC-checks) every member
            rec = RunRecord.from_json(str(z["run"])) if "run" in z.files else None
    except Exception:  # noqa: BLE001 - numpy raises many types for damaged zips
        return "corrupt", None
    return "ok", rec
