"""Write the training rig envelope (runtime/engine/rig_envelope.py) and principal row into shipped model dirs.

    python scripts/record_training_rig.py [--train-data build/default_model/train] [--dir runtime/default_model ...]

For a model dir shipped before a field of the envelope (`model_card.training_rig`) or `input.principal_row`
existed, as `gbev export` would write them today: the card's own training data (the train split's
calib.json, rendered by `gbev synth` as the model card names it) under the augmentation the manifest's
envelope already records (v3: the recipe's, with focal and principal-point jitter), or, for a manifest with
no envelope yet, the recipe's defaults without rig augmentation (as v2's stages ran). `ship_default_model.py`
records both itself on a rebuild. The ONNX files are untouched; the manifest is rewritten with its sha256s.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-data", type=Path, default=None,
                    help="the training scene dir (default: render the card's train rig, one frame of seed 1)")
    ap.add_argument("--dir", type=Path, action="append",
                    default=None, help="model dirs to update (default: both shipped ones)")
    args = ap.parse_args()
    from gaussianbev.runtime.engine.manifest import MODEL_FILE, read_manifest, write_manifest
    from gaussianbev.runtime.engine.options import DEFAULT_MODEL_DIRS
    from gaussianbev.runtime.engine.rig_envelope import FORMAT, envelope
    from gaussianbev.runtime.scene.scene_format import read_calib

    dirs = args.dir or list(DEFAULT_MODEL_DIRS.values())
    with tempfile.TemporaryDirectory() as tmp:
        data = args.train_data
        if data is None:  # the train split's rig: `gbev synth --seed 1` writes one calib.json for all frames
            from gaussianbev.data.synth import generate_scene_dir

            data = Path(tmp) / "train"
            generate_scene_dir(data, frames=1, seed=1)
        calibs = [read_calib(data / "calib.json")]
        for d in dirs:
            m = read_manifest(d)
            hw = (m.input.height, m.input.width)
            old = m.model_card.get("training_rig")
            if isinstance(old, dict) and old.get("format") == FORMAT:
                rig = envelope(calibs, hw, old["augment"], source=old["source"], grid=m.bev_grid)
            else:
                from gaussianbev.export.training_rig import training_rig

                rig = training_rig({"data": str(data), "augment": True}, hw, grid=m.bev_grid)
                rig["source"] = ("gbev synth train split (seed 1, the default nuscenes6 rig at 400x225), recipe "
                                 "augmentation (gbev train defaults, no rig augmentation)")
            m.model_card = {**m.model_card, "training_rig": rig}
            m.input = dataclasses.replace(m.input, principal_row=rig["principal_row_px"])
            write_manifest(d, m)
            if MODEL_FILE in m.files:  # its metadata carries the input rule too: composed again from the new one
                from gaussianbev.runtime.engine.single_graph import add_to_dir

                add_to_dir(d)
            read_manifest(d, verify=True)
            print(f"{d}: training rig of {rig['cameras']} cameras, heights {rig['height_m']}, focal {rig['focal_px']}, "
                  f"{100 * rig['covered']:.1f} % of the grid covered, principal row {rig['principal_row_px']:g}, "
                  f"images resized {rig['resize'][0]:.2f}x to {rig['resize'][1]:.2f}x")


if __name__ == "__main__":
    main()
