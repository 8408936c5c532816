"""The user's cache dir: where the runtime keeps what it can rebuild (numba's compiled splatter, ONNX
Runtime's optimized graphs, composed single graphs, TensorRT engines).

`$XDG_CACHE_HOME/gaussianbev/<part>`, `~/.cache/gaussianbev/<part>` without XDG_CACHE_HOME: per user and
never inside the installed package, which may be read-only or shared. Written here once; each user of a
part decides what to do where the dir cannot be written (read-only, full, a file in the way). Standard
library only, so numba_backend can read it before numba is imported.
"""

from __future__ import annotations

import os
from pathlib import Path

APP = "gaussianbev"


def cache_home() -> Path:
    """The user's cache root, $XDG_CACHE_HOME or ~/.cache (also where other tools, ORT's telemetry id
    among them, keep theirs)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")


def user_cache_dir(*parts: str) -> Path:
    """cache_home()/gaussianbev/<parts>, read from the environment at each call (tests and users may
    point XDG_CACHE_HOME elsewhere after import)."""
    return cache_home().joinpath(APP, *parts)
