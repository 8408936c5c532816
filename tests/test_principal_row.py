"""The principal-row crop (`preprocess.plan_camera`, a model dir's `input.principal_row`): other sensor shapes
see the horizon where training did, and the training rig's shape is cropped exactly as before."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from gaussianbev.runtime.engine.manifest import InputSpec, ModelDirError, read_manifest
from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIR, DEFAULT_MODEL_DIRS
from gaussianbev.runtime.engine.rig import RigInput
from gaussianbev.runtime.geometry.preprocess import plan_camera, plan_resize_crop
from gaussianbev.runtime.scene.scene_format import Calib, Camera

HW = (112, 240)
ROW = 44.5  # where the bottom-rows crop puts a 16:9 camera's centred principal point at 112x240


def k_of(w: int, h: int, cy: float | None = None) -> np.ndarray:
    return np.array([[w * 0.8, 0.0, w / 2], [0.0, w * 0.8, h / 2 if cy is None else cy], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("wh", [(400, 225), (1600, 900), (224, 126), (800, 450)])
def test_the_training_rigs_shape_gets_the_bottom_rows_crop_exactly(wh):
    default = plan_resize_crop(wh, HW)
    assert default.adjust_k(k_of(*wh))[1, 2] == pytest.approx(ROW)
    assert plan_camera(wh, wh[1] / 2, HW, ROW) == default
    assert plan_camera(wh, wh[1] / 2, HW, None) == default


def test_a_4_3_sensor_gets_its_principal_point_on_the_row():
    """lowres6's 224x168: resized to 240x180, the bottom rows put the principal point on row 22."""
    assert plan_resize_crop((224, 168), HW).adjust_k(k_of(224, 168))[1, 2] == pytest.approx(22.0)
    plan = plan_camera((224, 168), 84.0, HW, ROW)
    assert (plan.resized_w, plan.resized_h, plan.crop_left, plan.crop_top) == (240, 180, 0, 46)  # 45.5 rounds up
    assert plan.adjust_k(k_of(224, 168))[1, 2] == pytest.approx(44.0)
    plan = plan_camera((400, 300), 150.0, HW, ROW)  # nuscenes6-400x300: 240x180 too
    assert plan.crop_top == 46


def test_the_window_stays_inside_the_image():
    """A principal point near the top or bottom of the image: the crop is clamped, never padded."""
    assert plan_camera((224, 168), 5.0, HW, ROW).crop_top == 0
    assert plan_camera((224, 168), 165.0, HW, ROW).crop_top == 180 - 112
    wide = plan_camera((800, 200), 100.0, HW, ROW)  # wider than 240:112: the resize covers the height, no rows to move
    assert (wide.resized_h, wide.crop_top) == (112, 0)


def test_rig_input_applies_the_row_to_each_camera():
    cams = [Camera(name="A", width=224, height=168, K=k_of(224, 168), translation=np.zeros(3),
                   rotation=np.array([0.5, -0.5, 0.5, -0.5])),
            Camera(name="B", width=400, height=225, K=k_of(400, 225), translation=np.zeros(3),
                   rotation=np.array([0.5, -0.5, 0.5, -0.5]))]
    rig = RigInput.build(Calib(cameras=cams), HW, ROW)
    assert rig.k[:, 1, 2].tolist() == pytest.approx([44.0, 44.5])
    assert rig.plans[1] == plan_resize_crop((400, 225), HW)
    old = RigInput.build(Calib(cameras=cams), HW)
    assert old.k[:, 1, 2].tolist() == pytest.approx([22.0, 44.5])
    x = rig.prepare([np.full((168, 224, 3), 128, np.uint8), np.full((225, 400, 3), 128, np.uint8)])
    assert x.shape == (2, 3) + HW


def test_input_spec_round_trip_and_older_manifests():
    spec = InputSpec(112, 240, principal_row=ROW)
    assert InputSpec.from_dict(spec.to_dict()) == spec
    d = InputSpec(112, 240).to_dict()
    assert "principal_row" not in d and InputSpec.from_dict(d).principal_row is None  # written before the field
    assert spec.runtime_mismatch() is None


@pytest.mark.parametrize("value, why", [(float("nan"), "nan"), (500.0, "500"), (-1.0, "-1")])
def test_a_principal_row_off_the_input_is_refused(tmp_path, value, why):
    dst = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL_DIR, dst)
    doc = json.loads((dst / "manifest.json").read_text())
    doc["input"]["principal_row"] = value
    (dst / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(ModelDirError, match=f"input.principal_row must be a row of the 112-row network input, "
                                            f"got {why}"):
        read_manifest(dst, verify=False)


def test_the_shipped_models_keep_the_training_rigs_row():
    """Both shipped dirs crop on the row their envelope's training cameras have (nuscenes6: 44.5)."""
    for d in DEFAULT_MODEL_DIRS.values():
        m = read_manifest(d, verify=False)
        assert m.input.principal_row == m.model_card["training_rig"]["principal_row_px"] == ROW, d
        assert dataclasses.replace(m.input, principal_row=None) == InputSpec(112, 240)


def test_export_writes_the_training_rigs_row_and_the_runtime_crops_on_it(tmp_path, tiny_config, random_model,
                                                                         write_scene):
    """A checkpoint whose training data is here: its model dir's input carries the row of its training
    cameras (write_scene's 96x54 at the tiny 32x64 input: 14), and the pipeline plans a 4:3 camera's crop on it."""
    pytest.importorskip("torch", reason="the export side needs the train extra")
    from gaussianbev.export.onnx_export import export_checkpoint
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.training.checkpoint import save_checkpoint

    write_scene(tmp_path / "data" / "a", 1)
    ckpt = tmp_path / "run.pt"
    cfg = tiny_config()
    save_checkpoint(ckpt, random_model(cfg).state_dict(), cfg, step=1,
                    train_options={"data": str(tmp_path / "data"), "augment": True})
    out = export_checkpoint(ckpt, tmp_path / "model", single_graph=False).out_dir
    m = read_manifest(out)
    hw = (cfg.input_h, cfg.input_w)
    assert m.input.principal_row == m.model_card["training_rig"]["principal_row_px"]
    assert m.input.principal_row == plan_resize_crop((96, 54), hw).adjust_k(k_of(96, 54))[1, 2] == 14.0
    pipe = Pipeline.open(out, splat="numpy", threads=1)
    cam = Camera(name="A", width=224, height=168, K=k_of(224, 168), translation=np.zeros(3),
                 rotation=np.array([0.5, -0.5, 0.5, -0.5]))
    with pytest.warns(Warning):  # a 4:3 sensor at another resolution: outside its envelope
        rig = pipe.rig(Calib(cameras=[cam]))
    assert rig.plans[0] == plan_camera((224, 168), 84.0, hw, m.input.principal_row)
    assert abs(rig.k[0, 1, 2] - m.input.principal_row) <= 0.5
