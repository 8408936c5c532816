"""scripts/ship_default_model.py's card: the lift it names, adopted stages, the targets it measures against."""

from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _ship():
    spec = importlib.util.spec_from_file_location("ship_default_model", REPO / "scripts" / "ship_default_model.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _card(mod, lift):
    iou = {"vehicle": 51.0, "pedestrian": 7.5, "drivable_area": 90.2, "lane_boundary": 44.0}
    res = {"iou": iou, "frames": 60, "via": "gbev eval --ckpt"}
    stage = {"steps": 4000, "lr": 0.001, "pos_weight": [2.13, 10, 2.13, 2.13], "precision": "fp32",
             "wall_seconds": 9000.0, "segments": [], "init": None,
             "adopted_from": "build/ablation/runs/ground_pixel-seed0"}
    stage2 = {**stage, "steps": 6000, "lr": 0.0005, "init": "stage1/last.pt", "adopted_from": None}
    return {"preset": "tiny", "lift": lift,
            "data": {"generator": "gaussianbev.synth", "generator_version": 3, "train": {"seed": 1, "frames": 800},
                     "val": {"seed": 1000, "frames": 60}},
            "training": {"steps": 10000, "batch_size": 2, "lr": 0.0005, "threads": 2, "seed": 0, "precision": "fp32",
                         "pos_weight": [2.13, 30, 2.13, 2.13], "wall_seconds": 20000.0, "machine": "AMD EPYC",
                         "stages": [stage, stage2], "val_history": [{"stage": 1, "step": 500, "val": iou}]},
            "targets": mod.TARGETS, "targets_from": mod.TARGETS_FROM,
            "iou": {k: res for k in ("torch_vis0", "runtime_vis0", "torch_vis2", "runtime_vis2")},
            "torch_runtime_max_abs_iou_diff": 0.0, "reproduce": "bash scripts/build_default_model.sh"}


def test_the_card_names_the_lift_the_adopted_stage_and_issue_31s_targets():
    mod = _ship()
    text = mod.render_card(_card(mod, {"lift": "gaussian", "depth_init": "ground", "scale_mode": "pixel",
                                       "gaussians_per_pixel": 1}))
    assert "- Lift: gaussian with issue 26's levers: depth_init ground, scale_mode pixel" in text
    assert "stage 1: 4000 steps from scratch (adopted, not retrained: the finished run " \
           "`build/ablation/runs/ground_pixel-seed0`, same recipe)" in text
    assert "stage 2: 6000 steps `--init` from stage 1's last.pt, AdamW" in text
    assert "## Against the targets (issue 31: all objects, threshold 0.5)" in text
    assert "| target | 50.0 | 12.0 | 90.0 | 45.0 |" in text
    assert "| met | yes | no | yes | no |" in text
    paper = mod.render_card(_card(mod, {"lift": "gaussian", "depth_init": "constant", "scale_mode": "free",
                                        "gaussians_per_pixel": 1}))
    assert "- Lift: gaussian, the paper's" in paper


def test_an_adopted_stage_takes_its_machine_from_the_ablation_record(tmp_path):
    mod = _ship()
    records = tmp_path / "ablation.json"
    records.write_text('[{"run": "ground_pixel-seed0", "steps": 2000, "machine": "a Xeon"}, '
                       '{"run": "ground_pixel-seed0", "steps": 4000, "machine": "AMD EPYC, float32"}]')
    assert mod.recorded_machine(records, "ground_pixel-seed0", 4000) == "AMD EPYC, float32"
    assert mod.recorded_machine(records, "ground_pixel-seed1", 4000) is None
    assert mod.recorded_machine(tmp_path / "missing.json", "ground_pixel-seed0", 4000) is None


def test_segment_lines_say_when_steps_were_rerun_and_threads_changed():
    mod = _ship()
    segs = [{"steps": [0, 3580], "threads": 1, "summary": "steps 0-3580 on X"},
            {"steps": [3500, 6000], "threads": 2, "summary": "steps 3500-6000 on X"}]
    note = mod._segments_note(segs)
    assert "run twice" in note and "reduction order" in note
    assert mod._segments_note([{**segs[0], "steps": [0, 3500]}, segs[1]]).count("\n") == 1
    assert mod._segments_note(segs[:1]) == ""
