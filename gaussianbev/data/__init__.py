"""What training and evaluation read: `dataset` (SceneDataset, its augmentation and collate),
`frame_cache` (decoded images in a memory-mapped file), `rig_augment` (turned, shifted and dropped
cameras), and the two sources of scene dirs, `synth` (the procedural world) and `nuscenes` (the
devkit adapter and converter). NumPy and OpenCV: torch only inside `collate`, which stacks samples
into tensors.

May import: numpy, opencv (torch lazily, in `collate`) and `gaussianbev.runtime` (the scene format
and geometry); nothing of `nn`, `training`, export or the CLI. Importing this package loads nothing:
import the module you need.
"""
