"""ONNX export of trained GaussianBeV checkpoints into runtime model directories."""
