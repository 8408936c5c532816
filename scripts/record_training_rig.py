"""Write the training rig envelope (runtime/engine/rig_envelope.py) into a shipped model dir's model card.

    python scripts/record_training_rig.py [--train-data build/default_model/train] [--dir runtime/default_model ...]

For a model dir shipped before the envelope existed: the card's own training data (the train split's
calib.json, rendered by `gbev synth` as the model card names it) and the recipe's augmentation (the
defaults: `gbev train` without rig augmentation, as every shipped stage ran). `ship_default_model.py`
records it itself on a rebuild. The ONNX files are untouched; the manifest is rewritten with its sha256s.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-data", type=Path, default=None,
                    help="the training scene dir (default: render the card's train rig, one frame of seed 1)")
    ap.add_argument("--dir", type=Path, action="append",
                    default=None, help="model dirs to update (default: both shipped ones)")
    args = ap.parse_args()
    from gaussianbev.data.synth import generate_scene_dir
    from gaussianbev.export.training_rig import training_rig
    from gaussianbev.runtime.engine.manifest import read_manifest, write_manifest
    from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIRS

    dirs = args.dir or list(DEFAULT_MODEL_DIRS.values())
    with tempfile.TemporaryDirectory() as tmp:
        data = args.train_data
        if data is None:  # the train split's rig: `gbev synth --seed 1` writes one calib.json for all frames
            data = Path(tmp) / "train"
            generate_scene_dir(data, frames=1, seed=1)
        for d in dirs:
            m = read_manifest(d)
            rig = training_rig({"data": str(data), "augment": True}, (m.input.height, m.input.width),
                               grid=m.bev_grid)
            rig["source"] = ("gbev synth train split (seed 1, the default nuscenes6 rig at 400x225), recipe "
                             "augmentation (gbev train defaults, no rig augmentation)")
            m.model_card = {**m.model_card, "training_rig": rig}
            write_manifest(d, m)
            print(f"{d}: training rig of {rig['cameras']} cameras, heights {rig['height_m']}, focal {rig['focal_px']}, "
                  f"{100 * rig['covered']:.1f} % of the grid covered")


if __name__ == "__main__":
    main()
