"""What this CPU computes natively, from /proc/cpuinfo: it decides which precision is fast and exact here.

bfloat16 is native with AVX-512-BF16 or AMX-BF16 (elsewhere oneDNN emulates it, slower than float32);
8-bit dot products are exact with VNNI or AMX-INT8. Without VNNI, ONNX Runtime's AVX2 kernels multiply
UINT8 activations by INT8 weights with VPMADDUBSW, whose int16 pair sums saturate for full-range
weights (255 * 127 * 2 > 32767); 7-bit weights (`gbev quantize`'s reduce-range default) keep them
exact (255 * 64 * 2 < 32767). Off Linux no flags are known and both read as absent.
"""

from __future__ import annotations

import functools
import platform

BF16_FLAGS = ("avx512_bf16", "amx_bf16")
INT8_DOT_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")


def cpu_model() -> str:
    """The processor's model name (what a timing or an INT8 validation ran on)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The first processor's `flags` line of /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            line = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        return frozenset()
    return frozenset(line.split(":", 1)[-1].split())


def native_bf16() -> bool:
    """bfloat16 arithmetic in hardware (AVX-512-BF16 / AMX-BF16)."""
    return any(f in cpu_flags() for f in BF16_FLAGS)


def exact_int8_dot() -> bool:
    """8-bit dot products without int16 saturation (VNNI / AMX-INT8), whatever the weights' range."""
    return any(f in cpu_flags() for f in INT8_DOT_FLAGS)


def int8_saturates(reduce_range: bool) -> bool:
    """Whether ONNX Runtime's CPU INT8 kernels clip here: 8-bit weights on a CPU without VNNI / AMX-INT8."""
    return not reduce_range and not exact_int8_dot()
