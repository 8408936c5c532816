"""Procedural multi-camera driving world: the project's training, test and demo data (torch-free).

`generate_scene_dir(out, frames, seed)` writes a scene dir; `make_frame(seed, i)` returns one frame's
world, rendering and ground truth in memory. See docs/synthetic-world.md.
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

__all__ = ["SYNTH_VERSION", "SynthParams", "frame_rng", "generate_scene_dir", "make_frame", "renderer_for", "synthesize"]
