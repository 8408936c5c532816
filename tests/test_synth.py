"""The synthetic world: determinism, exact geometry, ground truth that matches the scene, CLI errors."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from gaussianbev.data.synth import (
    SynthParams,
    frame_rng,
    generate_scene_dir,
    make_frame,
    renderer_for,
    synthesize,
)
from gaussianbev.data.synth.generate import calib_for
from gaussianbev.data.synth.ground_truth import bev_ground_truth
from gaussianbev.data.synth.renderer import GROUND, SKY, Renderer
from gaussianbev.data.synth.rig import CAMERA_NAMES, make_rig
from gaussianbev.data.synth.roads import Road, convex_cells, line_cells, polygon_cells, straight_points
from gaussianbev.data.synth.world import (
    Look,
    World,
    box_corners_2d,
    box_corners_3d,
    empty_world,
    make_vehicle,
    random_world,
)
from gaussianbev.runtime.geometry.bev_grid import CLASSES, BevGrid
from gaussianbev.runtime.geometry.transforms import invert_pose, project_points
from gaussianbev.runtime.scene.scene_format import GT_KEYS, SceneDir, read_calib, write_calib

SMALL = SynthParams(width=200, height=113)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _calib_roundtrip(tmp_path: Path, params: SynthParams = SMALL):
    path = tmp_path / "calib.json"
    write_calib(path, calib_for(params, 0, 1))
    return read_calib(path)


def _car(x: float, y: float, yaw: float = 0.0, size=(4.5, 1.9, 1.5)):
    return make_vehicle("car", x, y, yaw, size, (0.2, 0.2, 0.8))


def test_same_seed_same_bytes_any_worker_count(tmp_path):
    a = generate_scene_dir(tmp_path / "a", 2, seed=7, params=SMALL)
    generate_scene_dir(tmp_path / "b", 2, seed=7, params=SMALL, workers=2)
    generate_scene_dir(tmp_path / "c", 2, seed=8, params=SMALL)
    fa, fb, fc = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert a["frames"] == 2 and len(fa) == 1 + 2 * (len(CAMERA_NAMES) + 1)
    assert fa == fb
    assert fa.keys() == fc.keys()
    differing = [k for k in fa if k.endswith(".jpg") and fa[k] != fc[k]]
    assert len(differing) == 2 * len(CAMERA_NAMES)
    assert not list(tmp_path.glob(".*partial*")), "temporary dir left behind"


def test_scene_dir_is_readable_with_every_gt_array(tmp_path):
    generate_scene_dir(tmp_path / "s", 1, seed=1,
                       params=SynthParams(width=96, height=54, grid=BevGrid(-20, 20, -20, 20, 0.5)))
    scene = SceneDir(tmp_path / "s")
    assert scene.calib.names == list(CAMERA_NAMES)
    assert scene.frame_ids == ["000000"]
    assert scene.calib.meta["seed"] == 1 and scene.calib.meta["generator"] == "gaussianbev.synth"
    gt = scene.load_gt("000000")
    assert set(gt) == set(GT_KEYS)
    k = len(gt["obj_class"])
    assert gt["masks"].shape == (4, 80, 80) and gt["masks"].dtype == np.uint8
    assert gt["depth"].shape == (6, 54, 96) and gt["depth"].dtype == np.float16
    assert gt["offset"].shape == (2, 80, 80) and gt["center"].dtype == np.float32
    assert gt["obj_box"].shape == (k, 7) and gt["obj_vis_token"].shape == (k,)
    assert [img.shape for img in scene.load_images("000000")] == [(54, 96, 3)] * 6


def test_rig_matches_the_brief():
    cams = make_rig()
    assert [c.name for c in cams] == list(CAMERA_NAMES)
    for cam, yaw in zip(cams, (0, -55, -110, 180, 110, 55)):
        axis = cam.rotation_matrix[:, 2]  # optical axis in the ego frame
        assert np.degrees(np.arctan2(axis[1], axis[0])) % 360 == pytest.approx(yaw % 360, abs=1e-6)
        assert -6 < np.degrees(np.arcsin(axis[2])) < 0  # a slight downward pitch
        assert 1.5 <= cam.translation[2] <= 1.9
        hfov = 2 * np.degrees(np.arctan(cam.width / 2 / cam.K[0, 0]))
        assert (105 <= hfov <= 115) if cam.name == "CAM_BACK" else (64 <= hfov <= 70)
        assert (cam.width, cam.height) == (400, 225) and cam.K[0, 2] == 200 and cam.K[1, 2] == 112.5


def test_box_corner_projects_onto_its_silhouette(tmp_path):
    calib = _calib_roundtrip(tmp_path)
    world = empty_world()
    car = _car(9.0, -3.0, yaw=0.4, size=(4.5, 1.9, 1.45))
    world.objects = [car]
    frame = Renderer(make_rig(SMALL.width, SMALL.height)).render(world, np.random.default_rng(0))
    centre = car.box[:3] + np.array([0, 0, car.box[5] * 0.25])
    hits = misses = 0
    for ci, cam in enumerate(calib.cameras):
        ego2cam = invert_pose(cam.cam2ego)
        corners = box_corners_3d(car.box)[:4]  # the bottom corners lie on the (full-size) body
        inside = corners + 0.1 * (centre - corners) / np.linalg.norm(centre - corners, axis=1, keepdims=True)
        # 2 m above the corners: every ray there rises above the car (cameras sit higher than its roof)
        outside = corners + np.array([0.0, 0.0, 2.0])
        for pts, want in ((inside, True), (outside, False)):
            uv, z = project_points(cam.K, ego2cam, pts)
            for (u, v), zz in zip(uv, z):
                if zz > 0.5 and 0 <= u < cam.width and 0 <= v < cam.height:
                    got = frame.object_ids[ci, int(v), int(u)] == 1
                    assert got == want, (cam.name, u, v, want)
                    hits += want
                    misses += not want
    assert hits >= 4 and misses >= 4  # seen by at least one camera, both ways


def test_depth_at_ground_pixels_is_the_ray_plane_distance(tmp_path):
    calib = _calib_roundtrip(tmp_path)
    _, frame, gt = make_frame(11, 0, SMALL)
    depth = gt["depth"].astype(np.float64)
    assert (frame.surface == GROUND).mean() > 0.2
    for ci, cam in enumerate(calib.cameras):
        ground = frame.surface[ci] == GROUND
        ii, jj = np.nonzero(ground)
        rays = np.linalg.inv(cam.K) @ np.stack([jj + 0.5, ii + 0.5, np.ones_like(ii)])  # camera z = 1
        ez = (cam.rotation_matrix @ rays)[2]
        expected = -cam.translation[2] / ez  # the z = 0 plane, in camera-z metres
        np.testing.assert_allclose(depth[ci][ground], expected, rtol=2e-3)
        assert np.all(depth[ci][frame.surface[ci] == SKY] == 0)
        objects = frame.object_ids[ci] > 0
        if objects.any():  # objects stand in front of the ground behind them
            ii, jj = np.nonzero(objects)
            rays = np.linalg.inv(cam.K) @ np.stack([jj + 0.5, ii + 0.5, np.ones_like(ii)])
            behind = -cam.translation[2] / np.minimum((cam.rotation_matrix @ rays)[2], -1e-9)
            assert np.all(depth[ci][objects] <= behind * 1.002)


def test_ground_texture_lines_up_with_the_road_polygon(tmp_path):
    """Dark asphalt exactly where the calibrated ray meets the road polygon, bright verge elsewhere."""
    calib = _calib_roundtrip(tmp_path)
    road = Road(straight_points(np.array([0.0, 1.75]), np.array([1.0, 0.0]), -200.0, 200.0), 1, 1, 3.5,
                center_line="none", edge_lines=False)
    world = empty_world([road])
    world.look = Look(sun_strength=0.0, ambient=1.0, asphalt=np.full(3, 0.1), grass=np.full(3, 0.8),
                      fog_distance=1e9, noise=0.0)
    frame = Renderer(make_rig(SMALL.width, SMALL.height)).render(world, np.random.default_rng(0))
    checked = np.zeros(2, int)
    for ci, cam in enumerate(calib.cameras):
        ii, jj = np.nonzero(frame.surface[ci] == GROUND)
        rays = cam.rotation_matrix @ (np.linalg.inv(cam.K) @ np.stack([jj + 0.5, ii + 0.5, np.ones_like(ii)]))
        t = -cam.translation[2] / rays[2]
        gx, gy = cam.translation[0] + t * rays[0], cam.translation[1] + t * rays[1]
        near = np.hypot(gx, gy) < 25
        lum = frame.images[ci][ii, jj].mean(axis=1)
        on_road = near & (np.abs(gy - 1.75) < 3.5 - 0.25)
        off_road = near & (np.abs(gy - 1.75) > 3.5 + 0.25)
        assert np.all(lum[on_road] < 80) and np.all(lum[off_road] > 120), cam.name
        checked += np.array([on_road.sum(), off_road.sum()])
    assert checked.min() > 5000


def test_gt_masks_agree_with_object_footprints():
    grid = BevGrid()
    world, _, gt = make_frame(5, 0, SynthParams(width=120, height=68, grid=grid))
    xs, ys = grid.cell_centers()
    px, py = np.meshgrid(xs, ys, indexing="ij")
    expect = {0: np.zeros(grid.shape, bool), 1: np.zeros(grid.shape, bool)}
    n_vehicles = 0
    for obj in world.objects:
        if obj.kind == "vehicle":
            n_vehicles += 1
            c = box_corners_2d(obj.box)
            inside = np.ones(grid.shape, bool)
            for a, b in zip(c, np.roll(c, -1, axis=0)):  # counter-clockwise: left of every edge
                inside &= (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0]) >= -1e-9
            expect[0] |= inside
    assert n_vehicles >= 5
    masks = gt["masks"]
    assert np.array_equal(masks[CLASSES.index("vehicle")] > 0, expect[0])
    assert np.array_equal(gt["instance"] > 0, (masks[0] > 0) | (masks[1] > 0))
    # every pedestrian inside the grid owns at least the cell under its centre
    for i, obj in enumerate(world.objects):
        u, v = grid.to_pixels(obj.box[:2])
        if obj.kind == "pedestrian" and 0 <= u < grid.width and 0 <= v < grid.height:
            assert masks[1, int(v), int(u)] == 1 and gt["instance"][int(v), int(u)] == i + 1
    # offsets point from each object cell to its object's centre; the heatmap peaks there
    rr, cc = np.nonzero(gt["instance"])
    centres = grid.to_pixels(gt["obj_box"][gt["instance"][rr, cc] - 1, :2].astype(np.float64))
    np.testing.assert_allclose(rr + 0.5 + gt["offset"][0, rr, cc], centres[:, 1], atol=1e-4)
    np.testing.assert_allclose(cc + 0.5 + gt["offset"][1, rr, cc], centres[:, 0], atol=1e-4)
    for box in gt["obj_box"]:
        u, v = grid.to_pixels(box[:2].astype(np.float64))
        if 0 <= u < grid.width and 0 <= v < grid.height:  # within half a cell of the peak: sigma 1.5 cells
            assert gt["center"][int(v), int(u)] >= np.exp(-0.5 / (2 * 1.5**2)) - 1e-6
    assert gt["center"].max() <= 1.0 and (gt["center"] > 0.5).sum() < 20 * len(gt["obj_box"])
    assert gt["visibility"][rr, cc].min() >= 1
    # map layers: the ego stands on a road; lane boundaries lie on the drivable area
    drivable, lanes = masks[2] > 0, masks[3] > 0
    assert drivable[99:101, 99:101].all()
    assert lanes.sum() > 100 and not (lanes & ~drivable).any()


def test_visibility_drops_behind_another_object():
    renderer = Renderer(make_rig(SMALL.width, SMALL.height))
    grid = BevGrid(-30, 30, -30, 30, 0.5)
    front, hidden = _car(10.0, 0.0), _car(17.0, 0.1, size=(4.5, 1.8, 1.4))
    world = empty_world()
    world.objects = [front, hidden]
    _, gt = synthesize(world, renderer, grid, np.random.default_rng(0))
    alone = empty_world()
    alone.objects = [hidden]
    vis_alone = renderer.render(alone, np.random.default_rng(0)).visibility[0]
    v = gt["obj_visibility"]
    assert v[0] > 0.98 and vis_alone > 0.98
    assert v[1] < 0.4
    assert list(gt["obj_vis_token"]) == [4, 1]
    u, r = grid.to_pixels(np.array(hidden.box[:2])).astype(int)
    assert gt["visibility"][r, u] == 1 and gt["instance"][r, u] == 2


def test_cli_refuses_a_non_empty_out_dir(tmp_path, monkeypatch, capsys):
    from gaussianbev.cli.main import main

    out = tmp_path / "busy"
    out.mkdir()
    (out / "notes.txt").write_text("mine")

    def run(*args):
        monkeypatch.setattr(sys, "argv", ["gbev", "synth", *args])
        with pytest.raises(SystemExit) as e:
            main()
        return e.value.code, capsys.readouterr()

    tiny = ["--frames", "1", "--width", "64", "--height", "36", "--grid-extent", "10"]
    code, io = run("--out", str(out), *tiny)
    assert code == 2
    assert io.err.strip() == f"error: {out}: directory exists and is not empty (pass --overwrite to replace it)"
    code, io = run("--out", str(out), *tiny, "--overwrite")
    assert code == 2 and "not a scene dir (no calib.json); refusing to overwrite it" in io.err
    assert (out / "notes.txt").read_text() == "mine"

    scene = tmp_path / "scene"
    code, io = run("--out", str(scene), *tiny, "--preview")
    assert code == 0 and "frames/s" in io.out and (scene / "preview.png").is_file()
    code, io = run("--out", str(scene), *tiny)
    assert code == 2 and "directory exists and is not empty" in io.err
    code, io = run("--out", str(scene), *tiny, "--overwrite", "--seed", "3")
    assert code == 0 and SceneDir(scene).calib.meta["seed"] == 3 and not (scene / "preview.png").exists()
    code, io = run("--out", str(tmp_path / "x"), "--frames", "0")
    assert code == 2 and "--frames must be at least 1" in io.err


# ----------------------------------------------------------------------------------------------
# The ground truth's cell rule (roads.py, docs/synthetic-world.md): NumPy only, exact at cell centres


def _l1_to_segments(pc, pr, a, b):
    """Brute force: least L1 distance from points (pc, pr) to segments a -> b, in cell units.

    |p - s(t)|_1 is convex and piecewise linear in t, so its minimum is at an end of the segment or
    where one coordinate difference vanishes."""
    best = np.full(pc.shape, np.inf)
    for (ac, ar), (bc, br) in zip(a, b):
        best = np.minimum(best, np.minimum(np.abs(pc - ac) + np.abs(pr - ar), np.abs(pc - bc) + np.abs(pr - br)))
        if bc != ac:
            on = (min(ac, bc) <= pc) & (pc <= max(ac, bc))
            best = np.where(on, np.minimum(best, np.abs(pr - (ar + (pc - ac) * ((br - ar) / (bc - ac))))), best)
        if br != ar:
            on = (min(ar, br) <= pr) & (pr <= max(ar, br))
            best = np.where(on, np.minimum(best, np.abs(pc - (ac + (pr - ar) * ((bc - ac) / (br - ar))))), best)
    return best


def _rule(grid: BevGrid, pts: np.ndarray, polygon: bool) -> np.ndarray:
    """The documented rule, cell by cell: the cell's diamond (|du| + |dv| <= 1/2 around its centre)
    meets the closed polygon (centre inside, even-odd, or an edge within L1 distance 1/2) / polyline."""
    px = grid.to_pixels(pts) - 0.5  # cell centres on integers
    pr, pc = np.meshgrid(np.arange(grid.height, dtype=float), np.arange(grid.width, dtype=float), indexing="ij")
    a, b = (px, np.roll(px, -1, axis=0)) if polygon else (px[:-1], px[1:])
    hit = _l1_to_segments(pc, pr, a, b) <= 0.5
    if polygon:
        inside = np.zeros(grid.shape, bool)
        for (ac, ar), (bc, br) in zip(a, b):
            if ar != br:
                inside ^= (min(ar, br) <= pr) & (pr < max(ar, br)) & (ac + (pr - ar) * (bc - ac) / (br - ar) > pc)
        hit |= inside
    return hit


def test_cell_rule_matches_brute_force_including_ties():
    grid = BevGrid(-10, 10, -12, 12, 0.5)
    rng = np.random.default_rng(3)
    for t in range(60):
        if t % 3 == 0:  # vertices on a quarter-cell lattice: centres exactly on edges, L1 distances exactly 1/2
            poly = rng.integers(-48, 48, (int(rng.integers(3, 8)), 2)) * 0.25
        elif t % 3 == 1:
            poly = rng.uniform(-14, 14, (int(rng.integers(3, 10)), 2))
        else:  # a box footprint, also through the convex path the world layout uses
            poly = box_corners_2d(np.r_[rng.uniform(-12, 12, 2), 0, rng.uniform(0.1, 6, 2), 1, rng.uniform(-4, 4)])
            assert np.array_equal(convex_cells(grid, poly), _rule(grid, poly, True)), poly
        assert np.array_equal(polygon_cells(grid, [poly]), _rule(grid, poly, True)), poly
        line = poly[: max(2, len(poly) - 1)]
        assert np.array_equal(line_cells(grid, [line]), _rule(grid, line, False)), line
    # a line exactly along a cell border covers both cells beside it (ties are inclusive)
    cols = np.nonzero(line_cells(grid, [np.array([[-3.0, 0.5], [3.0, 0.5]])]).any(axis=0))[0]
    assert cols.tolist() == [22, 23]


def test_gt_of_a_hand_made_road_cell_by_cell():
    """A straight road x in [-3, 3], y in [-1.5, 1.7] (centre line y = 0.1) on a 20 x 20 grid."""
    grid = BevGrid(-5, 5, -5, 5, 0.5)
    road = Road(straight_points(np.array([0.0, 0.1]), np.array([1.0, 0.0]), -3.0, 3.0), 1, 1, 1.6,
                center_line="solid", edge_lines=False)
    world = World(roads=[road])
    gt = bev_ground_truth(world, grid, np.zeros(0), np.zeros((6, 2, 2)))
    xs, ys = grid.cell_centers()
    x, y = xs[:, None], ys[None, :]
    res = grid.resolution
    # drivable: the rectangle grown by the half-cell diamond (L1 distance <= res / 2 from its centre)
    out_x, out_y = np.maximum(np.abs(x) - 3.0, 0), np.maximum(np.abs(y - 0.1) - 1.6, 0)
    drivable = out_x + out_y <= res / 2 + 1e-9
    assert np.array_equal(gt["masks"][CLASSES.index("drivable_area")] > 0, drivable)
    # rows 3 / 16 (x = +-3.25, exactly half a cell out: a tie, covered) hold the 6 cells with y inside;
    # rows 4-15 add y = 1.75 (0.1 cell out) and y = -1.75 (a tie); (3.25, 1.75) is 0.6 cells out in L1
    assert drivable.sum(axis=1).tolist() == [0] * 3 + [6] + [8] * 12 + [6] + [0] * 3
    assert np.nonzero(drivable[4])[0].tolist() == list(range(6, 14))
    # lane boundary: the centre line (one cell wide: |y - 0.1| = 0.15 m < res / 2 only at y = 0.25)
    # plus the road edges, drivable cells with a non-drivable 4-neighbour inside the grid
    line = np.maximum(np.abs(x) - 3.0, 0) + np.abs(y - 0.1) <= res / 2
    pad = np.pad(drivable, 1, constant_values=True)
    ring = drivable & ~(pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:])
    assert np.nonzero(line.any(axis=0))[0].tolist() == [9] and line.sum() == 12
    assert np.array_equal(gt["masks"][CLASSES.index("lane_boundary")] > 0, line | ring)


def test_lane_dividers_stop_at_junctions():
    grid = BevGrid(-20, 20, -20, 20, 0.5)
    main = Road(straight_points(np.array([0.0, 0.0]), np.array([1.0, 0.0]), -30.0, 30.0), 2, 2, 3.5)
    cross = Road(straight_points(np.array([5.0, 0.0]), np.array([0.0, 1.0]), -30.0, 30.0), 1, 1, 3.5)
    gt = bev_ground_truth(World(roads=[main, cross]), grid, np.zeros(0), np.zeros((6, 2, 2)))
    lanes = gt["masks"][CLASSES.index("lane_boundary")] > 0
    both = polygon_cells(grid, [main.polygon()]) & polygon_cells(grid, [cross.polygon()])
    assert both.sum() > 150 and not lanes[both].any()
    assert lanes.sum() > 300 and not (lanes & ~(gt["masks"][CLASSES.index("drivable_area")] > 0)).any()


def test_ground_truth_and_layout_use_no_opencv(monkeypatch):
    """World layout and every GT array are NumPy only: with all of cv2's functions raising they come
    out the same as `make_frame`'s; only the images (rendering, between the two) use cv2."""
    import cv2

    def refuse(*args, **kwargs):
        raise AssertionError("OpenCV called while building the world layout or the ground truth")

    _, _, want = make_frame(4, 0, SMALL)
    renderer = renderer_for(SMALL.width, SMALL.height)
    names = [n for n in dir(cv2) if not n.startswith("_") and callable(getattr(cv2, n))
             and not isinstance(getattr(cv2, n), type)]
    assert {"fillPoly", "polylines", "line", "erode", "dilate"} <= set(names)
    rng = frame_rng(4, 0)
    with monkeypatch.context() as m:
        for n in names:
            m.setattr(cv2, n, refuse)
        world = random_world(rng, len(renderer.cameras))
    frame = renderer.render(world, rng)  # the images: cv2 allowed
    with monkeypatch.context() as m:
        for n in names:
            m.setattr(cv2, n, refuse)
        gt = bev_ground_truth(world, SMALL.grid, frame.visibility, frame.depth)
    assert set(gt) == set(want) and len(world.objects) > 0
    for k in want:
        assert np.array_equal(gt[k], want[k]), k
