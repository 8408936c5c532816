"""What a batch writes and how: the batch run `gbev infer` drains (`batch`), output plans,
skip-done, writing and the summary (`files`), the Ray Data path (`ray_infer`),
and results where robotics users look: a Foxglove-ready results bag
(`mcap_results`) and a Rerun recording (`rerun_out`).

May import: `engine`, `scene`, `geometry`, `splat` and the runtime's base modules; not evaluation.
The names below load lazily, so importing one module here does not pull in the others.
"""

from __future__ import annotations

import importlib

_PUBLIC = {"OutputPlan": ".files", "RunSummary": ".files", "plan_frames": ".files", "write_results": ".files",
           "BatchRun": ".batch", "run_batch": ".batch"}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
