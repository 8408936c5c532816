"""The image feature map's pixel grid on the network input: where each feature pixel looks.

Both lifts, the training data (sampled depth, depth-object labels) and the config agree on this one
map, written here once: feature pixel j covers input pixels [stride j, stride (j + 1)) and its ray
goes through their centre, input coordinate stride j + stride / 2 (the pixel-centre convention of
docs/architecture.md, one level up). NumPy only, so torch and the runtime share it.
"""

from __future__ import annotations

import numpy as np

FEATURE_STRIDE = 8  # input pixels per feature pixel (the backbone's stride-8 output, Simple-BEV's neck)


def feature_size(input_size: int, stride: int = FEATURE_STRIDE) -> int:
    """Feature pixels along an input side of `input_size` pixels (a multiple of the stride)."""
    return int(input_size) // stride


def feature_centres(count: int, stride: int = FEATURE_STRIDE) -> np.ndarray:
    """(count,) float64 input-image coordinates of the centres of feature pixels 0..count-1."""
    return stride * np.arange(count) + stride / 2.0


def feature_coords(uv, stride: int = FEATURE_STRIDE):
    """Continuous feature-pixel coordinates of input-image points (feature centres at integers);
    works on NumPy arrays and torch tensors alike (the inverse of `feature_centres`)."""
    return (uv - stride / 2) / stride


def feature_cells(uv: np.ndarray, stride: int = FEATURE_STRIDE) -> np.ndarray:
    """int64 index of the feature pixel holding each input-image point (floor(uv / stride))."""
    return np.floor(np.asarray(uv) / stride).astype(np.int64)
