"""The runtime evaluation path (gbev eval --model, gbev demo) agrees with the torch one."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from gaussianbev.cli.main import app
from gaussianbev.runtime.errors import UserError

runner = CliRunner()


@pytest.fixture(scope="module")
def scene(tmp_path_factory, tiny_config):
    from gaussianbev.data.synth import SynthParams, generate_scene_dir

    out = tmp_path_factory.mktemp("evalscene") / "scene"
    generate_scene_dir(out, frames=3, seed=5, params=SynthParams(width=96, height=54, grid=tiny_config().bev))
    return out


def test_runtime_iou_counts_match_torch(scene, exported):
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.evaluation.evaluator import evaluate_pipeline
    from gaussianbev.training.evaluate import evaluate_checkpoint

    ex = exported
    for min_vis in (0, 2):
        torch_res = evaluate_checkpoint(ex.ckpt, scene, min_visibility=min_vis, device="cpu")
        rt_res = evaluate_pipeline(Pipeline(ex.model_dir, splat="numpy"), scene, min_visibility=min_vis)
        assert rt_res["frames"] == torch_res["frames"] == 3
        for name, c in torch_res["counts"].items():
            r = rt_res["counts"][name]
            assert r["gt_pixels"] == c["gt_pixels"], name  # same ground truth, same ignore mask
            # probabilities agree to ~1e-6, so at most a pixel sitting on the threshold may flip
            assert abs(r["pred_pixels"] - c["pred_pixels"]) <= 2, name
            assert abs(r["intersection"] - c["intersection"]) <= 2, name


def test_eval_cli_runtime_path_writes_json(scene, tmp_path, exported):
    ex = exported
    out = tmp_path / "res.json"
    res = runner.invoke(app, ["eval", "--model", str(ex.model_dir), "--data", str(scene), "--json", str(out),
                              "--min-visibility", "2", "--splat", "numpy"])
    assert res.exit_code == 0, res.output
    d = json.loads(out.read_text())
    assert d["frames"] == 3 and d["min_visibility"] == 2 and d["model"] == str(ex.model_dir)
    assert set(d["iou"]) == {"vehicle", "pedestrian", "drivable_area", "lane_boundary"}
    assert "vehicle" in res.output and "runtime" in res.output


def test_eval_cli_refuses_both_paths(scene, exported):
    ex = exported
    res = runner.invoke(app, ["eval", "--model", str(ex.model_dir), "--ckpt", str(ex.ckpt), "--data", str(scene)])
    assert res.exit_code != 0
    assert isinstance(res.exception, UserError) and "either --ckpt" in str(res.exception)


def test_demo_end_to_end_with_given_model(tmp_path, exported):
    ex = exported
    out = tmp_path / "demo"
    res = runner.invoke(app, ["demo", "--model", str(ex.model_dir), "--out", str(out), "--frames", "2"])
    assert res.exit_code == 0, res.output
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["000000.png", "000001.png"]
    import cv2

    img = cv2.imread(str(out / "000000.png"))
    assert img is not None and img.shape[1] > img.shape[0]  # cameras | prediction | truth side by side
    fps = re.search(r"([0-9.]+) frames/s", res.output)
    assert fps and float(fps.group(1)) > 0
    # a second run refuses to overwrite the demo unless asked
    again = runner.invoke(app, ["demo", "--model", str(ex.model_dir), "--out", str(out), "--frames", "1"])
    assert again.exit_code != 0 and "--overwrite" in str(again.exception)


def test_valid_mask_ignores_only_low_visibility_objects():
    from gaussianbev.runtime.evaluation.evaluator import valid_mask

    vis = np.array([[0, 1, 2], [3, 4, 1]], np.uint8)
    gt = {"inside": np.ones((2, 3), bool), "visibility": vis}
    v = valid_mask(gt, 2, "x")
    assert v.shape == (4, 2, 3)
    np.testing.assert_array_equal(v[0], vis != 1)  # vehicle
    np.testing.assert_array_equal(v[1], vis != 1)  # pedestrian
    assert v[2].all() and v[3].all()  # map classes untouched
    with pytest.raises(UserError, match="no 'visibility' map"):
        valid_mask({"inside": np.ones((2, 3), bool)}, 2, "f.npz")


def test_a_model_with_the_lift_levers_runs_in_the_runtime_as_in_torch(scene, tmp_path, tiny_config, random_model):
    """depth_init=ground, scale_mode=pixel and K gaussians per pixel live in the exported generator (calibration
    is an input): the torch-free runtime gives torch's IoU counts and the manifest records the lift's settings."""
    pytest.importorskip("onnx", reason="exporting needs the train extra")
    from gaussianbev.export.onnx_export import export_checkpoint
    from gaussianbev.runtime.engine.manifest import read_manifest
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.evaluation.evaluator import evaluate_pipeline
    from gaussianbev.training.checkpoint import save_checkpoint
    from gaussianbev.training.evaluate import evaluate_checkpoint

    cfg = tiny_config().with_(depth_init="ground", scale_mode="pixel", gaussians_per_pixel=2)
    ckpt = tmp_path / "levers.pt"
    save_checkpoint(ckpt, random_model(cfg).state_dict(), cfg, step=3)
    model_dir = export_checkpoint(ckpt).out_dir
    manifest = read_manifest(model_dir)
    assert (manifest.config["depth_init"], manifest.config["scale_mode"]) == ("ground", "pixel")
    h, w = cfg.feature_hw
    assert (manifest.gaussians_per_pixel, manifest.num_gaussians_per_camera) == (2, 2 * h * w)
    torch_res = evaluate_checkpoint(ckpt, scene, device="cpu")
    rt_res = evaluate_pipeline(Pipeline(model_dir, splat="numpy"), scene)
    for name, c in torch_res["counts"].items():
        r = rt_res["counts"][name]
        assert r["gt_pixels"] == c["gt_pixels"], name
        assert abs(r["pred_pixels"] - c["pred_pixels"]) <= 2 and abs(r["intersection"] - c["intersection"]) <= 2, name
