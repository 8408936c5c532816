"""Rig augmentation geometry (gaussianbev/data/rig_augment.py): turned cameras stay rotations and
see what their warped images show, refocused cameras keep K consistent with the resized image, depth
targets follow the turned rays, camera dropout leaves the ground truth alone, and the default recipe's
samples are the ones it drew before rig augmentation existed."""

from __future__ import annotations

import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gaussianbev.data.dataset import Augmentation, SceneDataset, collate, draw_augment, sample_depth
from gaussianbev.data.rig_augment import CameraTurn, drop_cameras, jittered_poses
from gaussianbev.runtime.geometry.preprocess import plan_resize_crop
from gaussianbev.runtime.geometry.transforms import invert_pose, project_points
from gaussianbev.runtime.scene.scene_format import read_gt

sys.path.insert(0, str(Path(__file__).parent))
from test_data import COLORS, MODEL_GRID, _denorm, toy_rig, write_toy_scene

RIG_AUG = Augmentation(turn_deg=(8.0, 8.0, 8.0), focal=0.25, principal=0.1)


@pytest.fixture(scope="module")
def toy_scene(tmp_path_factory):
    return write_toy_scene(tmp_path_factory.mktemp("toy") / "scene", frames=3, seed=1)


def _vehicle_hits(ds: SceneDataset, poses: str) -> list[bool]:
    """For every inner vehicle cell of each sample: does it project onto vehicle colour with the sample's
    K and cam2ego (`poses="sample"`) or with the un-augmented calibration (`"calib"`)? Cells that land on
    the black padding (where a turned or zoomed-out camera sees beyond its source image) are skipped."""
    hits = []
    xs, ys = MODEL_GRID.cell_centers()
    for idx in range(len(ds)):
        s = ds[idx]
        veh = s["masks"][0] > 0
        inner = veh & np.roll(veh, 1, 0) & np.roll(veh, -1, 0) & np.roll(veh, 1, 1) & np.roll(veh, -1, 1)
        ii, jj = np.nonzero(inner)
        pts = np.stack([xs[ii], ys[jj], np.zeros(len(ii))], -1)
        calib = ds.source.scenes[0].calib
        for n in range(len(s["images"])):
            img = _denorm(s["images"][n])
            c2e = s["cam2ego"][n] if poses == "sample" else calib.cam2ego()[n]
            uv, z = project_points(s["intrinsics"][n].astype(np.float64), invert_pose(c2e.astype(np.float64)), pts)
            h, w = img.shape[:2]
            ok = (z > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            px = img[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
            px = px[px.max(axis=1) >= 40]  # every colour of the toy world has a channel above 40; padding is 0
            hits.extend(np.abs(px - COLORS["vehicle"]).max(axis=1) < 60)
    return hits


def test_turned_and_refocused_cameras_see_what_their_images_show(toy_scene):
    """Turns warp the image, focal / principal jitter resize and move the crop: the augmented K and cam2ego
    still put every vehicle cell on vehicle pixels, the un-turned calibration does not."""
    ds = SceneDataset(toy_scene, (48, 96), MODEL_GRID, replace(RIG_AUG, flip_prob=0.5, yaw_deg=5.0), seed=2)
    hits, control = [], []
    for epoch in range(3):
        ds.set_epoch(epoch)
        hits += _vehicle_hits(ds, "sample")
        control += _vehicle_hits(ds, "calib")
    assert len(hits) > 30
    assert np.mean(hits) > 0.9
    assert np.mean(control) < 0.5


def test_turned_poses_stay_rotations_and_shifts_stay_in_bounds():
    cams = toy_rig()
    rng = np.random.default_rng(0)
    turns_deg = rng.uniform(-10, 10, (len(cams), 3))
    shifts = rng.uniform(-0.1, 0.1, (len(cams), 3))
    turns, true, told = jittered_poses(cams, turns_deg, shifts)
    for n, cam in enumerate(cams):
        for pose in (true[n], told[n]):
            r = pose[:3, :3]
            assert np.allclose(r.T @ r, np.eye(3), atol=1e-12) and np.linalg.det(r) == pytest.approx(1.0)
        assert np.array_equal(true[n, :3, 3], cam.translation)  # a turn keeps the camera where it is
        assert np.allclose(told[n, :3, 3] - cam.translation, shifts[n])  # the shift is the told pose's only
        assert np.array_equal(told[n, :3, :3], true[n, :3, :3])
        angle = np.degrees(np.arccos(np.clip((np.trace(turns[n].delta) - 1) / 2, -1, 1)))
        assert 0 < angle <= np.abs(turns_deg[n]).sum() + 1e-9  # a product of three turns: at most their sum
    none = jittered_poses(cams, None, None)
    assert none[0] == [None] * len(cams) and np.array_equal(none[1], np.stack([c.cam2ego for c in cams]))


def test_a_turn_maps_the_same_world_point_to_the_warped_pixel():
    cam = toy_rig()[0]
    turn = CameraTurn.of(cam.K, cam.rotation_matrix, 6.0, -4.0, 5.0)
    new_rot = turn.rotation(cam.rotation_matrix)
    pts = np.array([[6.0, 1.0, 0.0], [9.0, -2.0, 0.5], [4.0, 0.3, 1.0]])
    ego2old = invert_pose(cam.cam2ego)
    new_pose = cam.cam2ego.copy()
    new_pose[:3, :3] = new_rot
    uv_old, z_old = project_points(cam.K, ego2old, pts)
    uv_new, z_new = project_points(cam.K, invert_pose(new_pose), pts)
    u, v, factor = turn.to_old(uv_new[:, 0], uv_new[:, 1])
    assert np.allclose(np.stack([u, v], 1), uv_old)  # the homography takes the new pixel to the old one
    assert np.allclose(z_old * factor, z_new)  # and the depth along the ray follows
    u2, v2, z2 = turn.from_old(uv_old[:, 0], uv_old[:, 1], z_old)
    assert np.allclose(np.stack([u2, v2], 1), uv_new) and np.allclose(z2, z_new)
    # the image warp moves a marked pixel where the homography says (cv2's integer centres handled)
    img = np.zeros((cam.height, cam.width, 3), np.uint8)
    r, c = 30, 40
    img[r - 1:r + 2, c - 1:c + 2] = 255
    warped = turn.warp(img)
    rr, cc = np.nonzero(warped[..., 0] > 128)
    u_o, v_o, _ = turn.to_old(cc.mean() + 0.5, rr.mean() + 0.5)
    assert abs(u_o - (c + 0.5)) < 0.75 and abs(v_o - (r + 0.5)) < 0.75


def test_depth_targets_follow_the_turned_rays(toy_scene):
    """Dense and sparse depth of a turned camera equal the ground-plane depth its own rays meet."""
    gt = read_gt(toy_scene / "gt" / "0000.npz")
    cam = toy_rig()[0]
    turn = CameraTurn.of(cam.K, cam.rotation_matrix, 7.0, 5.0, -6.0)
    rot = turn.rotation(cam.rotation_matrix)
    plan = plan_resize_crop((96, 48), (48, 96), scale=1.1, crop_x=0.4, crop_y=0.7)
    d = sample_depth(gt["depth"][0], plan, False, (6, 12), 8, turn)
    uu, vv = np.meshgrid(8 * np.arange(12) + 4.0, 8 * np.arange(6) + 4.0)
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(plan.adjust_k(cam.K)).T
    dz = (rays @ rot.T)[..., 2]
    expect = np.where(dz < 0, -cam.translation[2] / np.minimum(dz, -1e-9), 0)
    expect[expect > 40] = 0
    known = (d > 0) & (expect > 0)
    assert known.sum() >= 25
    rel = np.abs(d[known] - expect[known]) / expect[known]
    assert np.median(rel) < 0.03 and rel.max() < 0.25
    plain = sample_depth(gt["depth"][0], plan, False, (6, 12), 8)
    assert np.median(np.abs(plain[known] - expect[known]) / expect[known]) > 0.05  # the control: un-turned misses
    sparse = gt["depth"][0].astype(np.float32).copy()
    sparse[np.random.default_rng(0).random(sparse.shape) > 0.05] = 0
    ds = sample_depth(sparse, plan, False, (6, 12), 8, turn)
    both = (ds > 0) & (expect > 0)
    assert both.sum() >= 15
    assert np.median(np.abs(ds[both] - expect[both]) / expect[both]) < 0.1


def test_camera_dropout_keeps_one_count_per_batch_and_the_ground_truth(toy_scene):
    pytest.importorskip("torch", reason="collating a batch needs torch (the train extra)")
    full = SceneDataset(toy_scene, (48, 96), MODEL_GRID, Augmentation(), seed=4)
    drop = SceneDataset(toy_scene, (48, 96), MODEL_GRID, replace(Augmentation(), min_cameras=2), seed=4)
    counts = set()
    for epoch in range(6):  # seed 4's first samples draw counts 4, 4, 4, 4, 2, 3
        full.set_epoch(epoch)
        drop.set_epoch(epoch)
        samples = [drop[i] for i in range(len(drop))]
        batch = collate(samples)
        count = int(samples[0]["camera_count"])
        counts.add(count)
        assert "camera_order" not in batch and "camera_count" not in batch
        for key in ("images", "intrinsics", "cam2ego", "depth", "depth_object"):
            assert batch[key].shape[1] == count
        for i, s in enumerate(samples):
            ref = full[i]
            keep = np.sort(s["camera_order"][:count])
            for key in ("masks", "valid", "center", "offset"):  # the ground truth is left alone
                assert np.array_equal(batch[key][i].numpy(), ref[key])
            for key in ("images", "intrinsics", "cam2ego", "depth"):  # the kept cameras are the same cameras
                assert np.array_equal(batch[key][i].numpy(), ref[key][keep])
    assert counts == {2, 3, 4}
    with pytest.raises(Exception, match="keeps at least 5 cameras, but the frames have 4"):
        SceneDataset(toy_scene, (48, 96), MODEL_GRID, replace(Augmentation(), min_cameras=5))
    plain = [full[0]]
    assert drop_cameras(plain) is plain  # samples that drew no dropout pass unchanged


def test_defaults_draw_the_recipe_of_before_rig_augmentation():
    """Off by default, and with it off a sample's plans / flip / motion come from the same draws as before."""
    aug = Augmentation()
    assert aug.turn_deg == (0, 0, 0) and aug.shift_m == (0, 0, 0) and aug.focal == aug.principal == aug.min_cameras == 0
    sizes = [(96, 48)] * 4
    got = draw_augment(np.random.default_rng(11), sizes, (48, 96), aug)
    rng = np.random.default_rng(11)  # the pre-issue-40 order: per camera scale, crop x, crop y; flip; yaw, tx, ty
    plans = tuple(plan_resize_crop(wh, (48, 96), scale=rng.uniform(0.9, 1.1), crop_x=rng.uniform(0, 1),
                                   crop_y=rng.uniform(0.5, 1)) for wh in sizes)
    flip = bool(rng.random() < 0.5)
    yaw, tx, ty = rng.uniform(-5, 5), rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5)
    from gaussianbev.runtime.scene.gt_utils import ego_motion_2d

    assert got.plans == plans and got.flip == flip
    assert np.array_equal(got.motion, ego_motion_2d(np.deg2rad(yaw), tx, ty, flip_y=flip))
    assert got.turns_deg is None and got.shifts_m is None and got.camera_order is None
    with pytest.raises(ValueError, match="turn_deg"):
        Augmentation(turn_deg=(1.0, -1.0, 0.0))
    assert Augmentation(turn_deg=[1, 2, 3]).turn_deg == (1.0, 2.0, 3.0)  # as read back from a checkpoint


def test_training_with_rig_augmentation_resumes_it_and_the_flags_make_it(toy_scene, tmp_path):
    """A run with turns, shifts, refocusing and dropout (batches of 2-4 cameras) trains, and a resumed run
    takes the rig augmentation from its checkpoint: the same weights as the uninterrupted run."""
    pytest.importorskip("torch", reason="needs torch (the train extra)")
    import inspect

    from test_train import SMALL

    from gaussianbev.cli.train_cmd import train as train_cmd
    from gaussianbev.cli.train_options import train_options
    from gaussianbev.runtime.errors import UserError
    from gaussianbev.training.recipe import TrainOptions
    from gaussianbev.training.run import train

    rig = {"turn_deg": [3.0, 2.0, 1.0], "shift_m": [0.1, 0.1, 0.05], "focal": 0.1, "principal": 0.05, "min_cameras": 2}

    def opts(out, **kw):
        return TrainOptions(**{**dict(data=str(toy_scene), out=str(tmp_path / out), batch_size=2, steps=3,
                                      log_every=1, val_every=10, config_overrides=SMALL, threads=1, progress=False,
                                      seed=3, rig_augment=rig), **kw})

    straight = train(opts("straight"))
    train(opts("split", stop_after=2))
    resumed = train(opts("split", resume=True, rig_augment={}))  # as `gbev train --resume` without the flags
    assert resumed["params_sha256"] == straight["params_sha256"]
    plain = train(opts("plain", rig_augment={}))
    assert plain["params_sha256"] != straight["params_sha256"]  # the augmentation changed the batches

    params = {k: p.default for k, p in inspect.signature(train_cmd).parameters.items()}
    params.update(data=toy_scene, out=tmp_path / "cli")
    assert train_options(params).rig_augment == {}  # off unless asked for: the shipped recipe
    params.update(rig_turn="3,2,1", rig_shift="0.1,0.1,0.05", rig_focal=0.1, rig_principal=0.05, camera_dropout=2)
    assert train_options(params).rig_augment == rig
    for key, value, message in (("rig_turn", "50", "below 45 degrees"), ("rig_shift", "1,2", "give one non-negative"),
                                ("rig_focal", 1.5, "--rig-focal must be in [0, 1)"),
                                ("camera_dropout", -1, "--camera-dropout must be")):
        with pytest.raises(UserError, match=re.escape(message)):
            train_options({**params, key: value})
