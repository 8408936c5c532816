"""The compiled training compositor (composite_kernel.py) vs the torch rasterizer: maps, every
input's gradient, the transmittance stop and the alpha clamp, thread-count independence, selection."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
pytest.importorskip("numba", reason="needs numba (the fast extra)")
from test_rasterizer import random_scene, reference_splat  # noqa: E402

from gaussianbev.nn.rasterizer import rasterize_bev  # noqa: E402
from gaussianbev.runtime.geometry.bev_grid import BevGrid  # noqa: E402


def _render(scene, grid, backend, seed=1, **kw):
    """Map and the gradients of every input for a random cotangent (same one for both backends)."""
    xs = [torch.tensor(a, dtype=torch.float32, requires_grad=True) for a in scene]
    out = rasterize_bev(*xs, grid, backend=backend, **kw)
    g = torch.from_numpy(np.random.default_rng(seed).standard_normal(out.shape).astype(np.float32))
    (out * g).sum().backward()
    return out.detach().numpy(), [x.grad.numpy() for x in xs]


def _assert_close(a, b, rel):
    scale = max(float(np.abs(a).max()), 1e-6)
    assert np.abs(a - b).max() <= rel * scale, (float(np.abs(a - b).max()), scale)


@pytest.mark.parametrize("seed,tile", [(0, 8), (1, 16), (2, 4)])
def test_matches_torch_maps_and_gradients(seed, tile):
    grid = BevGrid(-10.0, 11.0, -9.0, 10.0, 0.5)  # 38 x 42, not a multiple of the tile
    scene = random_scene(np.random.default_rng(seed), 400, 6, grid)
    ref_out, ref_grads = _render(scene, grid, "torch", tile=tile, chunk_elems=1 << 14)
    out, grads = _render(scene, grid, "numba", tile=tile)
    assert np.abs(ref_out).max() > 0.5
    assert np.abs(out - reference_splat(*scene, grid)).max() < 1e-4  # and the brute-force loop
    _assert_close(ref_out, out, 1e-5)
    for name, r, g in zip(("positions", "scales", "rotations", "opacities", "features"), ref_grads, grads):
        assert np.abs(r).max() > 1e-3, name  # a gradient that is there to compare
        _assert_close(r, g, 1e-4)
    assert np.all(grads[0][:, 2] == 0)  # height only orders the gaussians


def test_transmittance_stop_and_clamped_alphas():
    """An opaque stack (T reaches the 1e-4 stop; raw alphas above 0.99 are clamped, no gradient)."""
    grid = BevGrid(-3.0, 3.0, -3.0, 3.0, 0.5)
    rng = np.random.default_rng(3)
    m = 60
    pos = np.concatenate([rng.normal(0, 0.3, (m, 2)), rng.uniform(-1, 1, (m, 1))], -1)
    scene = (pos, rng.uniform(0.5, 1.0, (m, 3)), rng.normal(size=(m, 4)), rng.uniform(0.9, 1.0, (m, 1)),
             rng.normal(size=(m, 4)))
    scene[3][:5] = 1.0  # raw alpha 1 at the centre: clamped to 0.99
    ref_out, ref_grads = _render(scene, grid, "torch")
    out, grads = _render(scene, grid, "numba")
    _assert_close(ref_out, out, 1e-5)
    for r, g in zip(ref_grads, grads):
        _assert_close(r, g, 1e-4)


def test_results_do_not_depend_on_thread_count_and_torch_keeps_its_count():
    """numba's OpenMP pool shares torch's libgomp; its start must not change torch's thread count."""
    code = (
        "import hashlib, sys, numpy as np, torch; sys.path.insert(0, 'tests')\n"
        "from test_rasterizer import random_scene\n"
        "from test_composite_kernel import _render\n"
        "from gaussianbev.runtime.geometry.bev_grid import BevGrid\n"
        "torch.set_num_threads(int(sys.argv[1]))\n"
        "g = BevGrid(-10.0, 10.0, -10.0, 10.0, 0.5)\n"
        "out, grads = _render(random_scene(np.random.default_rng(5), 300, 4, g), g, 'numba')\n"
        "digest = hashlib.sha256(b''.join(a.tobytes() for a in [out] + grads)).hexdigest()\n"
        "sys.stdout.write(digest + ' ' + str(torch.get_num_threads()))\n"
    )
    root = Path(__file__).resolve().parent.parent
    runs = {n: subprocess.run([sys.executable, "-c", code, str(n)], capture_output=True, text=True, check=True,
                              cwd=root).stdout for n in (1, 2)}
    (d1, n1), (d2, n2) = runs[1].split(), runs[2].split()
    assert len(d1) == 64 and d1 == d2
    assert (n1, n2) == ("1", "2")


def test_backend_selection_and_errors():
    grid = BevGrid(-2.0, 2.0, -2.0, 2.0, 0.5)
    scene = random_scene(np.random.default_rng(0), 10, 2, grid)
    xs64 = [torch.tensor(a) for a in scene]
    assert torch.equal(rasterize_bev(*xs64, grid), rasterize_bev(*xs64, grid, backend="torch"))  # auto: float64
    with pytest.raises(ValueError, match="float32 CPU"):
        rasterize_bev(*xs64, grid, backend="numba")
    with pytest.raises(ValueError, match="auto, torch or numba"):
        rasterize_bev(*xs64, grid, backend="cuda")
