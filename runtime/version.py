"""The package's version, written once: here.

pyproject.toml reads it (`dynamic = ["version"]`, setuptools' `attr:`, parsed without importing), so the
wheel's metadata, `gbev --version`, the manifests and the outputs' records all carry this string; the
torch side's `gaussianbev.__version__` imports it. It lives in the runtime because the runtime imports
nothing of ours outside itself.
"""

from __future__ import annotations

__version__ = "0.1.0"


def runtime_version() -> str:
    """The version the outputs record (the same in a checkout and in an installed wheel)."""
    return __version__
