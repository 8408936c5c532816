"""The training rig envelope: what the shipped model saw, the rigs outside it, one warning."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest

from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.engine.rig_envelope import envelope, ground_coverage, outside
from gaussianbev.runtime.errors import GbevWarning
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.scene.scene_format import Calib

presets = pytest.importorskip("gaussianbev.data.synth.rig_presets")
HW = (112, 240)
DOCS_RIGS = Path(__file__).resolve().parent.parent / "docs" / "rigs"


def calib_of(name: str, jitter: int | None = None) -> Calib:
    rig = presets.preset_rig(name)
    return Calib(cameras=list((rig.jittered(jitter) if jitter is not None else rig).cameras))


@pytest.fixture(scope="module")
def env():
    from gaussianbev.data.dataset import Augmentation

    return envelope([calib_of("nuscenes6")], HW, dataclasses.asdict(Augmentation()))


def test_remounts_measured_harmless_stay_inside(env):
    assert outside(calib_of("nuscenes6"), HW, env) == []
    for seed in range(8):  # +-10 cm, +-3 deg: -0.5 to -1.7 vehicle IoU in docs/rigs.md
        assert outside(calib_of("nuscenes6", seed), HW, env) == [], seed


@pytest.mark.parametrize("name, expected", [
    ("front5", ["5 cameras (trained on 6)", "yaw "]),
    ("high6", ["mount height 2.00 to 2.07 m on all 6 cameras", "pitch 6.0 deg"]),
    ("wide4", ["4 cameras", "focal length in the network input 69 px"]),
    ("lowres6", ["principal-point row in the network input 22 px on all 6 cameras"]),
])
def test_rigs_that_lost_iou_are_outside_with_the_reason(env, name, expected):
    text = "; ".join(outside(calib_of(name), HW, env))
    for phrase in expected:
        assert phrase in text, text


def test_augmentation_widens_the_envelope():
    from gaussianbev.data.dataset import Augmentation

    aug = dataclasses.asdict(dataclasses.replace(Augmentation(), shift_m=(0.0, 0.0, 0.6), turn_deg=(0.0, 6.0, 0.0),
                                                 min_cameras=4))
    wide = envelope([calib_of("nuscenes6")], HW, aug)
    assert outside(calib_of("high6"), HW, wide) == []
    assert "cameras" not in "; ".join(outside(calib_of("front5"), HW, wide))


def test_the_shipped_model_warns_once_on_a_rig_it_never_saw():
    pipe = Pipeline.open(None, splat="numpy", threads=1)
    assert pipe.manifest.model_card["training_rig"]["cameras"] == [6, 6]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        pipe.rig(calib_of("nuscenes6", 0))
        pipe.rig(calib_of("front5"))
        pipe.rig(calib_of("front5"))  # another Calib object of the same rig: the same line, shown once
    lines = [str(w.message) for w in caught if issubclass(w.category, GbevWarning)]
    assert len(lines) == 1 and lines[0].startswith("default_model (float32) was not trained for this rig: 5 cameras")
    assert "its cameras see 89 % of the BeV ground (the training rig 98 %)" in lines[0]
    assert "\n" not in lines[0]


def test_export_records_the_rig_of_the_training_data(tmp_path, write_scene):
    pytest.importorskip("torch", reason="the export side needs the train extra")
    from gaussianbev.export.training_rig import training_rig

    write_scene(tmp_path / "data" / "a", 1)
    rig = training_rig({"data": str(tmp_path / "data"), "augment": False}, HW)
    assert rig["cameras"] == [6, 6] and "1 calib.json" in rig["source"]
    # the same poses on 96x54 images, 16:9: only their resolution differs, and the principal row is the same
    assert outside(calib_of("nuscenes6"), HW, rig) == [
        "image resize to the network input 0.60x on all 6 cameras (trained 2.50 to 2.50x)"]
    assert rig["principal_row_px"] == 44.5
    assert training_rig({"data": str(tmp_path / "missing")}, HW) is None
    assert training_rig({"data": "nuscenes:/data"}, HW) is None and training_rig(None, HW) is None


def test_ground_coverage_is_the_cameras_field_of_view():
    """One forward camera, 90 deg wide: the ground ahead inside +-45 deg is covered, beside and behind it not."""
    grid = BevGrid(-20.0, 20.0, -20.0, 20.0, 1.0)
    rig = presets.preset_rig("nuscenes6")
    front = next(c for c in rig.cameras if c.name == "CAM_FRONT")
    w = front.width
    k = np.array([[w / 2, 0, w / 2], [0, w / 2, front.height / 2], [0, 0, 1]], dtype=np.float64)
    cam = dataclasses.replace(front, K=k)
    seen = ground_coverage(Calib(cameras=[cam]), HW, grid)
    xs, ys = grid.cell_centers()

    def at(x, y):
        return seen[np.argmin(abs(xs - x)), np.argmin(abs(ys - y))]

    x0, y0 = float(cam.translation[0]), float(cam.translation[1])
    assert at(x0 + 15.5, y0 + 11.5) and at(x0 + 15.5, y0 - 11.5)  # 37 deg off the axis
    assert not at(x0 + 10.5, y0 + 15.5) and not at(x0 + 10.5, y0 - 15.5)  # 56 deg
    assert not at(x0 - 5.5, y0)  # behind it
    assert seen.sum() < seen.size / 3


def test_ground_no_camera_sees_is_named():
    """front5 leaves the wedge behind the car unseen (88.6 % covered; vehicle IoU -8.1 over every cell,
    -0.1 over its covered ones in docs/rigs.md); the re-mounts and the other 6-camera rigs stay within 2
    points of nuscenes6's 97.8 %."""
    from gaussianbev.data.dataset import Augmentation

    grid = BevGrid(-25.0, 25.0, -25.0, 25.0, 0.5)  # the shipped model's
    env = envelope([calib_of("nuscenes6")], HW, dataclasses.asdict(Augmentation()), grid=grid)
    assert env["covered"] == pytest.approx(0.9776, abs=1e-4)
    assert ground_coverage(calib_of("front5"), HW, grid).mean() == pytest.approx(0.886, abs=1e-3)
    text = "; ".join(outside(calib_of("front5"), HW, env, grid))
    assert "its cameras see 89 % of the BeV ground (the training rig 98 %)" in text, text
    for seed in range(8):
        assert outside(calib_of("nuscenes6", seed), HW, env, grid) == [], seed
    for name in ("high6", "wide4", "lowres6"):
        assert "BeV ground" not in "; ".join(outside(calib_of(name), HW, env, grid)), name
    assert "BeV ground" not in "; ".join(outside(calib_of("front5"), HW, {k: v for k, v in env.items()
                                                                           if k != "covered"}, grid))


def test_focal_and_principal_jitter_do_not_widen_the_envelope():
    """The fine-tune with focal +-20 % and principal point +-15 % still lost 14.7 (wide4) and 8.7 (lowres6)
    vehicle IoU against its nuscenes6 (docs/rigs.md): those rigs stay outside for a model trained so."""
    from gaussianbev.data.dataset import Augmentation

    aug = dataclasses.asdict(dataclasses.replace(Augmentation(), focal=0.2, principal=0.15))
    env = envelope([calib_of("nuscenes6")], HW, aug)
    assert "focal length in the network input 69 px" in "; ".join(outside(calib_of("wide4"), HW, env))
    assert "principal-point row in the network input 22 px" in "; ".join(outside(calib_of("lowres6"), HW, env))
    for seed in range(8):
        assert outside(calib_of("nuscenes6", seed), HW, env) == [], seed


def test_the_principal_row_crop_takes_the_aspect_off_and_the_resolution_stays():
    """Under the shipped model's principal row (44.5), 4:3 sensors keep the horizon where training had it:
    400x300 is inside (51.0 vehicle against nuscenes6's 51.5), lowres6 is outside only for its resolution
    (enlarged 1.07x: -4.1), and 800x450 (shrunk 0.30x: -1.4 / -1.7) is named too (docs/rigs.md)."""
    from gaussianbev.data.dataset import Augmentation

    env = envelope([calib_of("nuscenes6")], HW, dataclasses.asdict(Augmentation()))
    row = env["principal_row_px"]
    assert row == 44.5 and env["resize"] == pytest.approx([0.542, 0.658], abs=1e-3)  # 0.6x, scaled 0.9-1.1
    rigs = {name: presets.resolve_rig(str(DOCS_RIGS / f"{name}.json"))
            for name in ("nuscenes6-400x300", "nuscenes6-800x450")}

    def calib(name):
        return Calib(cameras=list(rigs[name].cameras)) if name in rigs else calib_of(name)

    assert outside(calib("nuscenes6-400x300"), HW, env, principal_row=row) == []
    assert "principal-point row" in "; ".join(outside(calib("nuscenes6-400x300"), HW, env))  # the bottom-rows crop
    assert outside(calib_of("lowres6"), HW, env, principal_row=row) == [
        "image resize to the network input 1.07x on all 6 cameras (trained 0.54 to 0.66x)"]
    assert "image resize to the network input 0.30x" in "; ".join(outside(calib("nuscenes6-800x450"), HW, env,
                                                                           principal_row=row))
    for seed in range(8):
        assert outside(calib_of("nuscenes6", seed), HW, env, principal_row=row) == [], seed
