"""Noise before errors: one line per problem, ours; nothing a library prints on its own.

- torch's 2-line `UserWarning: Detected pickle protocol 4` (with its source line) before our refusal of a
  malicious checkpoint;
- libpng's `libpng error: IDAT: CRC error` (C-level stderr) when a rerun checks a damaged output PNG;
- ONNX Runtime's coloured `Failed to persist telemetry device ID` line at import when the user cache dir
  cannot be written.
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest

from gaussianbev.runtime.engine.provenance import existing_output, png_intact


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_malicious_checkpoint_is_refused_in_one_line_without_torchs_warning(tmp_path, run_cli):
    pytest.importorskip("torch")
    ckpt = tmp_path / "evil.pt"
    with open(ckpt, "wb") as f:
        pickle.dump({"format": "gaussianbev-checkpoint/1", "model": _Evil(tmp_path / "ran")}, f, protocol=4)
    code, out, err = run_cli(["export", "--ckpt", ckpt, "--out", tmp_path / "m"])
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {ckpt}: not a readable checkpoint (Weights only load "
                                                   "failed."), err
    assert "UserWarning" not in err and not (tmp_path / "ran").exists() and not (tmp_path / "m").exists()


def _chunks(png: bytes) -> list[tuple[bytes, bytes]]:
    pos, out = 8, []
    while pos < len(png):
        n = struct.unpack(">I", png[pos:pos + 4])[0]
        out.append((png[pos + 4:pos + 8], png[pos + 8:pos + 8 + n]))
        pos += 12 + n
    return out


def _png(chunks) -> bytes:
    return b"\x89PNG\r\n\x1a\n" + b"".join(struct.pack(">I", len(d)) + k + d
                                           + struct.pack(">I", zlib.crc32(k + d) & 0xFFFFFFFF) for k, d in chunks)


def _damaged(png: bytes) -> dict[str, bytes]:
    chunks = _chunks(png)
    i = next(j for j, (k, _) in enumerate(chunks) if k == b"IDAT")
    body = bytearray(chunks[i][1])
    body[len(body) // 2: len(body) // 2 + 8] = bytes(8)  # other zlib data, the chunk's CRC recomputed
    flipped = bytearray(png)
    flipped[len(png) // 2: len(png) // 2 + 40] = bytes(40)
    return {"truncated": png[: len(png) // 2], "crc": bytes(flipped),
            "zlib": _png([*chunks[:i], (b"IDAT", bytes(body)), *chunks[i + 1:]]),
            "no IEND": _png(chunks[:-1]), "empty": b""}


def test_a_damaged_output_png_is_corrupt_without_libpngs_lines(tmp_path, capfd):
    rng = np.random.default_rng(0)
    png = cv2.imencode(".png", rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))[1].tobytes()
    (tmp_path / "ok.png").write_bytes(png)
    assert png_intact(png) and existing_output(tmp_path / "ok.png") == ("ok", None)
    for name, data in _damaged(png).items():
        f = tmp_path / f"{name}.png"
        f.write_bytes(data)
        assert not png_intact(data), name
        assert existing_output(f) == ("corrupt", None), name
    out, err = capfd.readouterr()
    assert err == "", err  # libpng writes straight to fd 2: before the fix, `libpng error: IDAT: CRC error`


def test_onnxruntime_prints_no_telemetry_line_when_the_user_cache_is_not_writable(tmp_path):
    (tmp_path / "cache").write_text("a file where the cache dir would be")
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    env.pop("ORT_DISABLE_TELEMETRY", None)
    proc = subprocess.run([sys.executable, "-c", "import gaussianbev.runtime.engine.ort_session as s; "
                           "print(s.ort.get_available_providers()[-1])"], capture_output=True, text=True, env=env,
                          timeout=120, check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == "CPUExecutionProvider", proc.stderr
    assert proc.stderr == "", proc.stderr
