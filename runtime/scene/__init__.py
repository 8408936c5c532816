"""Scenes on disk and the frames read from them: the scene-dir format (`scene_format`), image
headers (`image_header`), the `FrameSource` protocol and the one frame index (`frames`), ground
truth on the model grid (`gt_utils`), and ROS 2 bags: the message conventions (`ros2`), a bag as a
`FrameSource` (`bag`: `BagFrames`) and a scene dir written as a bag (`bag_write`).

May import: `geometry` and the runtime's base modules; never the engine, outputs or evaluation.
"""
