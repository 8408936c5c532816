"""GaussianBeV: multi-camera BeV segmentation through 3D gaussian splatting.

Kept import-light on purpose: torch is loaded only by the modules that train or export.
"""

from gaussianbev.runtime.version import __version__  # noqa: F401 - the one source: runtime/version.py
