"""Turn a finished `gbev train` run into the shipped default model and its model card.

Writes `runtime/default_model/` (generator.onnx, head.onnx, manifest.json with the model card, and
model.pt: the run's last weights in float16, so the checkpoint stays small and `gbev export --ckpt`
reproduces the shipped ONNX files), and `docs/model-card.md`. The IoU figures are measured here,
with the torch model (the `gbev eval --ckpt` path) and the runtime (the `gbev eval --model` path),
with and without the visibility filter, on a validation split whose seed training never used.

A model trained in stages (a run, then fine-tuning runs started with `--init` from the one before)
gives one `--run` per stage, in order: the card lists every stage and joins their validation curves;
the last stage's weights are shipped. `--prior-card MANIFEST` takes the first stages from a shipped
model's card instead (their run dirs gone, their record kept): the `--run`s are the stages after them.
The INT8 section is added by scripts/model_card_int8.py (run by scripts/build_default_model_int8.sh),
since the INT8 model is rebuilt after this one.

Usage: python scripts/ship_default_model.py [--prior-card MANIFEST] --run RUN_DIR [--run RUN_DIR ...]
           --train-data DIR --val-data DIR
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation_table import recorded_machine  # noqa: E402  (docs/ablation.json's reader lives with its writer)

REPO = Path(__file__).resolve().parent.parent
DEST = REPO / "runtime" / "default_model"
CARD = REPO / "docs" / "model-card.md"
ABLATION = REPO / "docs" / "ablation.json"
# The bar the default model v2 is measured against: validation split, all objects, threshold 0.5 (the card
# names where it was set, TARGETS_FROM)
TARGETS = {"vehicle": 50.0, "pedestrian": 12.0, "drivable_area": 90.0, "lane_boundary": 45.0}
TARGETS_FROM = "issue 31"
# The lift's settings the card names (ModelConfig fields; docs/ablation.md, "Levers on the gaussian lift")
LIFT_FIELDS = ("lift", "depth_init", "scale_mode", "gaussians_per_pixel")


def slim_checkpoint(run: Path, out: Path) -> dict:
    """The run's last.pt with weights only, floating tensors rounded to float16."""
    import torch

    from gaussianbev.training.checkpoint import load_checkpoint, save_checkpoint

    cfg, state, rest = load_checkpoint(run / "last.pt")
    half = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    save_checkpoint(out, half, cfg, step=int(rest["step"]), weights_dtype="float16")
    del torch
    return {"step": int(rest["step"]), "train_options": rest.get("train_options", {})}


def _meta(scene: Path) -> dict:
    return json.loads((scene / "calib.json").read_text()).get("meta", {})


def _stages(runs: list[Path], prior: dict | None = None) -> tuple[list[dict], list[dict], float]:
    """Each stage's options, steps and segments (machine, autocast mode, wall time of each start or resume),
    the validation history on one step axis, the summed wall time; after the stages of a `prior` card's
    training record, when given."""
    from gaussianbev.training.checkpoint import load_checkpoint
    from gaussianbev.training.run_log import UNRECORDED, autocast_of, read_run_log

    stages, history, offset, wall = [], [], 0, 0.0
    if prior:
        stages, history = list(prior["stages"]), list(prior["val_history"])
        offset, wall = sum(st["steps"] for st in stages), float(prior["wall_seconds"])
    first = len(stages)
    for i, run in enumerate(runs, start=first):
        _, _, rest = load_checkpoint(run / "last.pt")
        opts, steps = rest.get("train_options", {}), int(rest["step"])
        cfg = json.loads((run / "config.json").read_text())
        log = read_run_log(run)
        adopted = _adopted(run)
        unrecorded = [s for s in log.segments if s.machine == UNRECORDED]
        # an adopted ablation run trained before run logs recorded their machine still has it in docs/ablation.json
        machine = recorded_machine(ABLATION, Path(adopted).name, steps) if adopted and unrecorded else None
        if machine:
            n = opts.get("threads")
            threads = f", {n} torch thread{'s' * (n != 1)}" if n else ""
            for s in unrecorded:
                s.info = {**s.info, "machine": f"{machine}{threads} (docs/ablation.json and the run's "
                                               "options; its log predates segment records)"}
        segments = [{"steps": [s.first_step, s.last_step], "machine": s.machine,
                     "wall_seconds": round(s.wall_seconds, 1),
                     **{k: s.info[k] for k in ("device", "threads", "simd", "native_bf16", "started_utc")
                        if k in s.info}, "autocast": autocast_of(s.info), "summary": s.describe()}
                    for s in log.segments]
        stages.append({"run": str(run), "steps": steps, "lr": opts.get("lr"), "batch_size": opts.get("batch_size"),
                       "seed": opts.get("seed"), "threads": opts.get("threads"),
                       "autocast": _autocast(opts), "init": opts.get("init"),
                       "rig_augment": opts.get("rig_augment") or {},
                       "pos_weight": (cfg.get("model") or cfg).get("pos_weight"),
                       "wall_seconds": round(log.wall_seconds, 1), "segments": segments,
                       "adopted_from": adopted})
        history += [{"stage": i + 1, "step": offset + h["step"], "val": h["val"]} for h in log.val_history]
        offset += steps
        wall += log.wall_seconds
    return stages, history, wall


def _adopted(run: Path) -> str | None:
    """The run a stage was adopted from (scripts/adopt_run.py), as a path relative to the repository."""
    note = run / "adopted_from.txt"
    if not note.is_file():
        return None
    src = Path(note.read_text().strip())
    return str(src.relative_to(REPO)) if src.is_relative_to(REPO) else str(src)


def _autocast(options: dict) -> str:
    """A run's or card's autocast mode; those written before it had its own name call it `precision`."""
    return options.get("autocast", options.get("precision", "fp32"))


def _fmt(v: float) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, action="append", default=[],
                    help="a gbev train run dir; repeat for the stages of a staged run, in order")
    ap.add_argument("--train-data", type=Path)
    ap.add_argument("--val-data", type=Path)
    ap.add_argument("--command", default="bash scripts/build_default_model.sh")
    ap.add_argument("--slim", nargs=2, type=Path, metavar=("RUN", "OUT"), default=None,
                    help="only write RUN's last weights as they ship (float16, no loss weights) to OUT")
    ap.add_argument("--prior-card", type=Path, default=None,
                    help="a shipped manifest.json whose card's stages come before the --run stages")
    args = ap.parse_args()
    if args.slim:
        slim_checkpoint(*args.slim)
        return
    if not (args.run and args.train_data and args.val_data):
        ap.error("--run, --train-data and --val-data are needed to ship")
    prior = None
    if args.prior_card:  # read now: shipping replaces the dir it may live in
        prior = json.loads(args.prior_card.read_text())["model_card"]["training"]

    from gaussianbev.export.onnx_export import export_checkpoint
    from gaussianbev.export.training_rig import training_rig
    from gaussianbev.runtime.engine.manifest import read_manifest, write_manifest
    from gaussianbev.runtime.engine.pipeline import Pipeline
    from gaussianbev.runtime.evaluation.evaluator import evaluate_pipeline
    from gaussianbev.training.evaluate import evaluate_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="gbev-ship-"))
    ckpt = tmp / "model.pt"
    info = slim_checkpoint(args.run[-1], ckpt)
    # the shipped dirs carry no model.onnx: it is composed into the user cache on first use (docs/deployment.md)
    report = export_checkpoint(ckpt, out_dir=tmp / "export", single_graph=False)
    model_dir = report.out_dir

    results = {}
    for path, label in (("torch", "gbev eval --ckpt"), ("runtime", "gbev eval --model")):
        for vis in (0, 2):
            t0 = time.perf_counter()
            if path == "torch":
                res = evaluate_checkpoint(ckpt, args.val_data, min_visibility=vis, device="cpu")
            else:
                res = evaluate_pipeline(Pipeline(model_dir, splat="auto"), args.val_data, min_visibility=vis)
            results[f"{path}_vis{vis}"] = {"iou": res["iou"], "frames": res["frames"], "via": label,
                                           "seconds": time.perf_counter() - t0}
    agreement = max(abs(results[f"torch_vis{v}"]["iou"][c] - results[f"runtime_vis{v}"]["iou"][c])
                    for v in (0, 2) for c in results["torch_vis0"]["iou"]
                    if not math.isnan(results[f"torch_vis{v}"]["iou"][c]))

    stages, history, wall = _stages(args.run, prior)
    tm, vm = _meta(args.train_data), _meta(args.val_data)
    opts = info["train_options"]
    shipped_cfg = json.loads((model_dir / "manifest.json").read_text())["config"]
    card = {
        "preset": shipped_cfg["name"],
        "lift": {k: shipped_cfg.get(k) for k in LIFT_FIELDS},
        "data": {"generator": tm.get("generator"), "generator_version": tm.get("version"),
                 "train": {"seed": tm.get("seed"), "frames": tm.get("frames")},
                 "val": {"seed": vm.get("seed"), "frames": vm.get("frames")}},
        "training": {"steps": sum(st["steps"] for st in stages), "batch_size": opts.get("batch_size"),
                     "lr": opts.get("lr"), "threads": opts.get("threads"), "seed": opts.get("seed"),
                     "autocast": _autocast(opts),
                     "pos_weight": json.loads((model_dir / "manifest.json").read_text())["config"].get("pos_weight"),
                     "wall_seconds": round(wall, 1),
                     "machine": ", ".join(sorted({g["machine"].split(" (")[0] for st in stages
                                                  for g in st["segments"]})),
                     "stages": stages, "val_history": history},
        "targets": TARGETS,
        "targets_from": TARGETS_FROM,
        "iou": results,
        "torch_runtime_max_abs_iou_diff": agreement,
        "weights": "float16-rounded in model.pt; ONNX exported from those weights",
        "reproduce": args.command,
    }
    rig = training_rig({**opts, "data": str(args.train_data)}, (shipped_cfg["input_h"], shipped_cfg["input_w"]),
                       grid=read_manifest(model_dir).bev_grid)
    if rig:  # what `gbev infer` warns beyond (runtime/engine/rig_envelope.py)
        card["training_rig"] = rig

    DEST.mkdir(parents=True, exist_ok=True)
    for old in DEST.iterdir():
        old.unlink()
    for name in ("generator.onnx", "head.onnx", "manifest.json"):
        shutil.copy2(model_dir / name, DEST / name)
    shutil.copy2(ckpt, DEST / "model.pt")
    manifest = read_manifest(DEST)
    manifest.model_card = card
    write_manifest(DEST, manifest)
    read_manifest(DEST)  # verifies the hashes of what was copied
    CARD.write_text(render_card(card))
    shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(card, indent=2))


def _stage_line(i: int, st: dict) -> str:
    init = st.get("init")
    start = "from scratch" if not init else f"`--init` from stage {i - 1}'s last.pt"
    if init and not init.endswith("last.pt"):  # the shipped weights of the stages before: float16, no loss weights
        start = (f"`--init` from stage {i - 1}'s weights as they shipped (`{init}` when it ran: float16, its learned "
                 "loss weights not in it)")
    rig = st.get("rig_augment") or {}
    if rig:
        start += ", rig augmentation " + ", ".join(f"{k} {v}" for k, v in rig.items()) + " (docs/rigs.md)"
    if st.get("adopted_from"):
        start += f" (adopted, not retrained: the finished run `{st['adopted_from']}`, same recipe)"
    return (f"  - stage {i}: {st['steps']} steps {start}, AdamW one-cycle peak lr {st['lr']}, BCE positive "
            f"weights {st.get('pos_weight') or 2.13}, autocast {_autocast(st)}, {st['wall_seconds'] / 60:.0f} min"
            + "".join(f"\n    - {g['summary']}" for g in st.get("segments", []))
            + _segments_note(st.get("segments", [])))


def _segments_note(segments: list[dict]) -> str:
    """What a reader of the segment lines should know: a resume restarts at the last checkpoint (so the steps
    overlap), and a change of thread count changes the float reduction order, not the recipe."""
    notes = []
    if any(b["steps"][0] < a["steps"][1] for a, b in zip(segments, segments[1:])):
        notes.append("a resume restarts from the last checkpoint, so the steps after it were run twice "
                     "and the second run's are the ones kept")
    if len({g["threads"] for g in segments if "threads" in g}) > 1:
        notes.append("the thread count changed between segments: a change of float reduction order, "
                     "not of the recipe")
    return "".join(f"\n    - ({n})" for n in notes)


def _lift_line(lift: dict | None) -> str:
    if not lift:
        return "gaussian (the paper's)"
    if lift.get("lift", "gaussian") != "gaussian":
        return str(lift["lift"])
    levers = [f"depth_init {lift['depth_init']}" if lift.get("depth_init", "constant") != "constant" else "",
              f"scale_mode {lift['scale_mode']}" if lift.get("scale_mode", "free") != "free" else "",
              f"{lift['gaussians_per_pixel']} gaussians per pixel" if lift.get("gaussians_per_pixel", 1) != 1 else ""]
    levers = [v for v in levers if v]
    if not levers:
        return "gaussian, the paper's (one gaussian per feature pixel, depth from the disparity head alone)"
    return ("gaussian with issue 26's levers: " + ", ".join(levers) +
            " (docs/ablation.md, \"Levers on the gaussian lift\")")


def render_card(card: dict) -> str:
    classes = list(card["iou"]["torch_vis0"]["iou"])
    rows = []
    for key, title in (("torch_vis0", "torch, all objects"), ("runtime_vis0", "runtime, all objects"),
                       ("torch_vis2", "torch, visibility > 40 %"), ("runtime_vis2", "runtime, visibility > 40 %")):
        r = card["iou"][key]
        rows.append(f"| {title} (`{r['via']}`) | " + " | ".join(_fmt(r["iou"][c]) for c in classes) + " |")
    t = card["training"]
    d = card["data"]
    staged = len(t["stages"]) > 1

    def hist_row(h: dict) -> str:
        stage = f" {h['stage']} |" if staged else ""
        return f"| {h['step']} |{stage} " + " | ".join(_fmt(h["val"].get(c)) for c in classes) + " |"

    hist = "\n".join(hist_row(h) for h in t["val_history"])
    reached = card["iou"]["torch_vis0"]["iou"]
    targets = card["targets"]
    met = {c: reached[c] >= targets[c] for c in classes if c in targets}
    stage_lines = "\n" + "\n".join(_stage_line(i + 1, st) for i, st in enumerate(t["stages"]))
    lr = "per stage below" if staged else t["lr"]
    threads = "torch threads per segment below" if staged else f"{t['threads']} torch threads"
    return f"""# Model card: the shipped default model

`runtime/default_model/` (the default `--model` of `gbev infer`, `gbev eval`, `gbev bench`,
`gbev demo`) and its float16 checkpoint `runtime/default_model/model.pt` (`gbev export --ckpt`
reproduces the ONNX files from it). The same card is stored in `manifest.json` under `model_card`.

- Preset: `{card['preset']}` (see `gaussianbev/config.py`).
- Lift: {_lift_line(card.get('lift'))}.
- Data: the synthetic world ({d['generator']} version {d['generator_version']}), training split seed
  {d['train']['seed']} ({d['train']['frames']} frames), validation split seed {d['val']['seed']}
  ({d['val']['frames']} frames, a seed training never saw).
- Training: {t['steps']} steps, batch {t['batch_size']}, AdamW one-cycle peak lr {lr}, seed
  {t['seed']}, {threads}, autocast {_autocast(t)} (`gbev train --autocast`),
  BCE positive weights {t.get('pos_weight') or 2.13}{' (last stage)' if staged else ''} \
(vehicle, pedestrian, drivable area, lane boundary),
  {t['wall_seconds'] / 60:.0f} min wall time (summed over the logged windows) on {t['machine']}.{stage_lines}
- Reproduce from scratch: `{card['reproduce']}`.

## IoU on the validation split (threshold 0.5, intersection / union over the split)

| path | {' | '.join(classes)} |
|---|{'---|' * len(classes)}
{chr(10).join(rows)}

Torch and runtime agree to {card['torch_runtime_max_abs_iou_diff']:.3f} IoU points at most.

## Against the targets ({card.get('targets_from', 'issue 15')}: all objects, threshold 0.5)

| | {' | '.join(classes)} |
|---|{'---|' * len(classes)}
| target | {' | '.join(_fmt(targets.get(c)) for c in classes)} |
| reached (torch) | {' | '.join(_fmt(reached[c]) for c in classes)} |
| met | {' | '.join(('yes' if met[c] else 'no') if c in met else '-' for c in classes)} |

## Validation during training (torch, all objects)

| step |{' stage |' if staged else ''} {' | '.join(classes)} |
|---|{'---|' if staged else ''}{'---|' * len(classes)}
{hist}

## How the files are made and verified

- `model.pt` is the last stage's `last.pt` with the weights only, rounded to float16
  (`scripts/ship_default_model.py`). `generator.onnx` and `head.onnx` are `gbev export` of that
  checkpoint, run by the same script, so the ONNX graphs carry exactly the float16-rounded weights
  that the torch IoU above is measured with.
- `manifest.json` records each ONNX file's sha256 (`files`). `Pipeline.open`, and with it every
  `gbev` verb, recomputes them and refuses a model dir whose files do not match
  (`runtime/engine/manifest.py`). The graphs' input and output sizes are checked against it too.
- Check a copy by hand with `sha256sum runtime/default_model/*.onnx` against `files` in its
  manifest. `gbev export --ckpt runtime/default_model/model.pt --out DIR` re-exports the graphs.
  Export repeats the torch = runtime parity check, but the bytes depend on the torch and onnx
  versions, so do not expect identical sha256s from a re-export.
- Git stores the model files as binary (`.gitattributes`: `*.onnx`, `*.pt`, `*.npz`). They are
  rebuilt and committed only when the model changes, because each rebuild adds ~15 MB to the
  repository's history.
"""


if __name__ == "__main__":
    main()
