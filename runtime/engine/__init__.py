"""The inference engine: `Pipeline` (`pipeline`), its ONNX Runtime and OpenVINO sessions
(`ort_session`, `ov_session`), the model-dir manifest (`manifest`), the runtime's choices
(`options`), one run's settings checked once (`settings`: `InferSettings`), per-calibration input
plans (`rig`), decode prefetch (`prefetch`), results and their pictures (`result`, `visualize`) and
the run record every output carries (`provenance`).

May import: `geometry`, `scene`, `splat` and the runtime's base modules; never outputs or evaluation.
"""
