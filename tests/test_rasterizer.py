"""Torch BeV rasterizer vs a brute-force per-pixel 3DGS loop, gradients, and rendering sanity."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
from gaussianbev.nn.rasterizer import rasterize_bev
from gaussianbev.runtime.geometry.bev_grid import BevGrid, ego_to_pixel
from gaussianbev.runtime.splat.contract import ALPHA_MAX, ALPHA_MIN, EIG_FLOOR, LOWPASS, RADIUS_SIGMAS, T_MIN


def reference_splat(positions, scales, rotations, opacities, features, grid: BevGrid) -> np.ndarray:
    """Straightforward 3DGS semantics, one pixel and one gaussian at a time (float64)."""
    pos, sca, rot = (np.asarray(a, np.float64) for a in (positions, scales, rotations))
    opa, fea = np.asarray(opacities, np.float64).reshape(-1), np.asarray(features, np.float64)
    h, w = grid.shape
    res = grid.resolution
    out = np.zeros((fea.shape[1], h, w))
    order = sorted(range(len(pos)), key=lambda k: (-pos[k, 2], k))
    jac = np.array([[0.0, -1.0 / res], [-1.0 / res, 0.0]])
    proj = []
    for k in order:
        q = rot[k] / np.linalg.norm(rot[k])
        qw, qx, qy, qz = q
        r = np.array([
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
            [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
            [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
        ])
        s = np.diag(sca[k])
        cov3 = r @ s @ s.T @ r.T
        cov2 = jac @ cov3[:2, :2] @ jac.T + LOWPASS * np.eye(2)
        det = np.linalg.det(cov2)
        if det <= 0:
            continue
        mid = 0.5 * (cov2[0, 0] + cov2[1, 1])
        lam = mid + math.sqrt(max(EIG_FLOOR, mid * mid - det))
        radius = math.ceil(RADIUS_SIGMAS * math.sqrt(lam))
        mean = np.array([(grid.y_max - pos[k, 1]) / res, (grid.x_max - pos[k, 0]) / res])
        proj.append((k, mean, np.linalg.inv(cov2), radius))
    for i in range(h):
        for j in range(w):
            pix = np.array([j + 0.5, i + 0.5])
            t = 1.0
            for k, mean, conic, radius in proj:
                d = pix - mean
                if abs(d[0]) > radius or abs(d[1]) > radius:
                    continue
                power = -0.5 * d @ conic @ d
                if power > 0:
                    continue
                alpha = min(ALPHA_MAX, opa[k] * math.exp(power))
                if alpha < ALPHA_MIN:
                    continue
                test_t = t * (1 - alpha)
                if test_t < T_MIN:
                    break
                out[:, i, j] += fea[k] * alpha * t
                t = test_t
    return out


def random_scene(rng, m, c, grid: BevGrid, scale=(0.2, 1.5), margin=2.0):
    pos = np.stack([
        rng.uniform(grid.x_min - margin, grid.x_max + margin, m),
        rng.uniform(grid.y_min - margin, grid.y_max + margin, m),
        rng.uniform(-2, 3, m),
    ], -1)
    sca = rng.uniform(*scale, (m, 3))
    rot = rng.normal(size=(m, 4))
    opa = rng.uniform(0.05, 1.0, (m, 1))
    fea = rng.normal(size=(m, c))
    return pos, sca, rot, opa, fea


def to_torch(arrays, dtype=torch.float64, grad=False):
    return [torch.tensor(a, dtype=dtype, requires_grad=grad) for a in arrays]


@pytest.mark.parametrize("seed,tile", [(0, 16), (1, 8), (2, 4)])
def test_matches_bruteforce_reference(seed, tile):
    grid = BevGrid(-5.0, 6.0, -4.0, 5.0, 0.5)  # 22 x 18, not a multiple of the tile
    rng = np.random.default_rng(seed)
    scene = random_scene(rng, 40, 5, grid)
    ref = reference_splat(*scene, grid)
    got = rasterize_bev(*to_torch(scene), grid, tile=tile, chunk_elems=4096).detach().numpy()
    assert got.shape == (5, 22, 18)
    assert np.abs(ref).max() > 0.5  # the scene renders something
    assert np.abs(got - ref).max() < 1e-5
    got32 = rasterize_bev(*to_torch(scene, torch.float32), grid, tile=tile).numpy()
    assert np.abs(got32 - ref).max() < 1e-4


def test_dense_stack_stops_on_transmittance():
    """Many opaque gaussians on one spot: T hits the 1e-4 stop; matches the reference exactly."""
    grid = BevGrid(-2.0, 2.0, -2.0, 2.0, 0.5)
    rng = np.random.default_rng(3)
    m = 30
    pos = np.concatenate([rng.normal(0, 0.2, (m, 2)), rng.uniform(-1, 1, (m, 1))], -1)
    sca = rng.uniform(0.5, 1.0, (m, 3))
    rot = rng.normal(size=(m, 4))
    opa = rng.uniform(0.9, 1.0, (m, 1))
    fea = rng.normal(size=(m, 3))
    ref = reference_splat(pos, sca, rot, opa, fea, grid)
    got = rasterize_bev(*to_torch((pos, sca, rot, opa, fea)), grid).detach().numpy()
    assert np.abs(got - ref).max() < 1e-5


def test_gradcheck_all_inputs():
    grid = BevGrid(-2.0, 2.0, -2.0, 2.0, 0.5)  # 8 x 8
    pos = torch.tensor([[0.3, -0.2, 1.0], [-0.4, 0.5, 0.2], [0.1, 0.1, -0.5]], dtype=torch.float64)
    sca = torch.tensor([[0.6, 0.4, 0.5], [0.5, 0.7, 0.3], [0.8, 0.5, 0.6]], dtype=torch.float64)
    rot = torch.tensor([[0.9, 0.1, 0.2, 0.3], [0.7, -0.3, 0.1, 0.5], [1.0, 0.0, 0.3, -0.2]],
                       dtype=torch.float64)
    opa = torch.tensor([[0.6], [0.5], [0.7]], dtype=torch.float64)
    fea = torch.tensor([[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2]], dtype=torch.float64)
    inputs = [t.clone().requires_grad_(True) for t in (pos, sca, rot, opa, fea)]

    def f(*xs):
        return rasterize_bev(*xs, grid, tile=4)

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)
    # every input gets a non-trivial gradient (position x-y, not height, which only orders)
    out = f(*inputs)
    (out * torch.linspace(-1, 1, out.numel(), dtype=torch.float64).reshape(out.shape)).sum().backward()
    for t in inputs:
        assert t.grad.abs().max() > 1e-4
    assert inputs[0].grad[:, 2].abs().max() == 0


def test_isotropic_blob_is_symmetric_at_right_cell():
    grid = BevGrid(-5.0, 5.0, -5.0, 5.0, 0.5)  # 20 x 20
    # centre of cell (row 6, col 13): x = 5 - 6.5*0.5 = 1.75, y = 5 - 13.5*0.5 = -1.75
    pos = torch.tensor([[1.75, -1.75, 0.0]])
    out = rasterize_bev(pos, torch.full((1, 3), 0.8), torch.tensor([[1.0, 0, 0, 0]]),
                        torch.tensor([[0.9]]), torch.ones(1, 1), grid)[0]
    assert torch.unravel_index(out.argmax(), out.shape) == (6, 13)
    assert out[6, 13] == pytest.approx(0.9, abs=1e-6)
    patch = out[6 - 5:6 + 6, 13 - 5:13 + 6]
    assert torch.allclose(patch, patch.flip(0), atol=1e-6)
    assert torch.allclose(patch, patch.flip(1), atol=1e-6)
    assert torch.allclose(patch, patch.T, atol=1e-6)
    # sigma = 1.6 px, +0.3 low-pass: value one cell away is 0.9 exp(-0.5 / (1.6^2 + 0.3))
    assert out[6, 14] == pytest.approx(0.9 * math.exp(-0.5 / (1.6 ** 2 + 0.3)), rel=1e-5)


def test_higher_gaussian_occludes_lower():
    grid = BevGrid(-5.0, 5.0, -5.0, 5.0, 0.5)
    pos = torch.tensor([[0.25, 0.25, -1.0], [0.25, 0.25, 2.0]])  # the second is higher
    sca = torch.full((2, 3), 0.6)
    rot = torch.tensor([[1.0, 0, 0, 0]] * 2)
    opa = torch.tensor([[0.8], [0.99]])
    fea = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    out = rasterize_bev(pos, sca, rot, opa, fea, grid)
    i, j = 9, 9
    assert out[1, i, j] == pytest.approx(0.99, abs=1e-6)
    assert out[0, i, j] == pytest.approx(0.8 * 0.01, abs=1e-6)
    swapped = rasterize_bev(pos[[1, 0]], sca, rot, opa[[1, 0]], fea[[1, 0]], grid)
    assert torch.allclose(out, swapped, atol=1e-7)  # order comes from height, not index


def test_empty_and_outside():
    grid = BevGrid(-5.0, 5.0, -5.0, 5.0, 0.5)
    z = torch.zeros(0, 3)
    out = rasterize_bev(z, z, torch.zeros(0, 4), torch.zeros(0, 1), torch.zeros(0, 4), grid)
    assert out.shape == (4, 20, 20) and out.abs().max() == 0
    pos = torch.tensor([[100.0, 0.0, 0.0]])
    out = rasterize_bev(pos, torch.ones(1, 3), torch.tensor([[1.0, 0, 0, 0]]), torch.ones(1, 1),
                        torch.ones(1, 4), grid)
    assert out.abs().max() == 0


@pytest.mark.parametrize("grid", [BevGrid(), BevGrid(-7.2, 9.2, -6.4, 10.4, 0.4),
                                  BevGrid(-4.8, 6.3, -3.9, 7.2, 0.3)])
def test_pixel_map_agrees_with_to_pixels_and_cell_centres(grid):
    pm = grid.pixel_map()
    a = pm.matrix()  # (u, v) = A @ (x, y, 1)
    xy = np.random.default_rng(0).uniform(-60, 60, (1000, 2))
    uv = grid.to_pixels(xy)
    np.testing.assert_allclose(np.c_[xy, np.ones(len(xy))] @ a.T, uv, rtol=0, atol=1e-9)
    # one float form for NumPy and torch: bit-identical
    assert np.array_equal(np.stack(ego_to_pixel(xy[:, 0], xy[:, 1], *pm), -1), uv)
    t = torch.tensor(xy)
    assert np.array_equal(torch.stack(ego_to_pixel(t[:, 0], t[:, 1], *pm), -1).numpy(), uv)
    # cell (i, j) has its centre at (j + 0.5, i + 0.5)
    xs, ys = grid.cell_centers()
    i, j = np.meshgrid(np.arange(grid.height), np.arange(grid.width), indexing="ij")
    centres = np.stack([xs[i], ys[j]], -1)
    expected = np.stack([j + 0.5, i + 0.5], -1)
    np.testing.assert_allclose(grid.to_pixels(centres), expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(centres @ a[:, :2].T + a[:, 2], expected, rtol=0, atol=1e-9)
    # a window of cells is the exact crop those cells are
    rows, cols = slice(3, grid.height - 2), slice(1, 7)
    sub = grid.window(rows, cols)
    assert sub.shape == (rows.stop - rows.start, cols.stop - cols.start) and sub.crop_of(grid) == (rows, cols)
