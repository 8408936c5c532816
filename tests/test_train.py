"""Training: the loss falls, checkpoints are weights-only and resume exactly, DDP keeps replicas
identical, `gbev eval` reports the split's IoU; one slow run reaches a real vehicle IoU."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the train extra)")
from typer.testing import CliRunner

from gaussianbev.cli.main import app
from gaussianbev.runtime.cpu_features import cpu_model
from gaussianbev.runtime.errors import UserError
from gaussianbev.training.checkpoint import CheckpointError
from gaussianbev.training.recipe import TrainOptions
from gaussianbev.training.run import train
from gaussianbev.training.run_log import UNRECORDED, read_run_log

sys.path.insert(0, str(Path(__file__).parent))
from test_data import MODEL_GRID, write_toy_scene

# A small but real GaussianBeV: 48x96 input (6x12 features per camera), 24x24 BeV, narrow widths.
SMALL = dict(input_h=48, input_w=96, bev=MODEL_GRID.to_dict(), embed_dim=16, bev_width=16, neck_channels=32,
             head_hidden=16)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("trainsets")
    return write_toy_scene(root / "train", frames=8, seed=0), write_toy_scene(root / "val", frames=4, seed=99)


def _opts(toy, out, **kw) -> TrainOptions:
    base = dict(data=str(toy[0]), val_data=str(toy[1]), out=str(out), batch_size=2, val_every=10, log_every=1,
                config_overrides=SMALL, threads=1, progress=False, seed=7)
    base.update(kw)
    return TrainOptions(**base)


def _log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_short_run_lowers_loss_and_writes_weights_only_checkpoints(toy, tmp_path):
    run = tmp_path / "run"
    summary = train(_opts(toy, run, steps=20))
    assert summary["step"] == 20
    steps = [r for r in _log(run) if "total" in r]
    assert [r["step"] for r in steps] == list(range(1, 21))
    first = np.mean([r["sem_bce"] for r in steps[:4]])
    last = np.mean([r["sem_bce"] for r in steps[-4:]])
    assert last < 0.9 * first, (first, last)
    assert np.mean([r["total"] for r in steps[-4:]]) < np.mean([r["total"] for r in steps[:4]])
    assert steps[-1]["lr"] < steps[1]["lr"]  # the one-cycle schedule anneals
    assert any("val" in r for r in _log(run))
    for name in ("last.pt", "best.pt", "config.json"):
        assert (run / name).is_file()
    payload = torch.load(run / "last.pt", weights_only=True)  # nothing but tensors and containers
    assert payload["step"] == 20 and payload["config"]["input_h"] == 48
    assert set(payload) >= {"model", "optimizer", "scheduler", "loss", "rng", "train_options"}
    with pytest.raises(UserError, match="already holds a checkpoint"):
        train(_opts(toy, run, steps=20))


def test_fine_tune_adds_the_bev_fine_skip_to_a_checkpoint_without_it(toy, tmp_path):
    train(_opts(toy, tmp_path / "plain", steps=2, val_data=None))
    init = tmp_path / "plain" / "last.pt"
    run = tmp_path / "fine"
    train(_opts(toy, run, steps=3, val_data=None, init=str(init), config_overrides={**SMALL, "bev_fine_skip": True}))
    payload = torch.load(run / "last.pt", weights_only=True)
    assert payload["config"]["bev_fine_skip"] is True
    assert payload["model"]["bev_head.encoder.fine.3.weight"].abs().sum() > 0  # left zero, it learned
    plain = torch.load(init, weights_only=True)["model"]
    assert not torch.equal(plain["bev_head.encoder.layer1.0.conv1.weight"],
                           payload["model"]["bev_head.encoder.layer1.0.conv1.weight"])
    with pytest.raises(CheckpointError, match="weights do not fit"):  # the other way round is not a fine-tune
        train(_opts(toy, tmp_path / "back", steps=1, val_data=None, init=str(run / "last.pt")))
    # same weights, another decoding of them (a lift flag forgotten in a fine-tune): refused, naming the flag
    with pytest.raises(UserError, match=r"decodes its gaussians with depth_init = 'constant', this run with "
                                        r"'ground'; pass --depth-init constant"):
        train(_opts(toy, tmp_path / "lift", steps=1, val_data=None, init=str(init),
                    config_overrides={**SMALL, "depth_init": "ground"}))
    assert not (tmp_path / "lift" / "last.pt").exists()


def test_resume_continues_exactly_like_an_uninterrupted_run(toy, tmp_path):
    # 8 frames, batch 2: 4 steps per epoch, so the interruption at step 3 and the run cross an epoch
    straight = tmp_path / "straight"
    train(_opts(toy, straight, steps=6, val_data=None))
    split = tmp_path / "split"
    assert train(_opts(toy, split, steps=6, val_data=None, stop_after=3))["step"] == 3
    assert torch.load(split / "last.pt", weights_only=True)["step"] == 3
    train(_opts(toy, split, steps=999, lr=1.0, val_data=None, resume=True))  # schedule comes from the checkpoint
    a = torch.load(straight / "last.pt", weights_only=True)
    b = torch.load(split / "last.pt", weights_only=True)
    assert b["step"] == 6
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    for k, v in a["loss"].items():
        assert torch.equal(v, b["loss"][k]), k
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"]
    # each start writes where that stretch ran; the wall time is the logged windows', per stretch
    log = read_run_log(split)
    assert [(g.first_step, g.last_step) for g in log.segments] == [(0, 3), (3, 6)]
    assert all(g.info["autocast"] == "fp32" and g.info["threads"] == 1 and g.info["device"] == "cpu"
               and g.machine == cpu_model() for g in log.segments)
    assert all(g.wall_seconds > 0 for g in log.segments)
    windows = [r for r in _log(split) if "sec_per_step" in r]  # log_every=1: one step per window
    assert log.wall_seconds == pytest.approx(sum(r["sec_per_step"] for r in windows))
    assert "steps 3-6 on" in log.segments[1].describe()
    legacy = tmp_path / "legacy"  # a log from before segment lines: one stretch, machine unknown
    legacy.mkdir()
    (legacy / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in (
        {"step": 20, "sec_per_step": 1.5}, {"step": 20, "val": {}}, {"step": 40, "sec_per_step": 0.5})))
    old = read_run_log(legacy)
    assert [(g.first_step, g.last_step, g.wall_seconds, g.machine) for g in old.segments] == [(0, 40, 40.0, UNRECORDED)]
    killed = tmp_path / "killed"  # killed after a validation its checkpoint did not follow, then resumed
    killed.mkdir()
    (killed / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in (
        {"step": 500, "val": {"vehicle": 1.0}}, {"step": 1000, "val": {"vehicle": 2.0}},
        {"segment": {"step": 500}}, {"step": 1000, "val": {"vehicle": 3.0}})))
    assert [(h["step"], h["val"]["vehicle"]) for h in read_run_log(killed).val_history] == [(500, 1.0), (1000, 3.0)]
    with pytest.raises(UserError, match="no checkpoint to resume from"):
        train(_opts(toy, tmp_path / "fresh", steps=2, resume=True))


def test_torchrun_restart_resumes_instead_of_refusing_or_starting_over(toy, tmp_path, monkeypatch, capsys):
    """`torchrun --max-restarts` reruns the same command line: the restart continues from last.pt."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "best.pt").write_bytes(b"an earlier run's")  # --overwrite clears it, so a restart cannot resume it
    assert train(_opts(toy, run, steps=6, val_data=None, overwrite=True, stop_after=3))["step"] == 3  # then "dies"
    assert not (run / "best.pt").exists() or (run / "best.pt").read_bytes() != b"an earlier run's"
    monkeypatch.setenv("TORCHELASTIC_RESTART_COUNT", "1")
    summary = train(_opts(toy, run, steps=6, val_data=None, overwrite=True))  # the same command, restarted
    assert summary["step"] == 6
    assert f"torchrun restart 1: resuming from {run / 'last.pt'}" in capsys.readouterr().err
    assert json.loads((run / "config.json").read_text())["train"]["resume"] is True  # resumed, not started over
    assert [r["step"] for r in _log(run) if "total" in r] == [1, 2, 3, 4, 5, 6]  # one log, continued
    monkeypatch.setenv("TORCHELASTIC_RESTART_COUNT", "0")
    with pytest.raises(UserError, match="already holds a checkpoint"):  # a first attempt still refuses
        train(_opts(toy, run, steps=6, val_data=None))


DDP_SCRIPT = textwrap.dedent("""
    import json, os, sys
    from gaussianbev.training.recipe import TrainOptions
    from gaussianbev.training.run import train
    summary = train(TrainOptions(**json.loads(sys.argv[1])))
    # one file per rank: the two processes' stdout lines can interleave in torchrun's pipe
    with open(os.path.join(sys.argv[2], "summary%s.json" % os.environ["RANK"]), "w") as f:
        json.dump(summary, f)
""")


def test_ddp_two_processes_keep_replicas_identical(toy, tmp_path):
    script = tmp_path / "ddp_run.py"
    script.write_text(DDP_SCRIPT)
    opts = _opts(toy, tmp_path / "ddp", steps=3, val_every=3, batch_size=1).to_dict()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script),
         json.dumps(opts), str(tmp_path)], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summaries = {int(p.stem.removeprefix("summary")): json.loads(p.read_text()) for p in tmp_path.glob("summary*.json")}
    assert set(summaries) == {0, 1}
    for s in summaries.values():
        assert s["world_size"] == 2 and s["step"] == 3
        assert s["replica_max_abs_diff"] == 0.0
    assert summaries[0]["val"] == summaries[1]["val"]  # validation counts are summed over both shards
    final = _log(tmp_path / "ddp")[-1]["final"]
    assert final["replica_max_abs_diff"] == 0.0
    # each process hashed its own weights: identical replicas, and they moved away from the initialisation
    assert summaries[0]["params_sha256"] == summaries[1]["params_sha256"]
    from gaussianbev.nn.model import build_model
    from gaussianbev.training.recipe import model_config

    torch.manual_seed(7)
    init = build_model(model_config(TrainOptions(**opts))).state_dict()
    trained = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)["model"]
    assert any(not torch.equal(init[k], trained[k]) for k in init if init[k].is_floating_point())
    assert json.loads((tmp_path / "ddp" / "config.json").read_text())["world_size"] == 2


def test_gbev_eval_cli_reports_split_iou_and_visibility_filter(toy, tmp_path):
    run = tmp_path / "run"
    train(_opts(toy, run, steps=2, val_data=None))
    runner = CliRunner()
    res = runner.invoke(app, ["eval", "--ckpt", str(run / "last.pt"), "--data", str(toy[1]), "--json",
                              str(tmp_path / "all.json")])
    assert res.exit_code == 0, res.output
    assert "vehicle" in res.output and "IoU" in res.output
    res2 = runner.invoke(app, ["eval", "--ckpt", str(run / "last.pt"), "--data", str(toy[1]), "--min-visibility",
                               "2", "--json", str(tmp_path / "vis.json")])
    assert res2.exit_code == 0, res2.output
    full, vis = (json.loads((tmp_path / f).read_text()) for f in ("all.json", "vis.json"))
    assert full["frames"] == vis["frames"] == 4
    # filtered: fewer vehicle GT pixels (token-1 objects ignored), identical map classes
    assert vis["counts"]["vehicle"]["gt_pixels"] < full["counts"]["vehicle"]["gt_pixels"]
    assert vis["counts"]["drivable_area"] == full["counts"]["drivable_area"]
    c = full["counts"]["drivable_area"]
    assert full["iou"]["drivable_area"] == pytest.approx(100 * c["intersection"] / c["union"])
    bad = runner.invoke(app, ["eval", "--ckpt", str(tmp_path / "missing.pt"), "--data", str(toy[1])])
    assert isinstance(bad.exception, UserError) and "checkpoint not found" in str(bad.exception)


@pytest.mark.slow
def test_tiny_preset_learns_vehicles_on_synthetic_world(tmp_path):
    """The real tiny preset, end to end on the synthetic world: the loss falls and vehicle IoU rises
    clearly above 0 (the IoU of an all-negative prediction).

    A fit test on 4 frames (no augmentation): on this CPU the held-out vehicle IoU of the tiny
    preset is still 0 after 700 steps (see docs/training.md), so generalisation is measured, not tested.
    """
    synth = pytest.importorskip("gaussianbev.data.synth")
    from gaussianbev.training.evaluate import evaluate_checkpoint

    synth.generate_scene_dir(tmp_path / "data", frames=4, seed=5)
    run = tmp_path / "run"
    train(TrainOptions(data=str(tmp_path / "data"), out=str(run), preset="tiny", steps=120, batch_size=2, lr=1e-3,
                       augment=False, log_every=10, val_every=1000, threads=1, progress=False))
    steps = [r for r in _log(run) if "total" in r]
    assert steps[-1]["sem_bce"] < 0.7 * steps[0]["sem_bce"]
    res = evaluate_checkpoint(run / "last.pt", tmp_path / "data")
    assert res["iou"]["vehicle"] > 20.0, res["iou"]


def test_run_steps_yield_one_record_per_step_and_resume_keeps_the_how(toy, tmp_path):
    """The engine's face: `open_run` + `Run.steps()` yields a StepRecord per step (losses, lr, timings,
    validation and checkpoint when due) that a caller may stop draining; the layout and AdamW the run
    resolved are recorded and a resume keeps them, whatever its command line says."""
    from gaussianbev.training.run import open_run

    run_dir = tmp_path / "run"
    with open_run(_opts(toy, run_dir, steps=4, val_every=2, log_every=2, adamw="foreach", layout="auto",
                        stop_after=3)) as run:
        records = list(run.steps())
        summary = run.finish()
    assert [r.step for r in records] == [1, 2, 3]
    assert [r.logged for r in records] == [False, True, True]  # every 2 steps, and where the session stops
    assert records[1].val is not None and records[0].val is None and records[2].val is None
    assert [r.checkpointed for r in records] == [False, True, True]
    assert set(records[0].timings) == {"data", "forward", "backward", "optimizer", "step"}
    assert records[0].timings["step"] == pytest.approx(sum(v for k, v in records[0].timings.items() if k != "step"))
    assert records[0].lr < records[1].lr  # warm-up
    assert records[0].losses["total"] > 0 and summary["step"] == 3
    saved = torch.load(run_dir / "last.pt", weights_only=True)["train_options"]
    assert saved["layout"] in ("nhwc", "mixed") and saved["adamw"] == "foreach"
    with open_run(_opts(toy, run_dir, steps=4, resume=True, adamw="fused", layout="nchw")) as run:
        assert run.opts.adamw == "foreach" and run.opts.layout == saved["layout"]
        first = next(run.steps())  # a drain may stop early: nothing is written for the steps not taken
        assert first.step == 4


@pytest.mark.parametrize("args, match", [
    (["--depth-init", "lidar"], "--depth-init must be one of constant, ground"),
    (["--scale-mode", "huge"], "--scale-mode must be one of free, pixel"),
])
def test_lift_lever_flags_refuse_unknown_values_in_one_line(tmp_path, args, match):
    res = CliRunner().invoke(app, ["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), *args])
    assert isinstance(res.exception, UserError) and match in str(res.exception)
    assert not (tmp_path / "run").exists()


def test_lift_lever_flags_reach_the_run_config(toy, tmp_path):
    run = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "--data", str(toy[0]), "--out", str(run), "--steps", "1",
                                   "--batch-size", "1", "--input-size", "32x64", "--bev-range", "6",
                                   "--depth-init", "ground", "--scale-mode", "pixel", "--gaussians-per-pixel", "2",
                                   "--head-hidden", "8", "--no-progress", "--threads", "1"])
    assert res.exit_code == 0, res.output
    model = json.loads((run / "config.json").read_text())["model"]
    assert (model["depth_init"], model["scale_mode"], model["gaussians_per_pixel"], model["head_hidden"]) == (
        "ground", "pixel", 2, 8)


def test_true_depth_probe_trains_on_the_known_depth_and_refuses_other_lifts(toy, tmp_path):
    run = tmp_path / "probe"
    train(_opts(toy, run, steps=2, true_depth=True, val_every=2))
    steps = [r for r in _log(run) if "total" in r]
    free = tmp_path / "free"
    train(_opts(toy, free, steps=2, val_every=2))
    # the toy scenes' depth is known on most feature pixels: with it in place of the decoded depth the
    # depth loss (eq. 8) starts far lower than the head's constant ~10 m guess
    assert steps[0]["depth"] < 0.5 * [r for r in _log(free) if "total" in r][0]["depth"]
    assert json.loads((run / "config.json").read_text())["train"]["true_depth"] is True
    with pytest.raises(UserError, match="needs the gaussian lift with one gaussian per pixel"):
        train(_opts(toy, tmp_path / "proj", steps=1, true_depth=True,
                    config_overrides={**SMALL, "lift": "projection"}))


def test_depth_teacher_places_gaussians_at_the_true_depth_but_keeps_teaching_the_head(toy, tmp_path):
    from gaussianbev.config import get_preset
    from gaussianbev.data.dataset import SceneDataset, collate
    from gaussianbev.nn.model import build_model
    from gaussianbev.training.distributed import DistInfo
    from gaussianbev.training.run import Run

    cfg = get_preset("tiny").with_(**{**SMALL, "bev": MODEL_GRID})
    batch = collate([SceneDataset(toy[0], (48, 96), MODEL_GRID)[i] for i in range(2)])
    model = build_model(cfg).eval()
    args = batch["images"], batch["intrinsics"], batch["cam2ego"]
    with torch.no_grad():
        plain, probe = model(*args), model(*args, true_depth=batch["depth"])
        teacher = model(*args, true_depth=batch["depth"], keep_decoded_depth=True)
    assert (batch["depth"] > 0).float().mean() > 0.3  # the toy scenes' depth is known on many feature pixels
    assert torch.equal(teacher["bev"], probe["bev"]) and not torch.equal(teacher["bev"], plain["bev"])
    assert torch.equal(teacher["depth"], plain["depth"])  # eq. 8 sees the head's depth, not the truth
    assert not torch.equal(probe["depth"], plain["depth"])

    # the share of pixels given the true depth falls linearly to 0 at --depth-teacher; validation never has it
    run = Run.fresh(_opts(toy, tmp_path / "run", steps=4, depth_teacher=2, val_data=None), DistInfo(device="cpu"))
    seen = [run.module.teacher_share for _ in run.steps()]
    assert seen == [1.0, 0.5, 0.0, 0.0]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["depth_teacher"] == 2
    for bad, match in (({"depth_teacher": 2, "true_depth": True}, "exclude each other"),
                       ({"depth_teacher": -1}, "number of steps"),
                       ({"depth_teacher": 2, "config_overrides": {**SMALL, "gaussians_per_pixel": 2}},
                        "one gaussian per pixel")):
        with pytest.raises(UserError, match=match):
            Run.fresh(_opts(toy, tmp_path / "bad", steps=2, val_data=None, **bad), DistInfo(device="cpu"))
    res = CliRunner().invoke(app, ["train", "--data", str(toy[0]), "--out", str(tmp_path / "cli"), "--steps", "1",
                                   "--batch-size", "1", "--input-size", "32x64", "--bev-range", "6",
                                   "--depth-teacher", "5", "--no-progress", "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["train"]["depth_teacher"] == 5
