"""Scene-dir dataset: GT crops and warps, augmentation geometry end to end, depth targets, errors.

`write_toy_scene` renders a flat world (road, lane lines, vehicle and pedestrian footprints painted
on the ground plane) into a 4-camera rig by ray casting, with exact depth and BeV ground truth; the
training tests reuse it. Because everything lies on z = 0, a BeV cell's centre projects onto its own
colour in every camera, which makes the augmentation geometry checkable pixel by pixel.
"""

from __future__ import annotations

import numpy as np
import pytest

from gaussianbev.data.dataset import Augmentation, SceneDataset, depth_objects, draw_augment, sample_depth
from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.bev_grid import CLASSES, BevGrid
from gaussianbev.runtime.geometry.preprocess import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, plan_resize_crop
from gaussianbev.runtime.geometry.transforms import (
    camera_rotation,
    invert_pose,
    matrix_to_quat,
    project_points,
)
from gaussianbev.runtime.scene.gt_utils import crop_gt, ego_motion_2d, warp_gt
from gaussianbev.runtime.scene.scene_format import Calib, Camera, write_frame

TOY_GRID = BevGrid(-8.0, 8.0, -8.0, 8.0, 0.5)
MODEL_GRID = BevGrid(-6.0, 6.0, -6.0, 6.0, 0.5)  # an exact crop of TOY_GRID
COLORS = {"ground": (60, 140, 60), "road": (90, 90, 90), "lane": (240, 240, 240), "vehicle": (30, 30, 220),
          "pedestrian": (30, 220, 220), "sky": (230, 180, 120)}  # BGR


def toy_rig(width=96, height=48, focal=40.0, pitch=0.35) -> list[Camera]:
    cams = []
    for name, yaw in (("front", 0.0), ("left", np.pi / 2), ("back", np.pi), ("right", -np.pi / 2)):
        k = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
        t = np.array([np.cos(yaw) * 1.0, np.sin(yaw) * 0.8, 1.6])
        cams.append(Camera(name, width, height, k, t, matrix_to_quat(camera_rotation(yaw, pitch))))
    return cams


def _boxes_contain(boxes, x, y):
    """Index + 1 of the box (cx, cy, length, width, yaw) containing each point, 0 for none."""
    out = np.zeros(np.broadcast(x, y).shape, dtype=np.int32)
    for i, (cx, cy, ln, wd, yaw) in enumerate(boxes):
        c, s = np.cos(yaw), np.sin(yaw)
        lx, ly = c * (x - cx) + s * (y - cy), -s * (x - cx) + c * (y - cy)
        out[(np.abs(lx) <= ln / 2) & (np.abs(ly) <= wd / 2) & (out == 0)] = i + 1
    return out


def _ground_label(x, y, boxes, classes):
    """Colour label at ground points: object footprints over lane lines over road over grass."""
    label = np.full(np.shape(x), "ground", dtype=object)
    road = np.abs(y) < 3.0
    label[road] = "road"
    label[np.abs(np.abs(y) - 3.0) < 0.3] = "lane"
    inst = _boxes_contain(boxes, x, y)
    for i, cls in enumerate(classes):
        label[inst == i + 1] = CLASSES[cls]
    return label, road, np.abs(np.abs(y) - 3.0) < 0.5, inst


def toy_frame(rng: np.random.Generator, cams: list[Camera], grid: BevGrid = TOY_GRID):
    n_veh = int(rng.integers(1, 3))
    boxes, classes = [], []
    for i in range(n_veh + 1):
        ped = i == n_veh
        boxes.append((rng.uniform(-6, 6), rng.uniform(-6, 6), 0.8 if ped else 4.0, 0.8 if ped else 1.8,
                      rng.uniform(-np.pi, np.pi)))
        classes.append(1 if ped else 0)
    images, depths = [], []
    for cam in cams:
        jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        rays = np.stack([jj, ii, np.ones_like(jj)], -1) @ np.linalg.inv(cam.K).T  # camera z = 1
        d_ego = rays @ cam.rotation_matrix.T
        t = np.where(d_ego[..., 2] < -1e-6, -cam.translation[2] / np.minimum(d_ego[..., 2], -1e-6), np.inf)
        hit = t < 40.0
        x = cam.translation[0] + t * d_ego[..., 0]
        y = cam.translation[1] + t * d_ego[..., 1]
        label, *_ = _ground_label(np.where(hit, x, 0), np.where(hit, y, 0), boxes, classes)
        img = np.zeros((cam.height, cam.width, 3), np.uint8)
        for name, col in COLORS.items():
            img[(label == name) & hit] = col
        img[~hit] = COLORS["sky"]
        images.append(img)
        depths.append(np.where(hit, t, 0.0).astype(np.float16))
    xs, ys = grid.cell_centers()
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    _, road, lane, inst = _ground_label(xx, yy, boxes, classes)
    masks = np.zeros((4,) + grid.shape, np.uint8)
    for i, cls in enumerate(classes):
        masks[cls][inst == i + 1] = 1
    masks[2], masks[3] = road, lane
    tokens = rng.integers(1, 5, size=len(boxes)).astype(np.uint8)
    vis = np.where(inst > 0, tokens[np.maximum(inst - 1, 0)], 0).astype(np.uint8)
    center = np.zeros(grid.shape, np.float32)
    offset = np.zeros((2,) + grid.shape, np.float32)
    rows, cols = np.mgrid[0:grid.height, 0:grid.width] + 0.5
    for i, b in enumerate(boxes):
        u, v = grid.to_pixels(np.array(b[:2]))
        center = np.maximum(center, np.exp(-((rows - v) ** 2 + (cols - u) ** 2) / (2 * 1.5 ** 2)))
        m = inst == i + 1
        offset[0][m], offset[1][m] = (v - rows)[m], (u - cols)[m]
    gt = {"masks": masks, "visibility": vis, "instance": inst, "center": center.astype(np.float32), "offset": offset,
          "depth": np.stack(depths), "obj_class": np.array(classes, np.int8),
          "obj_box": np.array([[b[0], b[1], 0, b[2], b[3], 0.1, b[4]] for b in boxes], np.float32),
          "obj_vis_token": tokens, "grid": grid.as_array()}
    return images, gt


def write_toy_scene(root, frames: int = 4, seed: int = 0, grid: BevGrid = TOY_GRID, cams=None):
    cams = cams or toy_rig()
    calib = Calib(cams, bev_grid=grid)
    from gaussianbev.runtime.scene.scene_format import write_calib

    write_calib(root / "calib.json", calib)
    rng = np.random.default_rng(seed)
    for f in range(frames):
        images, gt = toy_frame(rng, cams, grid)
        write_frame(root, calib, f"{f:04d}", images, gt, ext=".png")
    return root


@pytest.fixture(scope="module")
def toy_scene(tmp_path_factory):
    return write_toy_scene(tmp_path_factory.mktemp("toy") / "scene", frames=3, seed=1)


def _denorm(img_chw):
    rgb = img_chw.transpose(1, 2, 0) * np.asarray(IMAGENET_STD_RGB) + np.asarray(IMAGENET_MEAN_RGB)
    return (rgb[..., ::-1] * 255).round()  # BGR 0..255


def test_crop_is_exact_and_mismatched_grids_are_refused(toy_scene):
    from gaussianbev.runtime.scene.scene_format import read_gt

    gt = read_gt(toy_scene / "gt" / "0000.npz")
    c = crop_gt(gt, MODEL_GRID)
    np.testing.assert_array_equal(c["masks"], gt["masks"][:, 4:28, 4:28])
    np.testing.assert_array_equal(c["offset"], gt["offset"][:, 4:28, 4:28])
    np.testing.assert_array_equal(warp_gt(gt, MODEL_GRID, np.eye(3))["instance"], gt["instance"][4:28, 4:28])
    with pytest.raises(UserError, match=r"x\.npz: the model's BeV grid .* is not an exact crop"):
        crop_gt(gt, BevGrid(-6.25, 5.75, -6.0, 6.0, 0.5), where="x.npz")
    with pytest.raises(UserError, match="not an exact crop"):
        crop_gt(gt, BevGrid(-6.0, 6.0, -6.0, 6.0, 0.25))
    with pytest.raises(UserError, match="not an exact crop"):
        SceneDataset(toy_scene, (48, 96), BevGrid(-10.0, 10.0, -10.0, 10.0, 0.5)).check_grid()


def test_warp_matches_exact_grid_motions(toy_scene):
    from gaussianbev.runtime.scene.scene_format import read_gt

    gt = read_gt(toy_scene / "gt" / "0001.npz")
    # translation by +1 m in x (2 cells): the world moves forward, so row r shows the old row r + 2
    w = warp_gt(gt, MODEL_GRID, ego_motion_2d(tx=1.0))
    np.testing.assert_array_equal(w["masks"], gt["masks"][:, 6:30, 4:28])
    np.testing.assert_allclose(w["center"], gt["center"][6:30, 4:28], atol=1e-6)
    # mirror of y: columns reverse, column offsets change sign
    f = warp_gt(gt, TOY_GRID, ego_motion_2d(flip_y=True))
    np.testing.assert_array_equal(f["instance"], gt["instance"][:, ::-1])
    np.testing.assert_allclose(f["offset"][0], gt["offset"][0][:, ::-1])
    np.testing.assert_allclose(f["offset"][1], -gt["offset"][1][:, ::-1])
    assert f["inside"].all()
    # quarter turn left: ego +x -> +y, i.e. the BeV image rotates by 90 degrees counter-clockwise
    r = warp_gt(gt, TOY_GRID, ego_motion_2d(yaw=np.pi / 2))
    np.testing.assert_array_equal(r["masks"], np.rot90(gt["masks"], 1, axes=(1, 2)))
    rot_off = np.rot90(gt["offset"], 1, axes=(1, 2))
    np.testing.assert_allclose(r["offset"], np.stack([-rot_off[1], rot_off[0]]), atol=1e-5)
    # offsets still point at the (moved) instance centres: warped cell centre + offset = moved box centre
    m = ego_motion_2d(yaw=0.3, tx=0.7, ty=-1.1, flip_y=True)
    w = warp_gt(gt, MODEL_GRID, m)
    centres = np.c_[gt["obj_box"][:, :2], np.ones(len(gt["obj_box"]))] @ m.T
    uv = MODEL_GRID.to_pixels(centres[:, :2])
    ii, jj = np.nonzero(w["instance"])
    target = uv[w["instance"][ii, jj] - 1]
    err = np.hypot(ii + 0.5 + w["offset"][0, ii, jj] - target[:, 1], jj + 0.5 + w["offset"][1, ii, jj] - target[:, 0])
    assert err.max() < 0.75  # nearest resampling moves a cell by at most half a diagonal


def test_augmented_poses_and_ground_truth_stay_aligned_with_pixels(toy_scene):
    """Every vehicle cell of the augmented GT projects, with the augmented K and cam2ego, onto red."""
    aug = Augmentation(scale=(0.9, 1.2), crop_x=(0.0, 1.0), crop_y=(0.0, 1.0), yaw_deg=10.0, translate_m=1.5,
                       flip_prob=0.5)
    ds = SceneDataset(toy_scene, (48, 96), MODEL_GRID, aug, seed=3)
    hits = {True: [], False: []}
    flips = set()
    for epoch in range(4):
        ds.set_epoch(epoch)
        for idx in range(len(ds)):
            s = ds[idx]
            flips.add(draw_augment(ds.rng(idx), [(96, 48)] * 4, (48, 96), aug).flip)
            veh = s["masks"][0] > 0
            inner = veh & np.roll(veh, 1, 0) & np.roll(veh, -1, 0) & np.roll(veh, 1, 1) & np.roll(veh, -1, 1)
            ii, jj = np.nonzero(inner)
            xs, ys = MODEL_GRID.cell_centers()
            pts = np.stack([xs[ii], ys[jj], np.zeros(len(ii))], -1)
            for n in range(4):
                img = _denorm(s["images"][n])
                for aligned in (True, False):
                    c2e = s["cam2ego"][n] if aligned else ds.source.scenes[0].calib.cam2ego()[n]
                    uv, z = project_points(s["intrinsics"][n].astype(np.float64),
                                           invert_pose(c2e.astype(np.float64)), pts)
                    ok = (z > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < 96) & (uv[:, 1] >= 0) & (uv[:, 1] < 48)
                    px = img[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
                    hits[aligned].extend(np.abs(px - COLORS["vehicle"]).max(axis=1) < 60)
    assert flips == {True, False}
    assert len(hits[True]) > 30
    assert np.mean(hits[True]) > 0.9
    assert np.mean(hits[False]) < 0.5  # the control: un-augmented poses miss


def test_depth_targets_match_rays_through_feature_centres(toy_scene):
    from gaussianbev.runtime.scene.scene_format import read_gt

    gt = read_gt(toy_scene / "gt" / "0000.npz")
    cam = toy_rig()[0]
    plan = plan_resize_crop((96, 48), (48, 96), scale=1.15, crop_x=0.3, crop_y=0.6)
    for flip in (False, True):
        d = sample_depth(gt["depth"][0], plan, flip, (6, 12), 8)
        # the ray through input pixel (8c + 4, 8r + 4) meets the ground at depth h / (R d)_z
        u = 8 * np.arange(12) + 4.0
        u = plan.out_w - u if flip else u
        v = 8 * np.arange(6) + 4.0
        k = plan.adjust_k(cam.K)
        uu, vv = np.meshgrid(u, v)
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(k).T
        dz = (rays @ cam.rotation_matrix.T)[..., 2]
        expect = np.where(dz < 0, -cam.translation[2] / np.minimum(dz, -1e-9), 0)
        expect[expect > 40] = 0
        known = (d > 0) & (expect > 0)
        assert known.sum() >= 30
        rel = np.abs(d[known] - expect[known]) / expect[known]
        assert np.median(rel) < 0.03 and rel.max() < 0.25
        assert (d[expect == 0] == 0).mean() > 0.9  # sky stays unknown

    # sparse (LiDAR-like) maps: empty centres take the nearest known point inside the feature cell
    sparse = gt["depth"][0].astype(np.float32).copy()
    keep = np.random.default_rng(0).random(sparse.shape) < 0.03
    sparse[~keep] = 0
    identity = plan_resize_crop((96, 48), (48, 96))
    d = sample_depth(sparse, identity, False, (6, 12), 8)
    centre_only = sparse[4::8, 4::8]
    assert (d > 0).sum() > 3 * max(1, (centre_only > 0).sum())
    for r, c in zip(*np.nonzero(d)):
        cell = sparse[8 * r:8 * r + 8, 8 * c:8 * c + 8]
        assert d[r, c] == cell[cell > 0].min() or d[r, c] == sparse[8 * r + 4, 8 * c + 4]


def test_samples_are_deterministic_per_seed_epoch_index(toy_scene):
    ds = SceneDataset(toy_scene, (48, 96), MODEL_GRID, Augmentation(), min_visibility=2, seed=5)
    a, b = ds[1], ds[1]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    ds.set_epoch(1)
    assert not np.array_equal(ds[1]["cam2ego"], a["cam2ego"])
    assert a["images"].shape == (4, 3, 48, 96) and a["depth"].shape == (4, 6, 12)
    assert a["masks"].shape == a["valid"].shape == (4, 24, 24)
    val = SceneDataset(toy_scene, (48, 96), MODEL_GRID, None, min_visibility=2)
    s = val[0]
    from gaussianbev.runtime.scene.scene_format import read_gt

    gt = crop_gt(read_gt(toy_scene / "gt" / "0000.npz"), MODEL_GRID)
    low = (gt["visibility"] == 1)
    np.testing.assert_array_equal(s["valid"][0] == 0, low)  # token-1 objects ignored for vehicles
    assert s["valid"][2].all()  # never for the map classes


def test_user_errors_name_the_file(tmp_path, toy_scene):
    with pytest.raises(UserError, match="data directory not found"):
        SceneDataset(tmp_path / "nope", (48, 96), MODEL_GRID)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="neither a scene dir"):
        SceneDataset(tmp_path / "empty", (48, 96), MODEL_GRID)
    from gaussianbev.runtime.scene.scene_format import read_gt, write_gt

    root = write_toy_scene(tmp_path / "novis", frames=1)
    gt = read_gt(root / "gt" / "0000.npz")
    del gt["visibility"]
    write_gt(root / "gt" / "0000.npz", gt)
    with pytest.raises(UserError, match=r"0000\.npz: no 'visibility' map"):
        SceneDataset(root, (48, 96), MODEL_GRID, min_visibility=2)[0]


def test_frames_of_scene_dirs_are_a_frame_source_with_gt_only(tmp_path):
    from gaussianbev.runtime.scene.frames import FrameSource

    one = write_toy_scene(tmp_path / "one" / "scene_a", frames=2)
    (one / "gt" / "0001.npz").unlink()  # a frame without ground truth is not a training frame
    ds = SceneDataset(one, (48, 96), MODEL_GRID)
    assert isinstance(ds.source, FrameSource)
    assert len(ds) == 1 and ds.frame_name(0) == "scene_a/0000"  # qualified even for a single scene dir
    write_toy_scene(tmp_path / "one" / "scene_b", frames=1, seed=2)
    ds = SceneDataset(tmp_path / "one", (48, 96), MODEL_GRID)
    assert [ds.frame_name(i) for i in range(len(ds))] == ["scene_a/0000", "scene_b/0000"] and ds.num_cameras == 4
    write_toy_scene(tmp_path / "one" / "scene_c", frames=1, cams=toy_rig()[:3])
    with pytest.raises(UserError, match=r"different camera counts \[3, 4\]; they cannot be batched"):
        SceneDataset(tmp_path / "one", (48, 96), MODEL_GRID)
    (one / "gt" / "0000.npz").unlink()
    (tmp_path / "one" / "scene_b" / "gt" / "0000.npz").unlink()
    (tmp_path / "one" / "scene_c" / "gt" / "0000.npz").unlink()
    with pytest.raises(UserError, match=r"no frames with ground truth"):
        SceneDataset(tmp_path / "one", (48, 96), MODEL_GRID)


def test_depth_objects_finds_the_box_a_pixels_depth_lands_on():
    """A point placed in a box through the camera model (project_points) is labelled with the box's class;
    the same pixels at other depths, or unknown, are not; the yaw of the box counts."""
    cam = toy_rig()[0]
    c2e = cam.cam2ego
    ped = np.array([10.0, 0.0, 0.0, 0.6, 0.6, 1.8, 0.0])
    car = np.array([10.0, 3.5, 0.0, 4.0, 1.8, 1.5, np.pi / 2])  # length along ego y
    inside = {"ped": np.array([[10.0, 0.0, 0.9]]), "car": np.array([[10.0, 5.0, 0.8]])}  # 1.5 m along the car
    for yaw, car_class in ((np.pi / 2, 0), (0.0, -1)):  # yawed 0, the car point is 1.5 m off its side
        boxes = np.stack([ped, car.copy()])
        boxes[1, 6] = yaw
        for name, want in (("ped", 1), ("car", car_class)):
            (u, v), = project_points(cam.K, invert_pose(c2e), inside[name])[0]
            z = float(project_points(cam.K, invert_pose(c2e), inside[name])[1][0])
            us, vs = np.array([u - 30.0, u, u + 30.0]), np.array([v - 20.0, v, v + 20.0])
            depth = np.full((3, 3), z, np.float32)
            depth[0, 0] = 0.0  # unknown
            depth[2, 2] = 2.0 * z  # the same ray, twice as far
            got = depth_objects(depth, us, vs, cam.K, c2e, boxes, np.array([1, 0], np.int8))
            expect = np.full((3, 3), -1)
            expect[1, 1] = want
            assert (got == expect).all(), (name, yaw, got)
    assert (depth_objects(depth, us, vs, cam.K, c2e, np.zeros((0, 7)), np.zeros(0, np.int8)) == -1).all()


def test_samples_label_depth_pixels_on_the_toy_worlds_objects(toy_scene):
    ds = SceneDataset(toy_scene, (48, 96), MODEL_GRID, Augmentation(flip_prob=0.5), seed=1)
    s = ds[0]
    obj = s["depth_object"]
    assert obj.shape == s["depth"].shape and obj.dtype == np.int8
    assert ((obj >= 0) <= (s["depth"] > 0)).all()  # only known depth is labelled


def test_frame_cache_gives_the_decode_paths_samples_and_decodes_once(toy_scene, tmp_path, monkeypatch):
    """`--frame-cache`: samples (augmented, two epochs) equal the decode path's array for array, the cache
    is filled on first read and then answers without the decoder, read-only, and survives reopening."""
    from gaussianbev.data.frame_cache import CachedFrames

    plain = SceneDataset(toy_scene, (48, 96), MODEL_GRID, Augmentation(), seed=5)
    cached = SceneDataset(toy_scene, (48, 96), MODEL_GRID, Augmentation(), seed=5, frame_cache=tmp_path / "cache")
    assert isinstance(cached.source, CachedFrames)
    for epoch in (0, 1):
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        for i in range(len(plain)):
            a, b = plain[i], cached[i]
            for k in a:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"epoch {epoch} frame {i} {k}")
    reopened = SceneDataset(toy_scene, (48, 96), MODEL_GRID, Augmentation(), seed=5, frame_cache=tmp_path / "cache")
    monkeypatch.setattr(reopened.source.source, "load_images", lambda i: pytest.fail("decoded a cached frame"))
    images = reopened.source.load_images(2)
    np.testing.assert_array_equal(images[1], plain.source.load_images(2)[1])
    assert not images[0].flags.writeable
    reopened.set_epoch(1)  # plain is at epoch 1
    for k, v in plain[2].items():
        np.testing.assert_array_equal(v, reopened[2][k])
