"""Procedural multi-camera driving world: the project's training, test and demo data (torch-free).

`generate_scene_dir(out, frames, seed)` writes a scene dir; `make_frame(seed, i)` returns one frame's
world, rendering and ground truth in memory; `SynthParams(rig=resolve_rig("front5"))` renders another rig
(a preset, a rig file or a calib.json). See docs/synthetic-world.md and docs/rigs.md.
"""

from .generate import (
    SYNTH_VERSION,
    SynthParams,
    frame_rng,
    generate_scene_dir,
    make_frame,
    renderer_for,
    synthesize,
)
from .rig import Rig
from .rig_presets import resolve_rig

__all__ = ["SYNTH_VERSION", "Rig", "SynthParams", "frame_rng", "generate_scene_dir", "make_frame", "renderer_for",
           "resolve_rig", "synthesize"]
