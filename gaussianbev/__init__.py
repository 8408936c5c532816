"""GaussianBeV: multi-camera BeV segmentation through 3D gaussian splatting.

Kept import-light on purpose: torch is loaded only by the modules that train or export.
"""

__version__ = "0.1.0"
