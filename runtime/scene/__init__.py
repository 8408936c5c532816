"""Scenes on disk and the frames read from them: the scene-dir format (`scene_format`), image
headers (`image_header`), the `FrameSource` protocol and the one frame index (`frames`), and ground
truth on the model grid (`gt_utils`).

May import: `geometry` and the runtime's base modules; never the engine, outputs or evaluation.
"""
