"""Geometry both halves share: frames and rotations (`transforms`), the BeV grid and its classes
(`bev_grid`), the image feature grid (`feature_grid`) and the network-input resize/crop (`preprocess`).

May import: NumPy, OpenCV and the runtime's base modules (errors, text, fileio); nothing else here.
"""
