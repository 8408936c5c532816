"""Rigs as data: presets, rig files, jitter, one-line errors for bad rigs, and a 5-camera scene
that renders the same world as nuscenes6 and runs through the shipped model end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gaussianbev.data.synth import SynthParams, generate_scene_dir, make_frame
from gaussianbev.data.synth.rig import RIG, Rig, default_rig, make_rig
from gaussianbev.data.synth.rig_file import read_rig
from gaussianbev.data.synth.rig_presets import FRONT5, PRESETS, preset_rig, resolve_rig
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.geometry.transforms import quat_to_matrix
from gaussianbev.runtime.scene.scene_format import SceneDir

REPO = Path(__file__).resolve().parent.parent
GRID = BevGrid(-20, 20, -20, 20, 0.5)


def _yaw_pitch(cam) -> tuple[float, float]:
    axis = cam.rotation_matrix[:, 2]  # optical axis in the ego frame
    return np.degrees(np.arctan2(axis[1], axis[0])), -np.degrees(np.arcsin(axis[2]))


def _hfov(cam) -> float:
    return 2 * np.degrees(np.arctan(cam.width / 2 / cam.K[0, 0]))


def test_presets_are_the_rigs_the_issue_names():
    rigs = {name: preset_rig(name) for name in PRESETS}
    assert list(rigs) == ["nuscenes6", "front5", "high6", "wide4", "lowres6"]
    for rig in rigs.values():
        rig.check(BevGrid())  # every camera sees the default grid
    base = rigs["nuscenes6"].cameras
    assert rigs["nuscenes6"].key() == default_rig().key()
    front5 = rigs["front5"].cameras
    assert len(front5) == 5 and all(abs(_yaw_pitch(c)[0]) < 125 for c in front5)  # nothing looks backwards
    assert sorted(round(_hfov(c)) for c in front5) != sorted(round(_hfov(c)) for c in base[:5])
    for hi, lo in zip(rigs["high6"].cameras, base):
        assert hi.translation[2] == pytest.approx(lo.translation[2] + 0.5)
        assert _yaw_pitch(hi)[1] == pytest.approx(6.0) and _yaw_pitch(hi)[0] == pytest.approx(_yaw_pitch(lo)[0])
    wide = rigs["wide4"].cameras
    assert len(wide) == 4 and all(_hfov(c) == pytest.approx(120) for c in wide)
    low = rigs["lowres6"].cameras
    assert low[0].width * low[0].height < base[0].width * base[0].height
    assert low[0].width / low[0].height == pytest.approx(4 / 3)
    assert [_hfov(c) for c in low] == pytest.approx([_hfov(c) for c in base])


def test_a_five_camera_rig_renders_the_same_world_as_nuscenes6(tmp_path):
    small = Rig.of("front5-small", make_rig(96, 54, FRONT5))
    params = SynthParams(grid=GRID, rig=small)
    generate_scene_dir(tmp_path / "s", 1, seed=1000, params=params)
    scene = SceneDir(tmp_path / "s")
    assert scene.calib.names == [s.name for s in FRONT5]
    assert scene.calib.meta["params"]["rig"] == "front5-small"
    gt = scene.load_gt("000000")
    assert gt["depth"].shape == (5, 54, 96)
    world, _, gt6 = make_frame(1000, 0, SynthParams(width=96, height=54, grid=GRID))
    assert np.array_equal(gt["masks"], gt6["masks"])  # the same roads and objects, seen by other cameras
    assert np.array_equal(gt["obj_box"], gt6["obj_box"])
    # and a scene dir's calib.json is itself a rig file: rendering it again gives the same cameras
    again = resolve_rig(str(tmp_path / "s"))
    assert again.names == small.names and np.allclose([c.K for c in again.cameras], [c.K for c in small.cameras])


def test_rig_files_take_fx_fy_and_yaw_pitch_roll_or_k_and_quaternions(tmp_path):
    cam = make_rig(200, 100, RIG[:1])[0]
    by_angles = {"name": "front", "cameras": [{
        "name": "CAM_FRONT", "width": 200, "height": 100, "fx": cam.K[0, 0], "fy": cam.K[1, 1], "cx": 100, "cy": 50,
        "translation": list(RIG[0].translation), "yaw_deg": RIG[0].yaw_deg, "pitch_deg": RIG[0].pitch_deg}]}
    by_matrix = {"cameras": [cam.to_dict()]}
    for name, d in (("angles.json", by_angles), ("calib.json", by_matrix)):
        (tmp_path / name).write_text(json.dumps(d))
        rig = read_rig(tmp_path / name)
        (got,) = rig.cameras
        assert np.allclose(got.K, cam.K) and np.allclose(got.translation, cam.translation)
        assert np.allclose(got.rotation_matrix, cam.rotation_matrix, atol=1e-12)
    assert read_rig(tmp_path / "angles.json").name == "front"
    rolled = dict(by_angles["cameras"][0], roll_deg=90.0)
    (tmp_path / "roll.json").write_text(json.dumps({"cameras": [rolled]}))
    (got,) = read_rig(tmp_path / "roll.json").cameras
    # a roll of +90 turns the camera's right side down: its x axis is where its y axis (down) was
    assert np.allclose(got.rotation_matrix[:, 0], cam.rotation_matrix[:, 1], atol=1e-9)
    assert np.allclose(got.rotation_matrix[:, 2], cam.rotation_matrix[:, 2])


def test_jitter_moves_every_camera_within_its_bounds_reproducibly():
    base = preset_rig("nuscenes6")
    a, b, c = base.jittered(0), base.jittered(0), base.jittered(1)
    assert a.key() == b.key() and a.key() != c.key() and a.name == "nuscenes6+jitter0"
    for cam, orig in zip(a.cameras, base.cameras):
        shift = cam.translation - orig.translation
        assert np.all(np.abs(shift) <= 0.1) and np.linalg.norm(shift) > 0
        rel = orig.rotation_matrix.T @ cam.rotation_matrix
        angle = np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)))
        assert 0 < angle <= 3 * 3 + 1e-9  # three turns of at most 3 degrees
        r = quat_to_matrix(cam.rotation)
        assert np.allclose(r.T @ r, np.eye(3)) and np.linalg.det(r) == pytest.approx(1.0)
        assert np.array_equal(cam.K, orig.K)


def _cam(**kw) -> dict:
    d = {"name": "CAM_A", "width": 64, "height": 36, "fx": 40.0, "fy": 40.0, "translation": [1.0, 0.0, 1.5],
         "yaw_deg": 0.0, "pitch_deg": 5.0}
    d.update(kw)
    return {k: v for k, v in d.items() if v is not None}


BAD_RIGS = {
    "looks at nothing": ([_cam(pitch_deg=-60.0)], "camera CAM_A sees no ground inside the BeV grid"),
    "zero quaternion": ([_cam(yaw_deg=None, pitch_deg=None, rotation=[0, 0, 0, 0])], "rotation quaternion is zero"),
    "non-unit quaternion": ([_cam(yaw_deg=None, pitch_deg=None, rotation=[0.6, 0.6, -0.6, 0.6])],
                            "has norm 1.200000; it must be unit"),
    "NaN": ([_cam(fy=float("nan"))], "camera CAM_A fy is not a finite number"),
    "duplicated name": ([_cam(), _cam(yaw_deg=180.0)], "camera name CAM_A is used twice"),
    "fx <= 0": ([_cam(fx=0.0)], "camera CAM_A fx must be > 0, got 0"),
    "fy <= 0": ([_cam(fy=-40.0)], "camera CAM_A fy must be > 0, got -40"),
    "K with fx <= 0": ([_cam(fx=None, fy=None, K=[[-40, 0, 32], [0, 40, 18], [0, 0, 1]])], "fx must be > 0"),
    "below ground": ([_cam(translation=[1.0, 0.0, -0.2])], "at or below the ground plane"),
    "mixed sizes": ([_cam(), _cam(name="CAM_B", width=32)], "different image sizes 32x36, 64x36"),
}


@pytest.mark.parametrize("case", list(BAD_RIGS))
def test_bad_rig_files_get_one_line_errors_naming_file_and_problem(case, tmp_path, run_cli):
    cams, message = BAD_RIGS[case]
    path = tmp_path / "rig.json"
    path.write_text(json.dumps({"cameras": cams}))  # json writes NaN as the literal NaN, which it also reads
    code, _, err = run_cli(["synth", "--rig", path, "--out", tmp_path / "out", "--frames", "1", "--grid-extent", "20"])
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith(f"error: {path}: ") and message in lines[0], lines[0]
    assert not (tmp_path / "out").exists()


def test_cli_lists_rigs_and_refuses_what_it_cannot_use(tmp_path, run_cli):
    code, out, _ = run_cli(["synth", "--list-rigs"])
    assert code == 0 and [line.split()[0] for line in out.strip().splitlines()] == list(PRESETS)
    assert "5 cameras" in out and "no lens distortion" in out
    code, _, err = run_cli(["synth", "--rig", "nope", "--out", tmp_path / "x"])
    assert code == 2 and "--rig nope: neither a preset (nuscenes6, front5" in err
    code, _, err = run_cli(["synth", "--rig", "wide4", "--width", "200", "--out", tmp_path / "x"])
    assert code == 2 and "--width/--height size the default rig" in err
    code, _, err = run_cli(["synth", "--rig", "wide4"])
    assert code == 2 and "--out is required" in err


def test_cli_default_rig_by_name_writes_the_files_of_no_rig(tmp_path, run_cli):
    tiny = ["--frames", "1", "--grid-extent", "10", "--seed", "4"]
    assert run_cli(["synth", "--out", tmp_path / "a", *tiny])[0] == 0
    assert run_cli(["synth", "--out", tmp_path / "b", "--rig", "nuscenes6", *tiny])[0] == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)
    code, out, err = run_cli(["synth", "--out", tmp_path / "j", "--rig-jitter", "3", *tiny])
    assert code == 0, err
    calib = json.loads((tmp_path / "j" / "calib.json").read_text())
    assert calib["meta"]["params"]["rig"] == "nuscenes6+jitter3"
    assert calib["cameras"] == [c.to_dict() for c in default_rig().jittered(3).cameras]


def test_shipped_model_runs_end_to_end_on_a_five_camera_scene(tmp_path, run_cli):
    """The runtime takes any camera count: the default model on front5 frames."""
    code, _, err = run_cli(["synth", "--rig", "front5", "--out", tmp_path / "s", "--frames", "1", "--seed", "1000",
                            "--grid-extent", "25"])
    assert code == 0, err
    code, _, err = run_cli(["eval", "--model", REPO / "runtime" / "default_model", "--data", tmp_path / "s",
                            "--json", tmp_path / "r.json", "--threads", "1"])
    assert code == 0, err
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["frames"] == 1
    assert res["iou"]["drivable_area"] > 50  # a model that sees the road, not a graph that merely ran


@pytest.mark.parametrize("path", sorted((REPO / "docs" / "rigs").glob("*.json")), ids=lambda p: p.name)
def test_the_rig_files_of_the_docs_read_and_see_the_grid(path):
    rig = read_rig(path)
    rig.check(BevGrid())
    assert rig.name == path.stem and len(rig.cameras) == 6
