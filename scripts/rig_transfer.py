"""How the shipped model transfers to other rigs: `gbev eval` on a validation split of every rig.

Every rig (the presets of `gbev synth --list-rigs` and nuscenes6 jittered by +-10 cm / +-3 deg) renders the
same held-out world (seed 1000, the model card's validation seed; 24 frames), and the model is evaluated
on each with all objects (threshold 0.5). Records go to docs/rigs.json ("transfer"), the table into
docs/rigs.md. Splits and evaluations are kept under build/rigs/ and reused on a rerun.

    python scripts/rig_transfer.py [--model runtime/default_model] [--frames 24] [--work build/rigs] [--probes]

scripts/rig_ablation.sh records its training variants the same way (a checkpoint, evaluated with torch):

    python scripts/rig_transfer.py --model RUN/last.pt --label VARIANT --section ablation --extra '{"steps": N}'
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import rig_common as rc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="runtime/default_model", help="model dir (runtime) or checkpoint (.pt, torch)")
    ap.add_argument("--frames", type=int, default=rc.VAL_FRAMES)
    ap.add_argument("--seed", type=int, default=rc.VAL_SEED)
    ap.add_argument("--work", type=Path, default=Path("build/rigs"))
    ap.add_argument("--workers", type=int, default=1, help="gbev synth worker processes")
    ap.add_argument("--label", default=None, help="the model's name in the table (default: --model)")
    ap.add_argument("--section", default="transfer", choices=("transfer", "ablation"), help="docs/rigs.json section")
    ap.add_argument("--probes", action="store_true", help="also the probe rigs of docs/rigs/*.json")
    ap.add_argument("--extra", default="{}", help="JSON object added to every record (e.g. the training recipe)")
    args = ap.parse_args()
    extra = json.loads(args.extra)
    os.chdir(rc.REPO)  # every path below is relative to the checkout, as the recorded commands are
    target = Path(args.model)
    label = args.label or str(target)
    host = rc.machine()
    model_files = rc.model_files(target)
    for rig, flags in rc.eval_rigs(args.probes):
        data = args.work / "val" / f"{rig}-seed{args.seed}-{args.frames}"
        synth = rc.render_split(data, flags, args.frames, args.seed, args.workers)
        res, cmd = rc.evaluate(target, data, args.work / "eval" / label.replace("/", "_") / f"{rig}.json")
        key = "model" if args.section == "transfer" else "variant"
        rc.save_record(args.section, {key: label, "rig": rig},
                       {"cameras": rc.cameras_of(data), "frames": res["frames"], "seed": args.seed,
                        "iou": res["iou"], "machine": host, "synth": rc.sh(synth),
                        "eval": rc.sh(cmd), "model_files": model_files, **extra})
        print(f"{rig}: " + ", ".join(f"{rc.SHORT[c]} {res['iou'][c]:.1f}" for c in rc.CLASSES), flush=True)
    print(rc.section_table(args.section))
    if rc.DOC.is_file():
        rc.write_doc()


if __name__ == "__main__":
    main()
