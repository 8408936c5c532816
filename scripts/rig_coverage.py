"""How much of a rig's IoU loss is the ground its cameras cannot see: IoU inside the rig's coverage.

A rig without a rear camera (front5) cannot see the wedge behind the car, so no model trained on anything
recovers the vehicles and road there; issue 40's "-4 / -3 on every rig of 5 or more cameras" counts them.
This script takes that part apart. A BeV cell is *covered* by a rig when the ground point at its centre
(z = 0) projects, in front of the camera, inside some camera's network input, after the runtime's resize
and crop (`runtime.engine.rig_envelope.ground_coverage`, which `gbev infer`'s rig warning also uses).
For every rig it evaluates the model on the rig's validation split (scripts/rig_transfer.py's, rendered
there when missing) twice: over every cell (the docs/rigs.md protocol) and over the rig's covered cells
only; and the baseline rig (nuscenes6, the same world seen by six cameras) over the same covered cells,
so both count the same ground. The rest of the loss is the model's (other viewing directions, fields of
view, focal lengths), what training can change.

Covered means the ground is in view, not that an object on it is (occlusion, height): a lower bound on
what is unseen. Runtime path (an exported model dir), float32; records go to docs/rigs.json ("coverage").

    python scripts/rig_coverage.py [--model runtime/default_model] [--rigs front5 wide4 high6 lowres6]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import rig_common as rc

from gaussianbev.runtime.engine.pipeline import Pipeline
from gaussianbev.runtime.engine.rig_envelope import ground_coverage
from gaussianbev.runtime.evaluation.evaluator import Evaluator, frames_with_gt
from gaussianbev.runtime.evaluation.metrics import IoUAccumulator
from gaussianbev.runtime.scene.gt_utils import valid_mask
from gaussianbev.runtime.scene.scene_format import read_calib


def scored_frames(pipeline: Pipeline, data: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(probabilities, ground-truth masks, valid pixels) of every frame of `data` on the model grid, all
    objects: run once per split, then scored under any mask."""
    source = frames_with_gt(data)
    ev = Evaluator(source, pipeline.grid)
    out = []
    for fr in pipeline.stream(source, with_gt=True, workers=1):
        gt = ev.add(fr)  # a failed frame is a one-line UserError
        out.append((fr.result.probs, gt["masks"], valid_mask(gt, 0, source.gt_where(fr.index))))
    return out


def iou(frames, threshold: float, covered: np.ndarray | None = None) -> dict:
    """IoU per class of `scored_frames` output, over every valid cell or only the `covered` ones."""
    acc = IoUAccumulator(threshold=threshold)
    for probs, masks, valid in frames:
        acc.update(probs, masks, valid if covered is None else valid & covered[None])
    return acc.iou()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="runtime/default_model", help="exported model dir")
    ap.add_argument("--label", default=None, help="the model's name in the records (default: --model)")
    ap.add_argument("--rigs", nargs="+", default=["front5", "wide4", "high6", "lowres6"])
    ap.add_argument("--work", type=Path, default=Path("build/rigs"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    os.chdir(rc.REPO)
    label = args.label or args.model
    pipeline = Pipeline.open(args.model, threads=args.threads, splat="numpy")
    rigs = dict(rc.eval_rigs(probes=True))
    split = {r: args.work / "val" / f"{r}-seed{rc.VAL_SEED}-{rc.VAL_FRAMES}" for r in [rc.BASELINE, *args.rigs]}
    for r, data in split.items():
        if r not in rigs:
            raise SystemExit(f"{r}: not a rig of scripts/rig_common.py (one of {', '.join(rigs)})")
        rc.render_split(data, rigs[r])
    t = pipeline.threshold
    base = scored_frames(pipeline, split[rc.BASELINE])  # once, scored under each rig's coverage
    for r in args.rigs:
        covered = ground_coverage(read_calib(split[r] / "calib.json"), pipeline.input_hw, pipeline.grid,
                                   pipeline.manifest.input.principal_row)
        mine = base if r == rc.BASELINE else scored_frames(pipeline, split[r])
        every, inside = iou(mine, t), iou(mine, t, covered)
        base_every, base_inside = iou(base, t), iou(base, t, covered)
        record = {"covered_fraction": float(covered.mean()), "frames": len(mine), "iou": every,
                  "iou_covered": inside, "baseline_iou": base_every, "baseline_iou_covered": base_inside,
                  "machine": rc.machine(),
                  "command": f"python scripts/rig_coverage.py --model {args.model} --rigs {r}"}
        rc.save_record("coverage", {"model": label, "rig": r}, record)
        print(f"{r}: {100 * covered.mean():.1f} % of the grid covered; "
              + "; ".join(f"{rc.SHORT[c]} {every[c]:.1f} all, {inside[c]:.1f} covered "
                          f"({base_inside[c]:.1f} {rc.BASELINE})" for c in rc.CLASSES), flush=True)
    print(rc.section_table("coverage"))
    if rc.DOC.is_file():
        rc.write_doc()


if __name__ == "__main__":
    main()
