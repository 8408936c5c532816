"""Torch quaternion ops, (w, x, y, z) Hamilton convention as in `runtime/geometry/transforms.py`.

Everything is batched over leading dims and branch-free (no Python control flow on tensor values),
so it traces into ONNX with `torch.onnx.export(..., dynamo=True)`.
"""

from __future__ import annotations

import torch


def quat_normalize(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """L2-normalise (..., 4); a zero vector maps to a finite (zero) quaternion, never NaN."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b (apply b first, then a); broadcasts over leading dims."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (normalised first)."""
    w, x, y, z = quat_normalize(q).unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4), w >= 0, of rotation matrices (..., 3, 3).

    Shepperd's method without branches: all four candidate quaternions are computed, each from the
    largest of its own diagonal combination, and the best-conditioned one is picked with a gather
    (argmax of |w|, |x|, |y|, |z|), so it stays exact for 180-degree rotations where w = 0.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z
    sq = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    # Row i = 4 q_i * (w, x, y, z): exact products that need only the diagonal term sq[i].
    rows = torch.stack(
        [
            torch.stack([sq[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, sq[..., 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, sq[..., 2], m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, sq[..., 3]], dim=-1),
        ],
        dim=-2,
    )
    best = sq.argmax(dim=-1, keepdim=True)  # (..., 1)
    idx = best.unsqueeze(-1).expand(best.shape[:-1] + (1, 4))
    q = torch.gather(rows, -2, idx).squeeze(-2)  # proportional to q, sign of q_best
    q = quat_normalize(q)
    return q * torch.where(q[..., :1] < 0, -1.0, 1.0).to(q.dtype)


def quat_from_z_to(v: torch.Tensor) -> torch.Tensor:
    """Shortest-arc unit quaternion (..., 4) rotating [0, 0, 1] onto the direction of v (..., 3).

    q = normalise(1 + a.b, a x b) with a = z-axis: (1 + v_z, -v_y, v_x, 0) for unit v. Only the
    antiparallel case (v along -z) is degenerate, which cannot happen for a ray in front of a camera.
    """
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    vx, vy, vz = v.unbind(-1)
    return quat_normalize(torch.stack([1 + vz, -vy, vx, torch.zeros_like(vz)], dim=-1))


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4): q v q*."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)
