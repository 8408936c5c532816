"""`gbev infer` pictures of frames with ground truth (gt/<frame>.npz) get the `truth` panel `gbev demo`
draws, in the local run, BatchRun and the Ray worker alike; frames without it keep today's picture; a gt
file added, changed or removed makes a rerun recompute instead of skipping a stale picture."""

from __future__ import annotations

import os
import warnings

import cv2
import numpy as np
import pytest

from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.scene.gt_utils import crop_gt
from gaussianbev.runtime.scene.scene_format import read_gt, write_gt


def _gt(grid: BevGrid, seed: int) -> dict:
    """Ground truth on `grid`: a road band, a lane line and two objects, at seeded places."""
    rng = np.random.default_rng(seed)
    masks = np.zeros((4, *grid.shape), np.uint8)
    r = int(rng.integers(2, grid.height - 6))
    masks[2, r:r + 5] = 1  # drivable area
    masks[3, r + 2] = 1  # lane boundary
    masks[0, rng.integers(0, grid.height, 3), rng.integers(0, grid.width, 3)] = 1  # vehicle cells
    masks[1, 1, 1] = 1  # a pedestrian cell
    return {"masks": masks, "grid": grid.as_array()}


def _infer(scene, out, model_dir, *extra):
    return ["infer", "--scene-dir", scene, "--out", out, "--model", model_dir, "--splat", "numpy", "--threads", "1",
            *extra]


@pytest.fixture()
def scene_with_gt(tmp_path, write_scene, exported):
    """3 frames; ground truth for 000000 on a grid larger than the model's (cropped) and for 000001 on the
    model's own; none for 000002."""
    scene = tmp_path / "scene"
    write_scene(scene, 3)
    grid = Pipeline.open(exported.model_dir, threads=1, splat="numpy").grid
    big = BevGrid(grid.x_min - 4 * grid.resolution, grid.x_max + 2 * grid.resolution, grid.y_min - 6 * grid.resolution,
                  grid.y_max, grid.resolution)
    (scene / "gt").mkdir()
    write_gt(scene / "gt" / "000000.npz", _gt(big, 1))
    write_gt(scene / "gt" / "000001.npz", _gt(grid, 2))
    return scene


def _demo_pictures(scene, model_dir) -> dict[str, np.ndarray]:
    """Each frame's picture as `gbev demo` draws it: BevResult.render(images, gt cropped to the grid, title)."""
    pipe = Pipeline.open(model_dir, threads=1, splat="numpy")
    out = {}
    for fr in pipe.stream(scene, keep_images=True):
        path = scene / "gt" / f"{fr.frame_id}.npz"
        gt = crop_gt(read_gt(path), pipe.grid) if path.exists() else None
        out[fr.frame_id] = fr.result.render(fr.images, gt, title=f"frame {fr.frame_id}")
    return out


def test_infer_draws_the_demos_truth_panel_where_ground_truth_is(scene_with_gt, exported, tmp_path, run_cli):
    code, _, err = run_cli(_infer(scene_with_gt, tmp_path / "out", exported.model_dir))
    assert code == 0, err
    want = _demo_pictures(scene_with_gt, exported.model_dir)
    for frame in ("000000", "000001", "000002"):
        got = cv2.imread(str(tmp_path / "out" / f"{frame}.png"))
        assert got.shape == want[frame].shape and np.array_equal(got, want[frame]), frame
    # prediction | truth | cameras with gt, prediction | cameras without: wider by one BeV panel and a gap
    assert want["000000"].shape == want["000001"].shape
    assert want["000000"].shape[1] - want["000002"].shape[1] > want["000002"].shape[0] // 2


def test_without_mosaic_the_truth_panel_is_still_drawn(scene_with_gt, exported, tmp_path, run_cli):
    code, _, err = run_cli(_infer(scene_with_gt, tmp_path / "out", exported.model_dir, "--no-mosaic",
                                  "--frame-range", "0:1"))
    assert code == 0, err
    pipe = Pipeline.open(exported.model_dir, threads=1, splat="numpy")
    fr = next(iter(pipe.stream(scene_with_gt, frames=[0])))
    want = fr.result.render(None, crop_gt(read_gt(scene_with_gt / "gt" / "000000.npz"), pipe.grid),
                            title="frame 000000")
    assert np.array_equal(cv2.imread(str(tmp_path / "out" / "000000.png")), want)


def test_ground_truth_added_changed_or_removed_makes_a_rerun_recompute(scene_with_gt, exported, tmp_path, run_cli):
    out = tmp_path / "out"
    args = _infer(scene_with_gt, out, exported.model_dir, "--frame-range", "0:1")
    assert run_cli(args)[0] == 0
    code, stdout, _ = run_cli(args)
    assert code == 0 and "1 skipped" in stdout  # same ground truth: done
    gt = scene_with_gt / "gt" / "000000.npz"
    st = os.stat(gt)
    os.utime(gt, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # rewritten (same size)
    code, _, err = run_cli(args)
    assert code == 2 and "000000.png: made with other ground truth of frame 000000 (gt/000000.npz changed since)" in err
    gt.unlink()
    code, _, err = run_cli(args)
    assert code == 2 and "(gt/000000.npz removed since)" in err
    assert run_cli(args + ["--overwrite"])[0] == 0
    write_gt(gt, _gt(BevGrid.from_array(read_gt(scene_with_gt / "gt" / "000001.npz")["grid"]), 3))
    code, _, err = run_cli(args)
    assert code == 2 and "(gt/000000.npz added since, or the output is from a gbev that drew no truth panel)" in err


def test_ground_truth_on_another_grid_is_left_out_with_one_warning(scene_with_gt, exported, tmp_path, run_cli):
    odd = BevGrid(-7.0, 7.0, -7.0, 7.0, 0.7)  # no exact crop of it is the model's grid
    for frame in ("000000", "000001"):
        write_gt(scene_with_gt / "gt" / f"{frame}.npz", _gt(odd, 4))
    code, stdout, err = run_cli(_infer(scene_with_gt, tmp_path / "out", exported.model_dir, "--frame-range", "0:2"))
    assert code == 0 and stdout.startswith("2 frames in "), err
    lines = [ln for ln in err.splitlines() if "truth panel" in ln]
    assert len(lines) == 1 and lines[0].startswith(f"warning: {scene_with_gt / 'gt' / '000000.npz'}: "
                                                   "the model's BeV grid")
    assert lines[0].endswith(f"the pictures of {scene_with_gt} are drawn without a truth panel")
    want = _demo_pictures_without_gt(scene_with_gt, exported.model_dir)
    assert np.array_equal(cv2.imread(str(tmp_path / "out" / "000001.png")), want)


def _demo_pictures_without_gt(scene, model_dir) -> np.ndarray:
    pipe = Pipeline.open(model_dir, threads=1, splat="numpy")
    fr = next(iter(pipe.stream(scene, frames=[1], keep_images=True)))
    return fr.result.render(fr.images, None, title="frame 000001")


def test_the_ray_path_draws_the_same_picture(scene_with_gt, exported, tmp_path, run_cli):
    """`gbev infer --ray` on a local Ray instance: each actor's files equal the local run's byte for byte."""
    ray = pytest.importorskip("ray", reason="gbev infer --ray needs the ray extra")
    pytest.importorskip("ray.data", reason="gbev infer --ray needs Ray Data")
    code, _, err = run_cli(_infer(scene_with_gt, tmp_path / "local", exported.model_dir))
    assert code == 0, err
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # Ray Data's own, on its first DataContext
            code, _, err = run_cli(["infer", "--scene-dir", scene_with_gt, "--out", tmp_path / "ray", "--model",
                                    exported.model_dir, "--splat", "numpy", "--ray", "--ray-workers", "1"])
    finally:
        ray.shutdown()
    assert code == 0, err
    for frame in ("000000", "000001", "000002"):
        assert (tmp_path / "ray" / f"{frame}.png").read_bytes() == (tmp_path / "local" / f"{frame}.png").read_bytes()
    with_gt, without = (cv2.imread(str(tmp_path / "ray" / f"{f}.png")) for f in ("000000", "000002"))
    assert with_gt.shape[1] - without.shape[1] > without.shape[0] // 2  # the truth panel
