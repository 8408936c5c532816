"""The BeV grid: which ego-frame rectangle the BeV map covers and how it is laid out.

Layout (the contract for ground truth, the rasterizer, the splatter and the PNGs):
row 0 is the far-forward edge (x = x_max), rows go backwards (decreasing x); column 0 is the far-left
edge (y = y_max), columns go right (decreasing y). Cell (i, j) covers
x in [x_max - (i+1) res, x_max - i res), y in [y_max - (j+1) res, y_max - j res).
Continuous BeV pixel coordinates are (u, v) = ((y_max - y) / res, (x_max - x) / res), so a cell's
centre sits at (j + 0.5, i + 0.5) as in 3DGS. That map is written once, in `ego_to_pixel`; everything
that maps ego points to BeV pixels (the rasterizer, both splatters, the synthetic renderer, the
pictures) evaluates it through `BevGrid.pixel_map`, so they all round alike. `CLASSES` is the channel
order of every mask and logit stack, and `check_threshold` the one range check of the probability at
which a cell counts as a class (masks, IoU, run records, the CLI).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np

from ..errors import ParameterError


def ego_to_pixel(x, y, u0, v0, res):
    """BeV pixel (u, v) of ego (x, y) under the pixel map (u0, v0, res) (`BevGrid.pixel_map`).

    Plain arithmetic, so one function serves floats, NumPy arrays, torch tensors (autograd) and numba
    kernels; and one float form ((u0 - y) / res; u0 / res - y / res rounds differently), which the
    implementations' bit-identical agreement rests on.
    """
    return (u0 - y) / res, (v0 - x) / res


class PixelMap(NamedTuple):
    """Coefficients of the ego -> BeV pixel map, as scalars (numba kernels take them as arguments)."""

    u0: float  # ego y of u = 0 (the grid's left edge, y_max)
    v0: float  # ego x of v = 0 (the grid's far edge, x_max)
    res: float  # metres per cell

    def matrix(self) -> np.ndarray:
        """The map as the affine 2x3 matrix A, (u, v) = A @ (x, y, 1), e.g. for cv2.warpAffine. Equal to
        `ego_to_pixel` only up to rounding (A's form divides each term separately)."""
        return np.array([[0.0, -1.0 / self.res, self.u0 / self.res],
                         [-1.0 / self.res, 0.0, self.v0 / self.res]])


MAX_CELLS = 1 << 16  # cells along one side: far beyond any BeV map, well inside int and float ranges


@dataclass(frozen=True)
class BevGrid:
    x_min: float = -50.0
    x_max: float = 50.0
    y_min: float = -50.0
    y_max: float = 50.0
    resolution: float = 0.5

    def __post_init__(self) -> None:
        if not (self.x_max > self.x_min and self.y_max > self.y_min and self.resolution > 0):
            raise ValueError(f"invalid BeV grid {self}")
        for extent in (self.x_max - self.x_min, self.y_max - self.y_min):
            cells = extent / self.resolution
            if not math.isfinite(cells) or cells > MAX_CELLS:
                raise ValueError(f"BeV extent {extent} m at {self.resolution} m cells gives too many cells")
            if round(cells) < 1:
                raise ValueError(f"BeV extent {extent} m at {self.resolution} m cells gives no whole cell")
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(f"BeV extent {extent} m is not a multiple of the resolution {self.resolution} m")

    @property
    def height(self) -> int:
        return int(round((self.x_max - self.x_min) / self.resolution))

    @property
    def width(self) -> int:
        return int(round((self.y_max - self.y_min) / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        return self.height, self.width

    def pixel_map(self) -> PixelMap:
        """The ego -> BeV pixel map's coefficients; evaluate it with `ego_to_pixel`."""
        return PixelMap(self.y_max, self.x_max, self.resolution)

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Continuous (u, v) = (column, row) BeV pixel coordinates of ego (x, y) points (..., 2)."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack(ego_to_pixel(xy[..., 0], xy[..., 1], *self.pixel_map()), axis=-1)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Ego x (H,) of each row centre and ego y (W,) of each column centre."""
        xs = self.x_max - (np.arange(self.height) + 0.5) * self.resolution
        ys = self.y_max - (np.arange(self.width) + 0.5) * self.resolution
        return xs, ys

    def window(self, rows: slice, cols: slice) -> BevGrid:
        """The grid of this one's cells rows x cols (integer bounds, step 1): the inverse of `crop_of`."""
        res = self.resolution
        return BevGrid(self.x_max - rows.stop * res, self.x_max - rows.start * res,
                       self.y_max - cols.stop * res, self.y_max - cols.start * res, res)

    def crop_of(self, other: BevGrid) -> tuple[slice, slice] | None:
        """Rows/columns of `other` (a finer or equal grid) that this grid covers, when it is an exact crop."""
        if abs(other.resolution - self.resolution) > 1e-9:
            return None
        r0 = (other.x_max - self.x_max) / self.resolution
        c0 = (other.y_max - self.y_max) / self.resolution
        if abs(r0 - round(r0)) > 1e-6 or abs(c0 - round(c0)) > 1e-6:
            return None
        r0, c0 = int(round(r0)), int(round(c0))
        if r0 < 0 or c0 < 0 or r0 + self.height > other.height or c0 + self.width > other.width:
            return None
        return slice(r0, r0 + self.height), slice(c0, c0 + self.width)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BevGrid:
        return cls(**{k: float(d[k]) for k in ("x_min", "x_max", "y_min", "y_max", "resolution")})

    def as_array(self) -> np.ndarray:
        return np.array([self.x_min, self.x_max, self.y_min, self.y_max, self.resolution], dtype=np.float64)

    @classmethod
    def from_array(cls, a: np.ndarray) -> BevGrid:
        a = [float(v) for v in np.asarray(a).ravel()]
        return cls(*a)


# Class order of every BeV mask stack in the project (GT, logits, PNG legend).
CLASSES = ("vehicle", "pedestrian", "drivable_area", "lane_boundary")
OBJECT_CLASSES = ("vehicle", "pedestrian")


def check_threshold(threshold: float) -> float:
    """The probability at which a cell counts as the class: in (0, 1), or a ParameterError (a ValueError)
    naming `threshold`; the one range check of the IoU, the pipeline's masks, the run plan and the CLI."""
    if not 0.0 < threshold < 1.0:
        raise ParameterError("threshold", f"{{name}} must be in (0, 1), got {threshold}")
    return float(threshold)
