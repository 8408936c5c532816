"""The training rig envelope of a checkpoint (`runtime.engine.rig_envelope`), for its model dir's manifest.

Read from what the run trained on: the calib.json of every scene dir under its `--data`, and its
augmentation (`data.Augmentation`: the image / BeV ranges and the rig augmentation). A checkpoint
without training options (a stripped or shipped one), or whose data is not on this machine, gets no
envelope, and the runtime then warns about no rig.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from gaussianbev.runtime.engine.rig_envelope import envelope
from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.geometry.bev_grid import BevGrid
from gaussianbev.runtime.scene.frames import find_scene_dirs_recursive
from gaussianbev.runtime.scene.scene_format import read_calib

MAX_CALIBS = 256  # distinct rigs read (nuScenes-sized data has one calib.json per scene)


def augmentation_ranges(train_options: dict) -> dict:
    """The `data.Augmentation` a run with these options trained under, as plain ranges."""
    from gaussianbev.data.dataset import Augmentation

    base = Augmentation() if train_options.get("augment", True) else Augmentation.none()
    rig = dict(train_options.get("rig_augment") or {})
    return {k: (list(v) if isinstance(v, tuple) else v)
            for k, v in dataclasses.asdict(dataclasses.replace(base, **rig)).items()}


def training_rig(train_options: dict | None, input_hw: tuple[int, int], log=lambda msg: None,
                 grid: BevGrid | None = None) -> dict | None:
    """The envelope of the rigs under `train_options["data"]` (with their coverage of the model's `grid`),
    or None (with a note to `log`) when unknown."""
    if not train_options or not train_options.get("data"):
        return None
    data = str(train_options["data"])
    if data.startswith("nuscenes:"):
        log("no training rig envelope: nuScenes data (its rigs are not read at export)")
        return None
    root = Path(data)
    try:
        dirs = find_scene_dirs_recursive(root) if root.is_dir() else []
        calibs = [read_calib(d / "calib.json") for d in dirs[:MAX_CALIBS]]
    except (OSError, UserError):
        calibs = []
    if not calibs:
        log(f"no training rig envelope: the training data {root} is not readable here")
        return None
    return envelope(calibs, input_hw, augmentation_ranges(train_options), source=f"{root} ({len(calibs)} calib.json)",
                    grid=grid)
