"""The batch inference run: `gbev infer` as a library object, so that a batch job gets its behaviour
(skip-done, refusal of outputs made by other settings, the output lock, the summary) without copying
the CLI.

`BatchRun` opens a scene dir (or a root of many) and a model, plans where every frame goes
(`outputs.OutputPlan`), and while held (`with run:`) locks the output, skips the frames whose files
exist and carry this run's record (`outputs.plan_frames`), checks that the rest can be written, and
then computes them: locally through `Pipeline.stream` and `outputs.write_results`, or on Ray Data
actors (`ray_infer`, given `RayOptions`) that write the same files. Iterating the run yields one
`FrameResult` per computed frame and counts it into `run.summary` (`outputs.RunSummary`).

The run's settings are one `InferSettings` (or its fields as keyword arguments), checked once and
handed whole to the pipeline, the run record and the Ray workers.
Progress display is the caller's: the run yields frames, `gbev infer` draws its bar around them.
May import: the runtime's frames, options, settings, outputs, pipeline and (lazily) ray_infer; never the CLI.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from ..engine.options import check_model_precision, resolve_model_dir
from ..engine.provenance import run_record
from ..engine.result import FrameResult
from ..engine.settings import InferSettings, settings_from
from ..errors import ParameterError
from ..scene import frames as _frames
from ..scene.bag_write import DEFAULT_START_NS  # frames without a clock (scene dirs): 10 Hz from here
from ..scene.frames import FrameSource
from .files import (
    RESULTS_BAG_SUFFIX,
    FrameTruth,
    OutputPlan,
    RunSummary,
    plan_frames,
    write_results,
)
from .mcap_results import frame_stamps

__all__ = ["BatchRun", "RayOptions", "run_batch"]


@dataclass(frozen=True)
class RayOptions:
    """Run on Ray Data actors instead of this process (`gaussianbev[ray]`): the cluster to join (None:
    `$RAY_ADDRESS`, else a new local instance), how many actors (None: the cluster's CPUs /
    threads_per_worker), and the CPUs each reserves (its ONNX Runtime threads). Every Ray node must
    mount the scene dirs and the output at the same paths."""

    address: str | None = None
    workers: int | None = None
    threads_per_worker: int = 1

    def __post_init__(self):
        if self.workers is not None and self.workers < 1:
            raise ParameterError("workers", f"{{name}} must be >= 1, got {self.workers}")
        if not isinstance(self.threads_per_worker, int) or self.threads_per_worker < 1:
            raise ParameterError("threads_per_worker", f"{{name}} must be an int >= 1, got {self.threads_per_worker}")


class BatchRun:
    """One batch inference run over `scene_dir` (a scene dir, or a root of scene dirs at any depth, or any
    `FrameSource` such as a ROS 2 bag's `scene.bag.BagFrames`) into `out` (a `.png` for one frame, a
    `.mcap` results bag for Foxglove (`mcap_results`), else a directory), with `settings` (an
    `InferSettings`, or its fields as keyword arguments: `gbev infer`'s options); `model` a model dir, or
    None for the shipped one of `precision` (float32 when None; given with a model dir, it must agree with
    its graphs); `rerun` (a `.rrd` path) also records the run for Rerun (`rerun_out`). A results bag and a recording
    hold every selected frame: with either, no frame is skipped as done (outputs made by other settings
    are still refused), and each is written whole and renamed into place when the run ends.

    Opening checks the options, verifies the model and reads the frame list (`frame_range` `A:B`
    selects within each scene dir, as `--frame-range`); nothing is written.
    `with run:` takes the output's lock, plans (frames done by the same settings are skipped; outputs
    of other settings are refused unless `overwrite`) and checks the output can be written; then
    `run.todo` lists the source indices to compute, and iterating the run computes and writes them,
    yielding each frame's `FrameResult` (failures as values, reported in frame order) and counting it
    into `run.summary`.
    """

    def __init__(self, scene_dir: str | os.PathLike | FrameSource, out: str | os.PathLike,
                 model: str | os.PathLike | None = None, settings: InferSettings | None = None,
                 *, precision: str | None = None, frame_range: str | None = None, overwrite: bool = False,
                 ray: RayOptions | None = None, rerun: str | os.PathLike | None = None, **options):
        self.settings = s = settings_from(settings, **options)
        if ray is not None and s.threads is not None:
            raise ParameterError("threads", "{name} sets the local run's threads; with ray give "
                                            "RayOptions(threads_per_worker=...)")
        self.model_dir = resolve_model_dir(model, precision)
        if model is not None and precision is not None:
            check_model_precision(self.model_dir, precision)
        if ray is not None:
            from . import ray_infer

            if not isinstance(scene_dir, (str, os.PathLike)) or rerun is not None or \
                    Path(out).suffix.lower() == RESULTS_BAG_SUFFIX:
                raise ParameterError("ray", "{name} runs scene dirs into PNG outputs; a bag, a results .mcap and "
                                            "a Rerun recording run in this process (leave out ray)")
            ray_infer.import_ray()  # the install hint before any work
        self.source, self.selected = _open_source(scene_dir, frame_range)
        if s.verify_inputs:
            _frames.check_input_hashes(self.source)
        self.frame_ids = [self.source.frame_ids[i] for i in self.selected]
        self.plan = OutputPlan(out, self.frame_ids, s.save_npz)
        _check_extras(self.plan, rerun)  # the install hints before the model opens
        self.overwrite, self.ray = overwrite, ray
        if ray is not None:  # the driver only plans: no sessions (it may lack the workers' provider)
            from ..engine.manifest import read_manifest

            self.record = run_record(read_manifest(self.model_dir), s)
            self.pipeline = None
        else:
            from ..engine.pipeline import Pipeline

            self.pipeline = Pipeline.open(self.model_dir, s)
            self.record = run_record(self.pipeline.manifest, s)
        self.sinks = self._sinks(rerun)
        self.todo: list[int] | None = None  # source indices to compute, once planned (`with run:`)
        self.summary: RunSummary | None = None
        self._lock = None
        self._running: Iterator[FrameResult] | None = None

    def _sinks(self, rerun) -> list:
        """The results files holding every frame: a results .mcap (`--out x.mcap`), a Rerun recording."""
        src = self.source
        stamps = frame_stamps(src, DEFAULT_START_NS)
        sinks = []
        if self.plan.kind == "mcap":
            from .mcap_results import McapResults

            sinks.append(McapResults(self.plan.out, stamps, ego_frame=getattr(src, "ego_frame", "base_link"),
                                     run_json=self.record.to_json()))
        if rerun is not None:
            from .rerun_out import RerunRecording

            sinks.append(RerunRecording(rerun, stamps, src.calib))
        return sinks

    def __enter__(self) -> BatchRun:
        self._lock = self.plan.lock()  # a second run into the same output is refused until this one ends
        self._lock.__enter__()
        try:
            self._plan()
        except BaseException as e:
            self.__exit__(type(e), e, e.__traceback__)
            raise
        return self

    def __exit__(self, *exc) -> None:
        running, self._running = self._running, None
        if running is not None:
            running.close()  # a consumer that stopped early: stop the writer (and a Ray instance started here)
        lock, self._lock = self._lock, None
        if lock is not None:
            lock.__exit__(*exc)

    def _plan(self) -> None:
        src, selected = self.source, self.selected
        verify = self.settings.verify_inputs
        todo_pos, skipped = plan_frames(self.plan, self.frame_ids, self.record, self.overwrite,
                                        inputs=lambda k: _frames.input_of(src, selected[k], verify))
        recordings = [s.path for s in self.sinks if s.path != self.plan.out]
        if recordings:  # a recording holds every selected frame: none is skipped (other settings still refused)
            if recordings[0].exists() and not self.overwrite:
                raise ParameterError("overwrite", f"{recordings[0]}: exists (a recording is written whole by each "
                                                  "run); pass {name} to replace it, or write elsewhere",
                                     python="overwrite=True")
            todo_pos, skipped = list(range(len(self.frame_ids))), 0
        self.todo = [selected[i] for i in todo_pos]
        if self.todo:
            self.plan.preflight(len(self.todo))
        self.summary = RunSummary(skipped=skipped, bad_sources=[str(p) for p, _ in getattr(src, "bad", [])],
                                  notes=list(getattr(src, "notes", ())))

    def __iter__(self) -> Iterator[FrameResult]:
        self._running = self._frames()
        return self._running

    def _frames(self) -> Iterator[FrameResult]:
        if self._lock is None:
            raise RuntimeError("iterate a BatchRun inside `with run:` (it holds the output's lock and plans the "
                               "frames)")
        results, stop = self._results()
        try:
            for fr in results:
                self.summary.add(fr)
                yield fr
        finally:
            if stop is not None:
                stop()
        if self.ray is not None:  # rows come back in completion order: report failures in frame order
            position = {self.source.frame_ids[i]: k for k, i in enumerate(self.todo)}
            self.summary.failed.sort(key=lambda f: position.get(f, len(position)))

    def _results(self) -> tuple[Iterator[FrameResult], Callable[[], None] | None]:
        if self.ray is None:
            recording = any(not s.needs_picture for s in self.sinks)  # the Rerun one: images and gaussians
            mosaic = self.settings.mosaic
            stream = self.pipeline.stream(self.source, frames=self.todo, workers=self.settings.decode_workers,
                                          keep_images=mosaic or recording)
            if recording and self.pipeline.splat_backend != "graph":
                stream = _with_gaussians(stream, self.pipeline, self.sinks)
            return write_results(stream, self.plan, mosaic=mosaic, record=self.record, sinks=self.sinks,
                                 truth=FrameTruth(self.source, self.pipeline.grid)), None
        if not self.todo:  # nothing to compute: no Ray to start
            return iter(()), None
        from . import ray_infer

        return ray_infer.results(self.source, self.todo, self.model_dir, self.plan, self.record, self.settings,
                                 self.ray)


def _check_extras(plan: OutputPlan, rerun) -> None:
    if plan.kind == "mcap":
        from ..scene.ros2 import require_ros

        require_ros()
    if rerun is not None:
        from .rerun_out import require_rerun

        require_rerun()


def _open_source(source, frame_range: str | None) -> tuple[FrameSource, list[int]]:
    """(frame source, selected indices): a path as `gbev infer --scene-dir` opens it, or a FrameSource (a
    bag's `scene.bag.BagFrames`) as it is, `frame_range` selecting over its frames."""
    if isinstance(source, (str, os.PathLike)):
        return _frames.open_scene_or_root(source, frame_range)
    if not isinstance(source, FrameSource):
        raise ParameterError("scene_dir", f"{{name}} must be a path or a FrameSource, got {type(source).__name__}")
    selected = list(_frames.select_frames(frame_range, len(source), "frame_range"))
    if not selected:
        raise ParameterError("frame_range", f"{{name}} {frame_range}: selects no frame of the {len(source)} in "
                                            f"{getattr(source, 'root', 'the source')}")
    return source, selected


def _with_gaussians(stream: Iterator[FrameResult], pipe, sinks) -> Iterator[FrameResult]:
    """The stream, handing each good frame's gaussians to the Rerun recording (`rerun_out.GaussianTap`)."""
    from .rerun_out import GaussianTap, RerunRecording

    rec = next(s for s in sinks if isinstance(s, RerunRecording))
    with GaussianTap(pipe).attached() as tap:
        for fr in stream:
            g = tap.take()
            if fr.ok and g is not None:
                rec.gaussians[fr.index] = g
            yield fr


def run_batch(scene_dir: str | os.PathLike, out: str | os.PathLike, model: str | os.PathLike | None = None,
              on_frame: Callable[[FrameResult], None] | None = None, *, settings: InferSettings | None = None,
              **options) -> RunSummary:
    """`BatchRun(scene_dir, out, model, settings, **options)` run to the end; `on_frame(fr)` for each computed
    frame (progress, logging); returns the summary (done, skipped, failed frame ids, frames/s)."""
    with BatchRun(scene_dir, out, model, settings, **options) as run:
        for fr in run:
            if on_frame is not None:
                on_frame(fr)
    return run.summary
