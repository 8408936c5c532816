"""Results to files for batch runs (`gbev infer`): where each frame goes, what is already done,
writing on a background thread, and the run's summary line.

Rendering and PNG encoding are ~20 % of a tiny-preset frame, so they run on one writer thread while
the next frame infers; at most `ahead` frames wait there, so memory stays bounded. Every file is
written atomically (a killed run never leaves a half-written output), so "all outputs exist" is a
sound test for a frame being done.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from .errors import ParameterError, UserError
from .result import FrameResult, Timings


class OutputPlan:
    """`out` ending in .png: that file (and .npz beside it) for exactly one frame; otherwise a directory
    with `<frame id>.png` (and `.npz`) per frame."""

    def __init__(self, out: str | os.PathLike, frame_ids: list[str], save_npz: bool = False):
        self.out = Path(out)
        self.save_npz = save_npz
        if self.out.suffix.lower() == ".png":
            if len(frame_ids) != 1:
                raise ParameterError("out", f"{self.out}: {{name}} is a .png file but {len(frame_ids)} frames are "
                                            "selected; give a directory")
            self._files = {frame_ids[0]: [self.out] + ([self.out.with_suffix(".npz")] if save_npz else [])}
        else:
            if self.out.exists() and not self.out.is_dir():
                raise UserError(f"{self.out}: exists and is not a directory (give a directory, or a .png path for one frame)")
            self._files = {f: [self.out / f"{f}.png"] + ([self.out / f"{f}.npz"] if save_npz else []) for f in frame_ids}

    def files(self, frame_id: str) -> list[Path]:
        """The files a frame's run writes, PNG first."""
        return self._files[frame_id]

    def is_done(self, frame_id: str) -> bool:
        return all(p.exists() for p in self._files[frame_id])


def _write(plan: OutputPlan, fr: FrameResult, mosaic: bool) -> FrameResult:
    paths = plan.files(fr.frame_id)
    fr.result.save_png(paths[0], fr.images if mosaic else None, title=f"BeV {fr.frame_id}")
    if plan.save_npz:
        fr.result.save_npz(paths[1])
    return fr


def _done(fr: FrameResult) -> Future:
    f: Future = Future()
    f.set_result(fr)
    return f


def write_results(results: Iterable[FrameResult], plan: OutputPlan, mosaic: bool = True,
                  ahead: int = 2) -> Iterator[FrameResult]:
    """Write each good frame's outputs on a writer thread; yield every frame, in order, once its files
    are written (a write that fails turns the frame into a failed one, with the reason)."""
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="gbev-write") as writer:
        pending: deque[tuple[FrameResult, Future]] = deque()

        def finished(keep: int) -> Iterator[FrameResult]:
            while len(pending) > keep:
                fr, fut = pending.popleft()
                try:
                    yield fut.result()
                except UserError as e:
                    fr.error, fr.result = str(e), None
                    yield fr

        for fr in results:
            pending.append((fr, writer.submit(_write, plan, fr, mosaic) if fr.ok else _done(fr)))
            yield from finished(ahead)
        yield from finished(0)


@dataclass
class RunSummary:
    """Counts and speed of a batch run: frames done / skipped / failed, wall and compute frames/s."""

    skipped: int = 0
    done: int = 0
    failed: list[str] = field(default_factory=list)
    totals: Timings = field(default_factory=Timings)
    started: float = field(default_factory=time.perf_counter)

    def add(self, fr: FrameResult) -> None:
        if fr.ok:
            self.done += 1
            for k, v in fr.timings.items():
                self.totals[k] += v
        else:
            self.failed.append(fr.frame_id)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def line(self, redo: str = "overwrite=True redoes them") -> str:
        """`N frames in S s (F frames/s); compute ...; K skipped (outputs exist; <redo>); J failed: ids`."""
        elapsed = self.elapsed
        text = f"{self.done} frames in {elapsed:.2f} s ({self.done / elapsed if elapsed > 0 else 0.0:.2f} frames/s)"
        if self.done:
            compute = self.totals.compute / self.done
            text += f"; compute {compute * 1e3:.0f} ms/frame ({1.0 / compute if compute > 0 else 0.0:.2f} frames/s)"
        if self.skipped:
            text += f"; {self.skipped} skipped (outputs exist; {redo})"
        if self.failed:
            text += f"; {len(self.failed)} failed: {', '.join(self.failed)}"
        return text
