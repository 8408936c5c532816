"""The BeV splatting contract: constants every implementation (torch, NumPy, numba, test reference) shares.

The rasterizer is 3DGS's forward pass (Kerbl et al. 2023, graphdeco-inria/diff-gaussian-rasterization)
with an orthographic camera looking straight down, rendering C-dim features (GaussianBeV Sec. 3.3):

1. Sigma3 = R S S^T R^T, R from the normalised quaternion (w, x, y, z), S = diag(scales).
2. BeV pixel coords (u, v) = ((y_max - y)/res, (x_max - x)/res) (`BevGrid`), so the projection's
   Jacobian is the constant J = [[0, -1/res], [-1/res, 0]] and Sigma2 = J Sigma3[:2, :2] J^T + LOWPASS I.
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
"""

LOWPASS = 0.3  # px^2 added to the 2D covariance diagonal (3DGS anti-aliasing low-pass)
EIG_FLOOR = 0.1  # floor under the eigenvalue discriminant, as in 3DGS
RADIUS_SIGMAS = 3.0  # radius = ceil(3 sqrt(lambda_max))
ALPHA_MAX = 0.99  # alpha clamp, keeps 1 - alpha > 0 for the backward pass
ALPHA_MIN = 1.0 / 255.0  # smaller alphas are skipped
T_MIN = 1e-4  # a pixel stops before its transmittance would fall below this
