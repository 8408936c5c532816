"""nuScenes support, tested without the real dataset.

Three synthetic frames are written as a nuScenes-format dataset (tables, images, LIDAR_TOP sweeps,
map expansion), loaded through the real devkit and the adapter, and the adapter's ground truth,
calibration and LiDAR depth are compared with the synthetic world's own. The third frame's sweep is
taken after the ego moved (0.8 m, 0.1 m, 1.5 degrees), so the motion-compensated projection and the
choice of BeV reference frame are tested too. The devkit itself serves as an oracle where it can:
its Box transforms, its map_pointcloud_to_image and its map geometry.
"""

from __future__ import annotations

import pickle
import shutil
import sys

import cv2
import numpy as np
import pytest

pytest.importorskip("nuscenes")
pytest.importorskip("shapely")

from gaussianbev.data.nuscenes.adapter import NuScenesFrames
from gaussianbev.data.nuscenes.convert import convert_to_scene_dirs
from gaussianbev.data.nuscenes.tables import CAMERA_CHANNELS
from gaussianbev.data.nuscenes.writer import SceneSpec, write_nuscenes
from gaussianbev.data.synth import SynthParams, make_frame
from gaussianbev.data.synth.rig import make_rig
from gaussianbev.data.synth.roads import region_cells
from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.bev_grid import CLASSES, BevGrid
from gaussianbev.runtime.geometry.transforms import invert_pose, transform_points
from gaussianbev.runtime.scene.scene_format import SceneDir, decode_image

W, H = 192, 108
MOTION = (0.8, 0.1, np.radians(1.5))  # ego motion from the exposures to the sweep, scene 2
VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    params = SynthParams(width=W, height=H)
    made = [make_frame(0, i, params) for i in range(3)]  # seed 0: junctions, crossings, all 4 tokens
    root = tmp_path_factory.mktemp("nuscenes")
    scenes = [SceneSpec(2, "boston-seaport"), SceneSpec(1, "singapore-onenorth", MOTION)]
    info = write_nuscenes(root, [m[:2] for m in made], make_rig(W, H), scenes, VERSION)
    return root, made, info


@pytest.fixture(scope="module")
def frames(dataset):
    return NuScenesFrames(dataset[0], VERSION)


@pytest.fixture(scope="module")
def frames_cam_ref(dataset):
    return NuScenesFrames(dataset[0], VERSION, ref_channel="CAM_FRONT")


def _edge_cells(mask: np.ndarray) -> np.ndarray:
    m = mask.astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    return cv2.dilate(m, k) != cv2.erode(m, k)


def _compare_masks(got: np.ndarray, ref: np.ndarray, where: str) -> dict:
    ious = {}
    for c, name in enumerate(CLASSES):
        a, b = got[c] > 0, ref[c] > 0
        union = (a | b).sum()
        ious[name] = (a & b).sum() / union if union else 1.0
        off_edge = (a ^ b) & ~_edge_cells(b)
        assert not off_edge.any(), f"{where} {name}: {off_edge.sum()} cells differ away from the mask edges"
        assert ious[name] > 0.95, f"{where} {name}: IoU {ious[name]:.4f}"
    return ious


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def test_devkit_loads_the_written_dataset(dataset):
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.nuscenes import NuScenes

    root, made, info = dataset
    nusc = NuScenes(version=VERSION, dataroot=str(root), verbose=False)
    assert [s["name"] for s in nusc.scene] == info["scenes"] == ["synth-0000", "synth-0001"]
    assert len(nusc.sample) == 3 and len(nusc.sample_annotation) == sum(len(m[0].objects) for m in made)
    sample = nusc.get("sample", info["samples"][0]["token"])
    assert set(sample["data"]) == set(CAMERA_CHANNELS) | {"LIDAR_TOP"}
    path, boxes, k = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
    assert path.endswith(".jpg") and k.shape == (3, 3) and len(boxes) > 0
    for loc in ("boston-seaport", "singapore-onenorth"):
        m = NuScenesMap(dataroot=str(root), map_name=loc)
        assert len(m.drivable_area) >= 1 and len(m.road_divider) + len(m.lane_divider) > 0


def test_calibration_matches_the_rig(frames):
    rig = make_rig(W, H)
    assert frames.frame_ids == ["synth-0000/000000", "synth-0000/000001", "synth-0001/000000"]
    for i in range(len(frames)):
        cal = frames.calib(i)
        assert cal.names == list(CAMERA_CHANNELS)
        np.testing.assert_allclose(cal.intrinsics(), np.stack([c.K for c in rig]), atol=1e-9)
        np.testing.assert_allclose(cal.cam2ego(), np.stack([c.cam2ego for c in rig]), atol=1e-9)
        assert all((c.width, c.height) == (W, H) for c in cal.cameras)
    assert frames.calib(0) is frames.calib(1)  # one calibrated_sensor per channel and scene


def test_is_a_frame_source(frames):
    from gaussianbev.runtime.scene.frames import FrameSource

    assert isinstance(frames, FrameSource)
    assert frames.gt_where(2) == f"synth-0001/000000 ground truth (nuScenes {VERSION} sample {frames.sample_token(2)})"


def test_images_are_the_rendered_ones(frames, dataset):
    made = dataset[1]
    for i in range(len(frames)):
        imgs = frames.load_images(i)
        for img, path, ref in zip(imgs, frames.image_paths(i), made[i][1].images):
            assert np.array_equal(img, decode_image(path))
            assert np.abs(img.astype(int) - ref).mean() < 3  # JPEG q92


def test_ground_truth_equals_the_synthetic_worlds(frames, frames_cam_ref, dataset):
    made = dataset[1]
    # Frames 0 and 1: sweep and exposures share the ego pose. Frame 2: its CAM_FRONT ego pose is the render's.
    for src, i in ((frames, 0), (frames, 1), (frames_cam_ref, 2)):
        gt, ref = src.load_gt(i), made[i][2]
        assert set(gt) == set(ref)
        ious = _compare_masks(gt["masks"], ref["masks"], f"frame {i}")
        for name in ("vehicle", "pedestrian", "drivable_area"):
            assert ious[name] == 1.0, (i, ious)
        # Lane boundaries: the same cell rule on both sides, so every synthetic cell is found. The map
        # writer cuts a divider where another road's polygon begins, the synthetic GT drops the cells
        # that polygon covers: the cut line still meets the diamond of the cell around its end (a
        # few cells per junction, all covered by the other road).
        lane = CLASSES.index("lane_boundary")
        extra = (gt["masks"][lane] > 0) & ~(ref["masks"][lane] > 0)
        assert not ((ref["masks"][lane] > 0) & ~(gt["masks"][lane] > 0)).any(), i
        assert not (extra & ~(gt["masks"][CLASSES.index("drivable_area")] > 0)).any(), i
        assert extra.sum() <= 8 and ious["lane_boundary"] >= 0.995, (i, extra.sum(), ious)
        assert ref["masks"][1].sum() > 0 and ref["masks"][0].sum() > 100
        np.testing.assert_array_equal(gt["instance"], ref["instance"])
        np.testing.assert_array_equal(gt["visibility"], ref["visibility"])
        np.testing.assert_allclose(gt["center"], ref["center"], atol=1e-3)
        np.testing.assert_allclose(gt["offset"], ref["offset"], atol=1e-3)
        np.testing.assert_array_equal(gt["obj_class"], ref["obj_class"])
        np.testing.assert_array_equal(gt["obj_vis_token"], ref["obj_vis_token"])
        np.testing.assert_allclose(gt["obj_box"][:, :6], ref["obj_box"][:, :6], atol=1e-4)
        np.testing.assert_allclose(_wrap(gt["obj_box"][:, 6] - ref["obj_box"][:, 6]), 0, atol=1e-5)
        np.testing.assert_array_equal(gt["grid"], BevGrid().as_array())
    assert set(np.unique(made[0][2]["obj_vis_token"])) == {1, 2, 3, 4}


def test_lidar_reference_frame_is_the_sweeps_ego_pose(frames, dataset):
    """Frame 2 with the default LIDAR_TOP reference: the synthetic boxes seen from the moved ego."""
    ref = dataset[1][2][2]["obj_box"].astype(np.float64)
    m = np.eye(4)
    c, s = np.cos(MOTION[2]), np.sin(MOTION[2])
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = MOTION[:2]
    expect = transform_points(invert_pose(m), ref[:, :3])
    got = frames.boxes(2)
    np.testing.assert_allclose(got[:, :3], expect, atol=1e-6)
    np.testing.assert_allclose(_wrap(got[:, 6] - (ref[:, 6] - MOTION[2])), 0, atol=1e-6)


def test_boxes_match_the_devkits_box_transform(frames, dataset):
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion

    nusc = NuScenes(version=VERSION, dataroot=str(dataset[0]), verbose=False)
    for i in (0, 2):
        s = frames.samples[i]
        pose = nusc.get("ego_pose",
                        nusc.get("sample_data", nusc.get("sample", s.token)["data"]["LIDAR_TOP"])["ego_pose_token"])
        mine = frames.boxes(i)
        for k, token in enumerate(s.ann_tokens):
            box = nusc.get_box(token)
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            np.testing.assert_allclose(mine[k, :2], box.center[:2], atol=1e-9)
            np.testing.assert_allclose(mine[k, 2] + mine[k, 5] / 2, box.center[2], atol=1e-9)
            np.testing.assert_allclose(mine[k, 3:6], box.wlh[[1, 0, 2]], atol=1e-9)
            assert abs(_wrap(mine[k, 6] - box.orientation.yaw_pitch_roll[0])) < 1e-9


def test_lidar_depth_agrees_with_the_rendered_depth(frames, dataset):
    made = dataset[1]
    for i in range(len(frames)):
        got = frames.lidar_depth(i)
        ref = made[i][1].depth
        both = (got > 0) & (ref > 0)
        assert both.sum() > 0.04 * got.size  # stride 3 lattice: ~1/9 of the pixels that are not sky
        rel = np.abs(got[both] - ref[both]) / ref[both]
        assert np.median(rel) < 0.01 and np.mean(rel < 0.01) > 0.9, (i, np.median(rel), np.mean(rel < 0.01))
        assert ((got > 0) & (ref == 0)).sum() < 0.01 * both.sum()  # points in sky pixels: silhouette edges only
        gt = frames.load_gt(i)["depth"]
        assert gt.dtype == np.float16 and gt.shape == (6, H, W)
        np.testing.assert_allclose(gt.astype(np.float32), got, rtol=1e-3)


def test_lidar_projection_matches_the_devkits_map_pointcloud_to_image(frames, dataset):
    """Frame 2 (ego moved between sweep and exposures) against the devkit's own projection chain."""
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(dataset[0]), verbose=False)
    sample = nusc.get("sample", frames.samples[2].token)
    mine = frames.lidar_depth(2)
    for n, ch in enumerate(CAMERA_CHANNELS):
        pts, depth, _ = nusc.explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"], sample["data"][ch])
        col = np.floor(pts[0] + 0.5).astype(int)  # devkit pixel centres on integers -> ours at +0.5
        row = np.floor(pts[1] + 0.5).astype(int)
        ref = np.zeros((H, W), np.float32)
        order = np.argsort(-depth)  # farthest first: the nearest point is written last
        ref[row[order], col[order]] = depth[order]
        inner = (slice(2, H - 2), slice(2, W - 2))  # the devkit drops points within a pixel of the border
        a, b = mine[n][inner], ref[inner]
        assert (b > 0).sum() > 100
        # The devkit transforms float32 points: a point within ~1e-5 px of a pixel edge may change pixel.
        differ = ~np.isclose(a, b, rtol=1e-4, atol=0)
        assert differ.sum() <= max(2, 0.002 * ((a > 0) | (b > 0)).sum()), (ch, differ.sum())


def test_map_layers_match_the_devkits_map_geometry(frames, dataset):
    """Drivable area from NuScenesMap.get_map_geom (the devkit's patch frame) rasterised by the cell rule."""
    s = frames.samples[0]
    nmap = frames.map_layers_of(s.location)
    from gaussianbev.data.nuscenes.devkit import open_map

    api = open_map(dataset[0], s.location)
    yaw = np.degrees(np.arctan2(s.ref_pose[1, 0], s.ref_pose[0, 0]))
    geom = api.get_map_geom((s.ref_pose[0, 3], s.ref_pose[1, 3], 104.0, 104.0), yaw, ["drivable_area"])[0][1]
    grid = BevGrid()
    ref = np.zeros(grid.shape, bool)
    for mp in geom:
        for p in mp.geoms:
            ref |= region_cells(grid, [np.asarray(p.exterior.coords)] + [np.asarray(h.coords) for h in p.interiors])
    drivable, dividers = nmap.rasterize(s.ref_pose, grid)
    assert ref.sum() > 1000 and dividers.any()
    np.testing.assert_array_equal(drivable > 0, ref)


def test_map_ground_truth_draws_nothing_with_opencv(frames, dataset, monkeypatch):
    """Drivable area, dividers and road edges come from the NumPy cell rule alone: with
    cv2's drawing and morphology calls made to fail, a fresh adapter gives the same lane masks."""
    want = [frames.load_gt(i)["masks"] for i in range(len(frames))]

    def refuse(*args, **kwargs):
        raise AssertionError("the map ground truth called OpenCV")

    for name in ("fillPoly", "fillConvexPoly", "polylines", "line", "erode", "dilate", "morphologyEx",
                 "subtract", "max", "min", "bitwise_or", "bitwise_and"):
        monkeypatch.setattr(cv2, name, refuse)
    fresh = NuScenesFrames(dataset[0], VERSION, depth=False)
    for i in range(len(fresh)):
        np.testing.assert_array_equal(fresh.load_gt(i)["masks"], want[i])


def test_splits_and_scene_selection(dataset):
    root = dataset[0]
    assert [s.scene for s in NuScenesFrames(root, VERSION, "train", depth=False).samples] == ["synth-0000"] * 2
    assert NuScenesFrames(root, VERSION, "val").scene_names == ["synth-0001"]
    assert NuScenesFrames(root, VERSION, scenes=["synth-0001"]).frame_ids == ["synth-0001/000000"]
    with pytest.raises(UserError, match="unknown split"):
        NuScenesFrames(root, VERSION, "nonsense")
    with pytest.raises(UserError, match="no scene named 'scene-0001'"):
        NuScenesFrames(root, VERSION, scenes=["scene-0001"])


def test_clear_errors(dataset, tmp_path, monkeypatch):
    root = dataset[0]
    with pytest.raises(UserError, match="nuScenes data root not found"):
        NuScenesFrames(tmp_path / "nope", VERSION)
    with pytest.raises(UserError, match=r"v1.0-trainval.*no nuScenes version folder.*found: v1.0-mini"):
        NuScenesFrames(root, "v1.0-trainval")
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    (copy / "maps" / "expansion" / "singapore-onenorth.json").unlink()
    with pytest.raises(UserError, match=r"singapore-onenorth.json: map expansion for location 'singapore-onenorth'"):
        NuScenesFrames(copy, VERSION)
    assert len(NuScenesFrames(copy, VERSION, map_layers=False)) == 3  # the map layers can be turned off
    assert len(NuScenesFrames(copy, VERSION, "train")) == 2  # scenes elsewhere need no singapore map
    for name in ("nuscenes", "nuscenes.nuscenes"):  # as if the devkit were not installed
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(UserError, match=r"needs nuscenes-devkit.*install the nuscenes extra: "
                                        r"pip install -e '\.\[nuscenes\]'"):
        NuScenesFrames(root, VERSION)


def test_frame_source_pickles_small(frames):
    blob = pickle.dumps(frames)
    assert len(blob) < 200_000
    again = pickle.loads(blob)
    np.testing.assert_array_equal(again.load_gt(1)["masks"], frames.load_gt(1)["masks"])


def test_convert_to_scene_dirs(frames, dataset, tmp_path):
    out = tmp_path / "scenes"
    stats = convert_to_scene_dirs(frames, out)
    assert stats == {**stats, "scenes": 2, "frames": 3}
    a = SceneDir(out / "synth-0000")
    assert a.frame_ids == ["000000", "000001"] and a.calib.names == list(CAMERA_CHANNELS)
    np.testing.assert_allclose(a.calib.intrinsics(), frames.calib(0).intrinsics())
    assert a.calib.meta["samples"]["000001"] == frames.samples[1].token
    assert a.image_path("000001", "CAM_BACK").read_bytes() == frames.image_paths(1)[3].read_bytes()
    gt = a.load_gt("000001")
    np.testing.assert_array_equal(gt["masks"], frames.load_gt(1)["masks"])
    with pytest.raises(UserError, match="scene dir exists"):
        convert_to_scene_dirs(frames, out)
    # Scaled images: K follows the resize exactly, depth is projected at the new size.
    half = NuScenesFrames(dataset[0], VERSION, scenes=["synth-0001"], image_scale=0.5)
    convert_to_scene_dirs(half, out, overwrite=True)
    b = SceneDir(out / "synth-0001")
    cam = b.calib.cameras[0]
    assert (cam.width, cam.height) == (W // 2, H // 2)
    np.testing.assert_allclose(cam.K[:2], frames.calib(2).cameras[0].K[:2] / 2)
    assert b.load_images("000000")[0].shape == (H // 2, W // 2, 3)
    assert b.load_gt("000000")["depth"].shape == (6, H // 2, W // 2)


def test_cli_converts_and_reports_errors(dataset, tmp_path):
    from typer.testing import CliRunner

    from gaussianbev.cli.main import app

    runner = CliRunner()
    out = tmp_path / "cli"
    r = runner.invoke(app, ["nuscenes-to-scene-dir", "--dataroot", f"nuscenes:{dataset[0]}",
                            "--nuscenes-version", VERSION, "--split", "val", "--out", str(out), "--no-depth"])
    assert r.exit_code == 0, r.output
    assert "wrote 1 sample as 1 scene dir under" in r.output and len(SceneDir(out / "synth-0001")) == 1
    r = runner.invoke(app, ["nuscenes-to-scene-dir", "--dataroot", str(tmp_path / "missing"), "--out", str(out)])
    assert isinstance(r.exception, UserError) and "data root not found" in str(r.exception)


def test_training_dataset_and_eval_read_nuscenes(dataset, tmp_path):
    """`--data nuscenes:/root --version --split` feeds the same samples as the converted scene dirs."""
    import torch

    from gaussianbev.config import get_preset
    from gaussianbev.data.dataset import SceneDataset
    from gaussianbev.nn.model import build_model
    from gaussianbev.training.checkpoint import save_checkpoint
    from gaussianbev.training.evaluate import evaluate_checkpoint

    root = dataset[0]
    grid = BevGrid(-20.0, 20.0, -20.0, 20.0, 0.5)
    ds = SceneDataset(f"nuscenes:{root}", (48, 96), grid, min_visibility=2, nuscenes_version=VERSION,
                      nuscenes_split="train")
    assert len(ds) == 2 and ds.num_cameras == 6 and ds.frame_name(1) == "synth-0000/000001"
    s = ds[0]
    ref = NuScenesFrames(root, VERSION, "train", grid=grid)
    np.testing.assert_array_equal(s["masks"], ref.load_gt(0)["masks"].astype(np.float32))
    assert s["images"].shape == (6, 3, 48, 96) and (s["depth"] > 0).any()
    assert (s["valid"][:2] == 0).sum() == ((ref.load_gt(0)["visibility"] == 1).sum() * 2)

    cfg = get_preset("tiny").with_(input_h=48, input_w=96, neck_hidden=16, head_hidden=8, bev_width=8, bev=grid)
    torch.manual_seed(0)
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, build_model(cfg).state_dict(), cfg, step=0)
    res = evaluate_checkpoint(ckpt, f"nuscenes:{root}", nuscenes_version=VERSION, split="val", device="cpu")
    assert res["frames"] == 1 and set(res["iou"]) == {"vehicle", "pedestrian", "drivable_area", "lane_boundary"}
    with pytest.raises(UserError, match="unknown split"):
        SceneDataset(f"nuscenes:{root}", (48, 96), grid, nuscenes_version=VERSION, nuscenes_split="nope")
