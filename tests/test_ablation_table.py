"""docs/ablation.md's tables: curves come from the training logs, and a run's evaluation is reused only
while its last.pt and validation split are the ones it was made from."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "ablation_table.py"


def _script():
    spec = importlib.util.spec_from_file_location("ablation_table", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(root: Path, name: str, vehicle: list[float], final: bool = True) -> Path:
    run = root / name
    run.mkdir(parents=True)
    lines = [{"step": 20, "sec_per_step": 1.0, "total": 3.0}]
    lines += [{"step": 500 * (i + 1), "val": {"vehicle": v, "drivable_area": 80.0 + i}} for i, v in enumerate(vehicle)]
    if final:
        lines.append({"final": {"step": 500 * len(vehicle), "val": {"vehicle": vehicle[-1]}}})
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    (run / "last.pt").write_bytes(name.encode())
    return run


def test_curves_table_has_every_finished_run_at_every_validation_step(tmp_path):
    _run(tmp_path, "gaussian-seed0", [0.0, 12.5])
    _run(tmp_path, "no_depth-seed0", [1.25])
    _run(tmp_path, "no_offset-seed0", [3.0, 4.0], final=False)  # still training: left out
    out = _script().curves({r.name: r for r in sorted(tmp_path.iterdir()) if r.name != "no_offset-seed0"},
                           ["vehicle"])
    assert "| step | gaussian-seed0 | no_depth-seed0 |" in out
    assert "| 500 | 0.0 | 1.2 |" in out and "| 1000 | 12.5 | - |" in out


def test_cli_curves_select_rows_and_refuse_a_selection_with_no_finished_run(tmp_path):
    _run(tmp_path, "gaussian-seed0", [10.0])
    _run(tmp_path, "gaussian-seed1", [20.0])
    _run(tmp_path, "no_early-seed0", [30.0])
    cmd = [sys.executable, str(SCRIPT), "--runs", str(tmp_path), "--curves", "vehicle"]
    out = subprocess.run(cmd + ["--seed", "0"], capture_output=True, text=True, check=True).stdout
    assert "| 500 | 10.0 | 30.0 |" in out and "seed1" not in out
    bad = subprocess.run(cmd + ["--rows", "projection"], capture_output=True, text=True)
    assert bad.returncode != 0 and "no finished runs" in bad.stderr and "projection" in bad.stderr
    no_val = subprocess.run(cmd[:-2], capture_output=True, text=True)
    assert no_val.returncode != 0 and "--val-data" in no_val.stderr


def test_cached_evaluation_is_used_only_for_the_same_weights_and_split(tmp_path):
    mod = _script()
    run = _run(tmp_path / "runs", "gaussian-seed0", [10.0])
    val = tmp_path / "val"
    val.mkdir()
    summary = {"run": run.name, "step": 500, "lift": "gaussian", "sec_per_step": 1.0, "params": 7,
               "iou": {"0": {"vehicle": 10.0}, "2": {"vehicle": 11.0}}}
    key = {"last_pt_sha256": hashlib.sha256(b"gaussian-seed0").hexdigest(), "val_data": str(val.resolve()),
           "threshold": 0.5}
    (run / mod.CACHE).write_text(json.dumps({"key": key, "summary": summary}))
    got = mod.run_summary(run, val)  # no evaluation (and no torch) needed: the cache matches
    assert got["iou"] == {0: {"vehicle": 10.0}, 2: {"vehicle": 11.0}}
    other_val = tmp_path / "val2"
    other_val.mkdir()
    assert mod.cached_summary(run, other_val) is None  # another validation split
    (run / "last.pt").write_bytes(b"other weights")  # a resumed run: the weights changed
    assert mod.cached_summary(run, val) is None


def test_records_name_the_variant_and_merge_by_run_step_and_machine(tmp_path):
    import pytest

    pytest.importorskip("torch", reason="the variant is read through ModelConfig (the train extra)")
    from gaussianbev.config import get_preset

    mod = _script()
    run = _run(tmp_path / "runs", "ground-seed1", [10.0])
    cfg = get_preset("tiny").with_(depth_init="ground", head_hidden=64)
    (run / "config.json").write_text(json.dumps({"model": cfg.to_dict()}))
    summary = {"step": 500, "lift": "gaussian", "sec_per_step": 1.23456, "iou": {0: {"vehicle": 10.0},
                                                                                2: {"vehicle": 11.0}}}
    rec = mod.run_record(run, summary, "cpu A")
    assert rec["variant"] == {"depth_init": "ground", "head_hidden": 64}  # only what differs from the preset
    assert (rec["row"], rec["seed"], rec["steps"], rec["sec_per_step"]) == ("ground", 1, 500, 1.235)
    out = tmp_path / "ablation.json"
    out.write_text(json.dumps([{"run": "projection-seed0", "steps": 4000, "machine": "cpu B"}]))
    mod.merge_records(out, [rec])
    mod.merge_records(out, [{**rec, "iou_all": {"vehicle": 12.0}}])  # the same run, step and machine: replaced
    mod.merge_records(out, [{**rec, "steps": 1000}])  # a later step: a record of its own
    got = json.loads(out.read_text())
    assert [(r["run"], r["steps"]) for r in got] == [("projection-seed0", 4000), ("ground-seed1", 500),
                                                    ("ground-seed1", 1000)]
    assert got[1]["iou_all"] == {"vehicle": 12.0}


def test_a_run_is_finished_only_at_its_schedules_last_step(tmp_path):
    """The build scripts skip finished runs: a --stop-after stop writes a "final" line too, at an earlier step."""
    script = REPO / "scripts" / "run_finished.py"

    def code(lines):
        run = tmp_path / f"run{len(list(tmp_path.iterdir()))}"
        run.mkdir()
        if lines is not None:
            (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
        return subprocess.run([sys.executable, str(script), str(run)]).returncode

    assert code(None) == 1  # no log yet
    assert code([{"step": 20}, {"final": {"step": 1500, "total_steps": 4000}}]) == 1  # stopped: resume it
    assert code([{"final": {"step": 1500, "total_steps": 4000}}, {"final": {"step": 4000, "total_steps": 4000}}]) == 0


def test_a_build_adopts_a_finished_run_only_with_the_stages_recipe(tmp_path):
    """scripts/adopt_run.py: a finished run with the stage's recipe is copied; otherwise one line, nothing copied."""
    script = REPO / "scripts" / "adopt_run.py"
    data = tmp_path / "train"
    data.mkdir()
    src = tmp_path / "ablation-run"
    src.mkdir()
    (src / "config.json").write_text(json.dumps({"train": {
        "steps": 4000, "lr": 0.001, "threads": 1, "data": str(data),
        "config_overrides": {"depth_init": "ground", "scale_mode": "pixel"}}}))
    (src / "last.pt").write_bytes(b"weights")
    final = json.dumps({"final": {"step": 4000, "total_steps": 4000}}) + "\n"
    expect = {"steps": 4000, "lr": 0.001, "data": str(tmp_path / "." / "train"),
              "config_overrides": {"depth_init": "ground", "scale_mode": "pixel"}}

    def adopt(dest, want):
        return subprocess.run([sys.executable, str(script), str(src), str(dest), "--expect", json.dumps(want)],
                              capture_output=True, text=True)

    (src / "metrics.jsonl").write_text(json.dumps({"final": {"step": 1500, "total_steps": 4000}}) + "\n")
    res = adopt(tmp_path / "stage1", expect)
    assert res.returncode == 1 and "not a finished run" in res.stderr and not (tmp_path / "stage1").exists()
    (src / "metrics.jsonl").write_text(final)
    res = adopt(tmp_path / "stage1", {**expect, "config_overrides": {"depth_init": "ground"}})
    assert res.returncode == 1 and not (tmp_path / "stage1").exists()
    assert ("trained with config_overrides = {'depth_init': 'ground', 'scale_mode': 'pixel'}, "
            "the stage needs") in res.stderr
    res = adopt(tmp_path / "stage1", expect)  # threads differ: they do not change the model
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "stage1" / "last.pt").read_bytes() == b"weights"
    assert (tmp_path / "stage1" / "adopted_from.txt").read_text().strip() == str(src.resolve())
    res = adopt(tmp_path / "stage1", expect)
    assert res.returncode == 1 and "already exists" in res.stderr
