"""The synthetic world's public names at the path docs/api.md documented before the torch wing had
folders (`from gaussianbev.synth import generate_scene_dir`), so user code written against it keeps
working. The world lives in `gaussianbev.data.synth`; its submodules are only there.
"""

from .data.synth import (
    SYNTH_VERSION,
    Rig,
    SynthParams,
    frame_rng,
    generate_scene_dir,
    make_frame,
    renderer_for,
    resolve_rig,
    synthesize,
)

__all__ = ["SYNTH_VERSION", "Rig", "SynthParams", "frame_rng", "generate_scene_dir", "make_frame",
           "renderer_for", "resolve_rig", "synthesize"]
