"""NumPy and numba splatters vs the torch rasterizer: parity, input hygiene, backend selection."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
from gaussianbev.nn.rasterizer import rasterize_bev
from gaussianbev.runtime.errors import UserError, install_hint
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.splat import get_splatter
from gaussianbev.runtime.splat.numpy_backend import splat_bev
from gaussianbev.runtime.splat.workload import benchmark, bound_seconds, canonical_workload, matmul_rate

HAS_NUMBA = importlib.util.find_spec("numba") is not None
needs_numba = pytest.mark.skipif(not HAS_NUMBA, reason="numba not installed (gaussianbev[fast])")

SMALL = BevGrid(-10.0, 10.0, -12.0, 12.0, 0.5)  # 40 x 48, not a multiple of the 16-cell tile


def random_scene(seed, m=300, c=8, grid=SMALL, margin=3.0):
    rng = np.random.default_rng(seed)
    pos = np.stack([rng.uniform(grid.x_min - margin, grid.x_max + margin, m),
                    rng.uniform(grid.y_min - margin, grid.y_max + margin, m), rng.uniform(-2, 3, m)], -1)
    sca = np.abs(rng.normal(size=(m, 3))) + 0.1
    rot = rng.normal(size=(m, 4))
    opa = rng.uniform(0, 1, (m, 1))
    fea = rng.normal(size=(m, c))
    return [a.astype(np.float32) for a in (pos, sca, rot, opa, fea)]


def torch_bev(arrays, grid, dtype=torch.float32):
    with torch.no_grad():
        return rasterize_bev(*[torch.tensor(a, dtype=dtype) for a in arrays], grid).float().numpy()


def backends():
    return ["numpy"] + (["numba"] if HAS_NUMBA else [])


@pytest.mark.parametrize("backend", backends())
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_torch_on_random_scenes(backend, seed):
    scene = random_scene(seed)
    ref = torch_bev(scene, SMALL)
    bev, stats = get_splatter(backend)(*scene, SMALL)
    assert bev.dtype == np.float32 and bev.shape == ref.shape == (8, 40, 48)
    assert np.abs(bev - ref).max() < 1e-4 * max(1.0, np.abs(ref).max())
    assert stats.n_input == 300 and stats.n_dropped == 0
    assert 0 < stats.n_culled_outside < 100  # the margin puts some squares off the grid
    assert stats.pairs_composited > 10_000


def test_matches_torch_on_generator_output():
    from gaussianbev.config import get_preset
    from gaussianbev.data.synth.rig import make_rig
    from gaussianbev.nn.generator import GaussianGenerator

    torch.manual_seed(0)
    cfg = get_preset("tiny")
    gen = GaussianGenerator(cfg).eval()
    cams = make_rig(cfg.input_w, cfg.input_h)
    k = torch.tensor(np.stack([c.K for c in cams]), dtype=torch.float32)
    t = torch.tensor(np.stack([c.cam2ego for c in cams]), dtype=torch.float32)
    with torch.no_grad():
        g, _ = gen(torch.randn(len(cams), 3, cfg.input_h, cfg.input_w), k, t)
        ref = rasterize_bev(*g, cfg.bev).numpy()
    arrays = [x.numpy() for x in g]
    assert np.abs(ref).max() > 0.1
    for name in backends():
        bev, stats = get_splatter(name)(*arrays, cfg.bev)
        assert np.abs(bev - ref).max() < 1e-4 * max(1.0, np.abs(ref).max()), name
        assert stats.n_dropped == 0 and stats.pairs_composited > 1000


@pytest.mark.parametrize("backend", backends())
def test_empty_input(backend):
    bev, stats = get_splatter(backend)(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)),
                                       np.zeros((0, 1)), np.zeros((0, 5), np.float32), SMALL)
    assert bev.shape == (5, 40, 48) and not bev.any()
    assert stats.n_input == 0 and stats.pairs_composited == 0


@pytest.mark.parametrize("backend", backends())
def test_bad_gaussians_are_dropped_counted_and_never_propagated(backend):
    scene = random_scene(2, m=60)
    clean = [a[:50] for a in scene]
    pos, sca, rot, opa, fea = (a.copy() for a in scene)
    pos[50:] = pos[:10]
    sca[50:] = sca[:10]
    pos[50, 0], sca[51, 1], rot[52, 2], opa[53, 0], fea[54, 3] = np.nan, np.inf, np.nan, np.nan, -np.inf
    rot[55] = 0.0  # zero quaternion: finite, but no rotation (degenerate)
    opa[56, 0], opa[57, 0] = 0.0, -0.5  # non-positive opacity
    pos[58, 1] = 1e30  # far outside
    pos[59, 0] = -np.inf
    bev, stats = get_splatter(backend)(pos, sca, rot, opa, fea, SMALL)
    assert np.isfinite(bev).all()
    ref, ref_stats = splat_bev(*clean, SMALL)
    assert np.abs(bev - ref).max() < 1e-5
    assert stats.n_dropped_nonfinite == 6
    assert stats.n_dropped_degenerate == 3
    assert stats.n_culled_outside == ref_stats.n_culled_outside + 1
    assert stats.pairs_composited == ref_stats.pairs_composited


@pytest.mark.parametrize("backend", backends())
def test_zero_and_huge_scales(backend):
    grid = BevGrid(-4.0, 4.0, -4.0, 4.0, 0.5)
    pos = np.array([[1.25, -1.25, 1.0], [0.0, 0.0, 0.0], [10.0, 3.0, -1.0]], np.float32)
    sca = np.array([[0.0, 0.0, 0.0], [1e30, 1e30, 1e30], [1e15, 1.0, 1.0]], np.float32)
    rot = np.array([[1, 0, 0, 0]] * 3, np.float32)
    opa = np.array([[0.9], [0.5], [0.3]], np.float32)
    fea = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]], np.float32)
    bev, stats = get_splatter(backend)(pos, sca, rot, opa, fea, grid)
    ref = torch_bev([pos, sca, rot, opa, fea], grid, torch.float64)  # float32 torch overflows det
    assert np.abs(bev - ref).max() < 1e-5
    # zero scale: the 0.3 px^2 low-pass still renders it at its cell, alpha = 0.9 at the centre
    assert bev[0, 5, 10] == pytest.approx(0.9, abs=1e-6)
    assert bev[0, 5, 11] == pytest.approx(0.9 * np.exp(-0.5 / 0.3), abs=1e-6)
    # huge scales flood the whole grid with their opacity, behind the higher ones
    assert bev[1, 0, 0] == pytest.approx(0.5, abs=1e-6)
    assert bev[1, 5, 10] == pytest.approx(0.5 * 0.1, abs=1e-6)
    # a needle 1e15 m long in x from outside the grid still covers its columns, bounded by the grid
    assert bev[0, 0, 3] > 0.1 and bev[0, 15, 3] > 0.1
    assert stats.n_dropped == 0 and stats.n_culled_outside == 0


def test_backend_selection():
    assert get_splatter("numpy") is splat_bev
    auto = get_splatter("auto")
    assert auto.__name__ == ("splat_bev_numba" if HAS_NUMBA else "splat_bev")
    with pytest.raises(UserError, match="unknown splatter backend 'cuda'"):
        get_splatter("cuda")


def test_numba_missing_gives_install_hint():
    # A fresh interpreter where importing numba fails, as on an install without gaussianbev[fast].
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "from gaussianbev.runtime.splat import get_splatter\n"
        "from gaussianbev.runtime.errors import UserError\n"
        "assert get_splatter('auto').__name__ == 'splat_bev'\n"
        "try:\n    get_splatter('numba')\nexcept UserError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "splatter backend 'numba' needs numba: " + install_hint("fast")


@needs_numba
def test_numba_matches_numpy_on_canonical_workload():
    wl = canonical_workload(seed=0)
    ref, ref_stats = splat_bev(*wl.arrays(), wl.grid)
    bev, stats = get_splatter("numba")(*wl.arrays(), wl.grid)
    assert np.abs(bev - ref).max() < 1e-4
    assert stats == ref_stats
    assert abs(stats.pairs_composited - 1_295_784) < 100  # P of the seed-0 workload


@needs_numba
def test_numba_cache_dir_is_a_user_cache(tmp_path):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    env.pop("NUMBA_CACHE_DIR", None)
    code = ("from gaussianbev.runtime.splat import get_splatter\n"
            "assert get_splatter('auto').__name__ == 'splat_bev_numba'\n"
            "import numba; print(numba.config.CACHE_DIR)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip() == str(tmp_path / "gaussianbev" / "numba")


@needs_numba
def test_numba_cache_dir_is_a_user_cache_even_if_numba_was_imported_first(tmp_path):
    """numba reads NUMBA_CACHE_DIR at its own import: the cache must still leave the install dir."""
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    env.pop("NUMBA_CACHE_DIR", None)
    code = ("import numba\n"
            "from gaussianbev.runtime.splat.numba_backend import splat_bev_numba\n"
            "from gaussianbev.runtime.splat.workload import canonical_workload\n"
            "wl = canonical_workload(0, m=50, c=16)\n"
            "splat_bev_numba(*wl.arrays(), wl.grid)\n"
            "print(numba.config.CACHE_DIR)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    cache = tmp_path / "gaussianbev" / "numba"
    assert out.stdout.strip() == str(cache)
    assert any(cache.rglob("numba_backend._tile-*.nbi"))


@needs_numba
@pytest.mark.parametrize("temp", ["usable", "unusable"])
def test_a_cache_that_cannot_be_written_never_puts_numba_files_in_the_package(tmp_path, temp):
    """With the user cache read-only numba fell back to runtime/splat/__pycache__ (18 files,
    and a 12 s recompile each run). It goes to a private temp dir, or runs uncached where there is none."""
    from gaussianbev.runtime.splat import numba_backend

    (tmp_path / "cache").write_text("a file where the cache dir would be: no user (root included) writes there")
    (tmp_path / "tmp").mkdir()
    pycache = Path(numba_backend.__file__).parent / "__pycache__"

    def numba_files() -> set[str]:
        return {p.name for p in pycache.glob("*.nb[ic]")} if pycache.is_dir() else set()

    before = numba_files()
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"), TMPDIR=str(tmp_path / "tmp"))
    env.pop("NUMBA_CACHE_DIR", None)
    code = ("import tempfile\n"
            + (f"tempfile.tempdir = {str(tmp_path / 'cache')!r}\n" if temp == "unusable" else "")
            + "from gaussianbev.runtime.splat import numba_backend as nb\n"
            "assert nb._clip(1.0) == 1.0\n"
            "print(nb.CACHE_DIR, nb.CACHE)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    private = tmp_path / "tmp" / f"gaussianbev-numba-{os.getuid()}"
    if temp == "usable":
        assert out.stdout.split() == [str(private), "True"]
        assert any(private.rglob("numba_backend._clip-*.nbi")) and private.stat().st_mode & 0o777 == 0o700
    else:
        assert out.stdout.split() == ["None", "False"]
        assert not any((tmp_path / "tmp").iterdir())
    assert numba_files() == before


def test_workload_and_bound():
    wl = canonical_workload(seed=0)
    assert wl.features.shape == (10_080, 128) and wl.grid.shape == (200, 200)
    assert all(a.dtype == np.float32 for a in wl.arrays())
    np.testing.assert_allclose(np.linalg.norm(wl.rotations, axis=1), 1.0, atol=1e-6)
    assert wl.scales.min() >= 0.2 and -2 <= wl.positions[:, 2].min() and wl.positions[:, 2].max() <= 3
    again = canonical_workload(seed=0)
    assert all(np.array_equal(a, b) for a, b in zip(wl.arrays(), again.arrays()))
    rate = matmul_rate(seconds=0.05, n=128)
    assert 1e8 < rate < 1e14
    assert bound_seconds(1000, 128, 256e9) == pytest.approx(1e-6)


@pytest.mark.parametrize("backend", backends())
def test_out_buffer_is_filled_in_place(backend):
    scene = random_scene(3, m=80)
    fresh, _ = get_splatter(backend)(*scene, SMALL)
    out = np.full((8, 40, 48), np.nan, np.float32)
    bev, _ = get_splatter(backend)(*scene, SMALL, out=out)
    assert bev is out and np.array_equal(out, fresh)
    with pytest.raises(ValueError, match=r"out must be a C-contiguous float32 array of shape \(8, 40, 48\)"):
        get_splatter(backend)(*scene, SMALL, out=np.zeros((8, 48, 40), np.float32))


def test_benchmark_reports_bound_and_ratio():
    r = benchmark("numpy", repeats=1, rate_seconds=0.05)
    assert r["backend"] == "splat_bev" and r["pairs"] == 1_295_784
    assert r["bound_s"] == pytest.approx(2 * r["pairs"] * 128 / r["rate_flops"])
    assert r["ratio"] == pytest.approx(r["time_s"] / r["bound_s"])


@pytest.mark.parametrize("backend", backends())
def test_alpha_threshold_edge_agrees_with_torch(backend):
    """Opacity exactly 1/255 (float32) at a cell centre composites there; just below it never does."""
    grid = BevGrid(-2.0, 2.0, -2.0, 2.0, 0.5)
    edge = np.float32(1 / 255)
    pos = np.array([[0.25, 0.25, 1.0], [-0.75, -0.75, 0.0]], np.float32)  # both on cell centres
    sca = np.full((2, 3), 0.1, np.float32)
    rot = np.array([[1, 0, 0, 0]] * 2, np.float32)
    opa = np.array([[edge], [np.nextafter(edge, np.float32(0))]], np.float32)
    fea = np.array([[1.0], [1.0]], np.float32)
    bev, stats = get_splatter(backend)(pos, sca, rot, opa, fea, grid)
    ref = torch_bev([pos, sca, rot, opa, fea], grid)
    assert np.array_equal(bev, ref)
    assert bev[0, 3, 3] == edge and bev[0, 5, 5] == 0 and stats.pairs_composited == 1


def test_grid_not_a_multiple_of_the_tiles_matches_torch():
    grid = BevGrid(-10.0, 10.5, -12.0, 10.5, 0.5)  # 41 x 45: neither the 8- nor the 16-cell tile divides it
    scene = random_scene(4, m=200, grid=grid)
    ref = torch_bev(scene, grid)
    for name in backends():
        bev, _ = get_splatter(name)(*scene, grid)
        assert bev.shape == ref.shape == (8,) + grid.shape
        assert np.abs(bev - ref).max() < 1e-4 * max(1.0, np.abs(ref).max()), name


@pytest.mark.parametrize("backend", backends())
def test_opacity_below_alpha_min_is_never_listed_or_composited(backend):
    scene = random_scene(5, m=50)
    scene[3][:25] = np.float32(1 / 255) * np.float32(0.999)  # half the gaussians: opacity < ALPHA_MIN
    bev, stats = get_splatter(backend)(*scene, SMALL)
    ref, ref_stats = splat_bev(*[a[25:] for a in scene], SMALL)
    assert np.abs(bev - ref).max() < 1e-5 and stats.pairs_composited == ref_stats.pairs_composited
    assert stats.n_dropped == 0  # not dropped, just never composited


@needs_numba
@pytest.mark.parametrize("c", [20, 48])
def test_numba_matches_numpy_for_opacities_above_one_and_any_channel_count(c):
    """The compiled kernel clamps far powers per gaussian (at ln(ALPHA_MIN / opacity) - 1) and works in
    blocks of 16 channels: neither may change a pixel, even for opacities far above 1."""
    scene = random_scene(7, m=250, c=c)
    scene[3] = (scene[3] * np.float32(40.0)) ** 3  # up to 64,000
    ref, ref_stats = splat_bev(*scene, SMALL)
    bev, stats = get_splatter("numba")(*scene, SMALL)
    assert np.abs(bev - ref).max() < 1e-4 * max(1.0, np.abs(ref).max())
    assert stats == ref_stats


@pytest.mark.parametrize("backend", backends())
def test_threads_argument_gives_the_same_map(backend):
    scene = random_scene(6)
    one, s1 = get_splatter(backend)(*scene, SMALL, threads=1)
    two, s2 = get_splatter(backend)(*scene, SMALL, threads=2)
    assert np.array_equal(one, two) and s1 == s2
    if backend == "numba":
        import numba

        before = numba.get_num_threads()
        get_splatter(backend)(*scene, SMALL, threads=1)
        assert numba.get_num_threads() == before  # restored after the call


def test_blas_threads_is_set_and_restored():
    from gaussianbev.runtime.splat.numpy_backend import _openblas_threads_api, blas_threads

    api = _openblas_threads_api()
    with blas_threads(1) as n:
        assert n is None if api is None else n == 1
        with blas_threads(1):  # re-entrant (a splat inside a measurement)
            pass
    if api is not None:
        before = api[0]()
        with blas_threads(2) as n:
            assert n >= 1  # OpenBLAS caps it at its own maximum
        assert api[0]() == before


def test_matmul_rate_single_thread_and_benchmark_threads():
    rate1 = matmul_rate(seconds=0.05, n=128, threads=1)
    assert 1e8 < rate1 < 1e14
    r = benchmark("numpy", repeats=1, rate_seconds=0.05, threads=1)
    assert r["threads"] == 1 and r["rate_flops_per_core"] == r["rate_flops"]
    assert r["cpu_s"] > 0


def test_bound_rate_is_never_below_threads_times_one_thread():
    from gaussianbev.runtime.splat.workload import bound_rate

    r = bound_rate(seconds=0.05, n=128, threads=2)
    assert r["threads"] == 2 and r["rate"] >= 2 * r["one_thread"] and r["rate"] >= r["measured"]
    assert r["per_thread"] == pytest.approx(r["rate"] / 2)
    assert r["contended"] == (r["measured"] / 2 < 0.5 * r["one_thread"])



@needs_numba
def test_both_backends_project_the_same_record():
    from gaussianbev.runtime.splat import numba_backend, numpy_backend
    from gaussianbev.runtime.splat.contract import COL_POWER_FLOOR, COL_RADIUS, RECORD_COLS, as_inputs

    scene = random_scene(0)
    fp = numpy_backend.project(*scene, SMALL)
    pos, sca, rot, opa, fea = as_inputs(*scene)
    status, geo, _, _ = numba_backend.project(pos, sca, rot, opa, fea, *SMALL.pixel_map(), *SMALL.shape)
    keep = np.flatnonzero(status == 0)
    rec = geo[keep[np.argsort(-pos[keep, 2], kind="stable")]].astype(np.float32)  # compositing order
    assert fp.geom.shape == rec.shape and rec.shape[1] == RECORD_COLS
    np.testing.assert_allclose(rec[:, :COL_POWER_FLOOR], fp.geom[:, :COL_POWER_FLOOR], rtol=1e-6)
    assert np.array_equal(rec[:, COL_RADIUS], fp.geom[:, COL_RADIUS])
    np.testing.assert_allclose(rec[:, COL_POWER_FLOOR], fp.geom[:, COL_POWER_FLOOR], rtol=1e-6)
