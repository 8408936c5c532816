"""Torch-free deployment runtime: scene IO, geometry, splatting and ONNX Runtime inference.

Nothing here imports torch or any other part of gaussianbev; both halves share these formats.
"""
