"""The installed package's version, read from its distribution metadata (pyproject's `version`).

The runtime records it in every output and names it in install hints without importing the torch
side's package (`gaussianbev/__init__.py`): the runtime imports nothing of ours outside itself.
"""

from __future__ import annotations


def runtime_version() -> str:
    try:
        from importlib.metadata import version

        return version("gaussianbev")
    except Exception:  # noqa: BLE001 - not installed as a distribution (a source tree on sys.path)
        return "unknown"
