"""The BeV splatting contract every implementation shares (torch reference, NumPy, numba, test reference):
its constants, the input hygiene of the runtime backends, the stats they report and the output buffer.

The rasterizer is 3DGS's forward pass (Kerbl et al. 2023, graphdeco-inria/diff-gaussian-rasterization)
with an orthographic camera looking straight down, rendering C-dim features (GaussianBeV Sec. 3.3):

1. Sigma3 = R S S^T R^T, R from the normalised quaternion (w, x, y, z), S = diag(scales).
2. BeV pixel coords (u, v) of the mean from `BevGrid.pixel_map` (u runs along -y, v along -x, both
   in cells), so the projection's Jacobian is the constant J = [[0, -1/res], [-1/res, 0]] and
   Sigma2 = J Sigma3[:2, :2] J^T + LOWPASS I.
3. det(Sigma2) <= 0 -> dropped. Eigenvalues mid +- sqrt(max(EIG_FLOOR, mid^2 - det)),
   radius = ceil(RADIUS_SIGMAS * sqrt(lambda_max)) pixels.
4. A gaussian is considered at pixel (i, j) (centre (j + 0.5, i + 0.5)) only when the centre lies in its
   square |du| <= radius and |dv| <= radius. This per-pixel rule replaces 3DGS's per-tile lists, so the
   result does not depend on any implementation's tile size.
5. power = -0.5 d^T Sigma2^-1 d (d = pixel centre - projected mean); power > 0 -> skipped.
   alpha = min(ALPHA_MAX, opacity exp(power)); alpha < ALPHA_MIN -> skipped.
6. Front to back in order of decreasing height z (ties by input index, stable). T starts at 1; a
   gaussian with T (1 - alpha) < T_MIN is not composited and the pixel stops. Zero background.
   Since T never increases, "stop" equals masking every gaussian whose inclusive T is < T_MIN.

The torch reference and both runtime backends run the same three stages under the same names:
`project` (hygiene and footprints: means, conics, radii), `bin_tiles` (per-tile gaussian lists in
compositing order) and `composite` (alphas, transmittance, features into the (C, H, W) map).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..geometry.bev_grid import BevGrid

LOWPASS = 0.3  # px^2 added to the 2D covariance diagonal (3DGS anti-aliasing low-pass)
EIG_FLOOR = 0.1  # floor under the eigenvalue discriminant, as in 3DGS
RADIUS_SIGMAS = 3.0  # radius = ceil(3 sqrt(lambda_max))
ALPHA_MAX = 0.99  # alpha clamp, keeps 1 - alpha > 0 for the backward pass
ALPHA_MIN = 1.0 / 255.0  # smaller alphas are skipped
T_MIN = 1e-4  # a pixel stops before its transmittance would fall below this
EXP_LO = -87.0  # exp below this is < 1e-38 (float32's normal range ends there)

# The per-gaussian record `project` packs for `composite` in both runtime backends: the NumPy
# backend's (G, 8) float32 `geom` (kept gaussians, compositing order), the numba backend's (M, 8)
# float64 `geo` (input order, rounded to float32 where `composite` reads it). One row is what the
# compositing reads of a gaussian: one gather per chunk in NumPy, one cache line per visit in numba.
COL_U, COL_V = 0, 1  # projected mean, BeV pixel coordinates (column, row)
COL_CON_A, COL_CON_B, COL_CON_C = 2, 3, 4  # conic Sigma2^-1 = [[A, B], [B, C]]
COL_RADIUS = 5  # integer-valued, pixels: the square rule's half side
COL_OPACITY = 6
# max(EXP_LO, tau - 1), tau = ln(ALPHA_MIN / opacity): numba's exp clamps powers below this, so a
# clamped pixel still gets alpha ~ ALPHA_MIN / e (rejected, as the true smaller alpha is) and
# opacity * exp never lands in float32's denormal range (microcode assists, ~1.7 ms measured).
# The NumPy backend fills it too, so the two records compare, but does not read it.
COL_POWER_FLOOR = 7
RECORD_COLS = 8


@dataclass
class SplatStats:
    """What a runtime backend did with its input (the torch reference does not count)."""

    n_input: int = 0
    n_dropped_nonfinite: int = 0  # a NaN/inf in any parameter
    n_dropped_degenerate: int = 0  # opacity <= 0 or a non-invertible 2D covariance
    n_culled_outside: int = 0  # square covers no cell centre of the grid
    pairs_composited: int = 0  # (pixel, gaussian) pairs that contributed (P of the bench bound)

    @property
    def n_dropped(self) -> int:
        return self.n_dropped_nonfinite + self.n_dropped_degenerate

    def to_dict(self) -> dict:
        return asdict(self)


def as_inputs(positions, scales, rotations, opacities, features):
    """The five gaussian arrays as the backends compute with them: float64 geometry (the footprint math
    runs in float64, then rounds to float32 once), float32 (M, C) features; ValueError on a shape mismatch."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    m = pos.shape[0]
    sca = np.asarray(scales, dtype=np.float64).reshape(m, 3)
    rot = np.asarray(rotations, dtype=np.float64).reshape(m, 4)
    opa = np.asarray(opacities, dtype=np.float64).reshape(m)
    fea = np.asarray(features, dtype=np.float32)
    if fea.ndim != 2 or fea.shape[0] != m:
        raise ValueError(f"features must be (M, C) with M = {m}, got {fea.shape}")
    return pos, sca, rot, opa, fea


def output_buffer(out: np.ndarray | None, c: int, grid: BevGrid) -> np.ndarray:
    """`out` checked as a (C, H, W) C-contiguous float32 buffer to fill, or a new one."""
    shape = (c,) + grid.shape
    if out is None:
        return np.empty(shape, np.float32)
    if out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out must be a C-contiguous float32 array of shape {shape}, got {out.dtype} {out.shape}")
    return out
