"""Recompute model dirs' training rig envelope and principal row with this version's rig_envelope.

For model dirs exported before a field of `model_card.training_rig` or `input.principal_row` existed (the
shipped v3 dirs were): the envelope is rebuilt from the calib.json files of the training data, with the
augmentation ranges and source the manifest already records, as `gbev export` would write it today. The
graphs and their sha256s are untouched; only manifest.json is rewritten (atomically).

    python scripts/refresh_training_rig.py runtime/default_model runtime/default_model_int8 \\
        --data build/default_model/train
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from gaussianbev.runtime.engine.manifest import read_manifest, write_manifest
from gaussianbev.runtime.engine.rig_envelope import FORMAT, envelope
from gaussianbev.runtime.scene.frames import find_scene_dirs_recursive
from gaussianbev.runtime.scene.scene_format import read_calib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model_dirs", nargs="+", type=Path)
    ap.add_argument("--data", type=Path, required=True, help="the training data the model dirs' envelope names")
    args = ap.parse_args()
    calibs = [read_calib(d / "calib.json") for d in find_scene_dirs_recursive(args.data)]
    if not calibs:
        raise SystemExit(f"{args.data}: no scene dirs (calib.json) under it")
    for model_dir in args.model_dirs:
        m = read_manifest(model_dir, verify=True)
        old = m.model_card.get("training_rig")
        if not isinstance(old, dict) or old.get("format") != FORMAT:
            raise SystemExit(f"{model_dir}: its manifest records no training rig envelope to refresh")
        if not str(old["source"]).startswith(f"{args.data} ("):
            raise SystemExit(f"{model_dir}: its envelope was read from {old['source']}, not {args.data}")
        hw = (m.input.height, m.input.width)
        env = envelope(calibs, hw, old["augment"], source=old["source"], grid=m.bev_grid)
        m.model_card = {**m.model_card, "training_rig": env}
        m.input = dataclasses.replace(m.input, principal_row=env["principal_row_px"])
        write_manifest(model_dir, m)
        read_manifest(model_dir, verify=True)
        print(f"{model_dir}: principal row {env['principal_row_px']:g}, resize {env['resize'][0]:.3f}x to "
              f"{env['resize'][1]:.3f}x, coverage {env['covered']:.4f}")


if __name__ == "__main__":
    main()
