"""nuScenes support (optional extra `gaussianbev[nuscenes]`, the official nuscenes-devkit).

- `adapter.NuScenesFrames`: a frame source over a nuScenes data root (images, calibration, BeV
  ground truth, sparse LiDAR depth) with the arrays of a scene-dir frame;
- `convert.convert_to_scene_dirs`: one scene dir per nuScenes scene (`gbev nuscenes-to-scene-dir`);
- `writer.write_synthetic_nuscenes`: a small nuScenes-format dataset built from synthetic-world
  frames, so all of the above is tested without the real dataset.

The devkit is imported lazily (`devkit.py`); importing this package costs nothing. See docs/nuscenes.md.
"""
