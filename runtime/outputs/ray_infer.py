"""`gbev infer --ray`: the same batch inference on a Ray cluster, through Ray Data (`gaussianbev[ray]`).

No scheduler of our own: the driver plans (which frames, which are done, the run record) exactly as
the local run does, then hands Ray Data a dataset of frame references (scene dir path, frame id,
output name) and `map_batches` it through `InferWorker`, a stateful actor class: each actor opens the
model dir once (`Pipeline.open`, sha256s verified against the manifest as locally) and writes its
frames' outputs itself, with the local writer (`outputs.write_results`: atomic writes, the run
record inside every file), to the output path every worker mounts at the same place. What comes
back to the driver is one small row per frame: (name, ok, reason, timings).

The model dir does not need a shared filesystem: the driver puts the bytes of `manifest.json` and
the files it lists in Ray's object store once (`ray.put`); each actor writes them to a temporary
dir of its own and opens that.

Ray is imported inside the functions: the runtime stays importable (and torch-free) without it.
Ray Data's pattern for batch inference with a model loaded once per actor: `map_batches` with a
callable class and an `ActorPoolStrategy` (see docs/scale-out.md).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import socket
import sys
import tempfile
import threading
import weakref
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from ..engine.manifest import MANIFEST_NAME, read_manifest
from ..engine.provenance import RunRecord
from ..engine.result import FrameResult, Timings
from ..engine.settings import InferSettings
from ..errors import ParameterError, UserError, WriteError, install_hint

if TYPE_CHECKING:
    from .batch import RayOptions

MAX_BATCH = 16  # frames per map_batches call: small enough for a live progress bar, large enough
# to spread Ray's per-call cost (and a killed job loses at most one batch per worker, uncommitted)


@dataclass(frozen=True)
class FrameTask:
    """One frame for a worker: its scene dir (a path every worker reads at the same place), its frame
    id there, its output name (`<scene rel path>/<frame id>`, or the bare frame id for one scene dir)
    and its position in the run's plan."""

    scene: str
    frame: str
    name: str
    order: int


@dataclass(frozen=True)
class WorkerJob:
    """What each actor needs beside the run's `InferSettings` to do exactly what the local run would."""

    out: str  # the output dir, as every node mounts it
    record: str  # the driver's RunRecord as JSON: each actor checks its own against it
    threads: int = 1  # `RayOptions.threads_per_worker`: checked against each node's own cores there
    model_name: str = ""  # the model dir's name on the driver (the actor opens a temporary copy)


def import_ray():
    """`ray` and `ray.data`, or a one-line UserError with the install hint."""
    try:
        import ray
        import ray.data  # noqa: F401 - the Data library is the [data] part of ray
    except ImportError:
        raise UserError(f"--ray needs Ray Data, which is not installed; {install_hint('ray')}") from None
    return ray


def connect(address: str | None) -> tuple[object, bool]:
    """(ray, whether this call started a local instance it must stop).

    Joins an already initialised Ray as is; else `address` (a cluster's `HOST:PORT` or `ray://...`);
    else `$RAY_ADDRESS` (what `ray job submit` sets for its job); else starts a local instance with
    this machine's cores.
    """
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        check_reachable(address)  # Ray itself retries a dead address for minutes
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(address="local", num_cpus=os.cpu_count() or 1, **kwargs)
    except (ConnectionError, ValueError, RuntimeError) as e:
        where = f"Ray at {address}" if address else "a local Ray instance"
        text = str(e).strip().splitlines()
        raise UserError(f"{where}: cannot start or join it ({text[0] if text else type(e).__name__})") from None
    return ray, not address


PROBE_SECONDS = 5.0


def check_reachable(address: str, timeout: float = PROBE_SECONDS) -> None:
    """A one-line UserError, within `timeout` seconds, when nothing accepts a TCP connection at a
    `HOST:PORT` or `ray://HOST:PORT` address (`auto` / `local` and other forms are left to Ray)."""
    text = address.strip()
    bare = text.split("://", 1)[1] if "://" in text else text
    host, sep, port = bare.rstrip("/").rpartition(":")
    if not sep or not port.isdigit() or not host:
        return
    host = host.strip("[]")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        why = f"no answer within {timeout:.0f} s" if isinstance(e, TimeoutError) else (e.strerror or str(e))
        raise UserError(f"Ray at {address}: cannot connect ({why}); is a Ray head running there "
                        "(`ray start --head`)?") from None


def model_bytes(model_dir: str | os.PathLike) -> dict[str, bytes]:
    """manifest.json and the files it lists, verified (sha256s) and read: what the workers rebuild."""
    model_dir = Path(model_dir)
    manifest = read_manifest(model_dir)
    return {name: (model_dir / name).read_bytes() for name in [MANIFEST_NAME, *sorted(manifest.files)]}


def _record_mismatch(mine: RunRecord, planned: RunRecord) -> list[str]:
    """What differs between this worker's record and the driver's, worded for the worker's side."""
    return ["another model" if k == "model" else f"{k} {a} here, {b} on the driver"
            for k, a, b in planned.differing(mine)]


class _BatchFrames:
    """The frames of one map_batches call as a FrameSource (scene dirs opened once per actor)."""

    def __init__(self, tasks: list[tuple[str, str, str]], scenes):
        self.tasks = tasks
        self.frame_ids = [name for _, _, name in tasks]
        self._scenes = scenes

    def __len__(self) -> int:
        return len(self.tasks)

    def calib(self, i: int):
        return self._scenes(self.tasks[i][0]).calib

    def load_images(self, i: int):
        scene, frame, _ = self.tasks[i]
        return self._scenes(scene).load_images(frame)

    def has_gt(self, i: int) -> bool:
        scene, frame, _ = self.tasks[i]
        return self._scenes(scene).has_gt(frame)

    def load_gt(self, i: int):
        scene, frame, _ = self.tasks[i]
        return self._scenes(scene).load_gt(frame)

    def gt_where(self, i: int) -> str:
        scene, frame, _ = self.tasks[i]
        return str(self._scenes(scene).gt_path(frame))

    hashes_inputs = True  # scene dirs: `frame_input(..., verify=True)` hashes their bytes

    def input_of(self, i: int, verify: bool = False) -> dict:
        from ..scene.frames import frame_input

        scene, frame, _ = self.tasks[i]
        return frame_input(self._scenes(scene), frame, verify)


class InferWorker:
    """The Ray Data actor: opens the model once, then infers and writes the frames of each batch.

    A problem that makes every frame of this worker fail (the model does not verify, the provider is
    missing on this node, its settings would give other outputs than the driver planned) is not
    raised here - Ray would bury it in a traceback and retry - but returned on every row with
    `fatal`, which the driver turns into one error line.
    """

    def __init__(self, model, settings: InferSettings, job: WorkerJob):
        import ray

        from ..engine.provenance import run_record

        self.job = job
        self.host = socket.gethostname()
        self.fatal = ""
        self._scene_cache: dict[str, object] = {}
        self._scene_errors: dict[str, UserError] = {}
        try:
            files = ray.get(model[0])
            tmp = tempfile.mkdtemp(prefix="gbev-model-")
            self._cleanup = weakref.finalize(self, shutil.rmtree, tmp, ignore_errors=True)
            for name, data in files.items():
                (Path(tmp) / name).write_bytes(data)
            from ..engine.pipeline import Pipeline

            self.settings = replace(settings, threads=job.threads)  # checked here, against this node's cores
            self.pipe = Pipeline.open(tmp, self.settings)
            if job.model_name:
                from ..engine.pipeline import model_label

                self.pipe.model_label = model_label(job.model_name, self.pipe.manifest)
            self.record = run_record(self.pipe.manifest, self.settings)
            planned = RunRecord.from_json(job.record)
            diff = _record_mismatch(self.record, planned) if planned is not None else ["no record from the driver"]
            if diff:
                self.fatal = (f"Ray worker on {self.host} would write other outputs than the driver planned "
                              f"({', '.join(diff)}); install the same gaussianbev and extras on every node")
        except (UserError, OSError) as e:
            self.fatal = f"Ray worker on {self.host}: {e}"

    def _scene(self, path: str):
        from ..scene.scene_format import SceneDir

        if path in self._scene_errors:
            raise self._scene_errors[path]
        scene = self._scene_cache.get(path)
        if scene is None:
            try:
                scene = SceneDir(path, strict=False)
            except UserError as e:
                self._scene_errors[path] = e
                raise
            if len(self._scene_cache) >= 64:  # a long run visits thousands of scene dirs: keep a few
                self._scene_cache.pop(next(iter(self._scene_cache)))
            self._scene_cache[path] = scene
        return scene

    def __call__(self, batch: dict) -> dict:
        from .files import FrameTruth, OutputPlan, write_results

        names = [str(x) for x in batch["name"]]
        orders = [int(x) for x in batch["order"]]
        worker = f"{self.host}:{os.getpid()}"
        if self.fatal:
            n = len(names)
            return {"name": names, "order": orders, "ok": [False] * n, "reason": [self.fatal] * n,
                    "fatal": [True] * n, "timings": ["{}"] * n, "worker": [worker] * n}
        tasks = [(str(s), str(f), n) for s, f, n in zip(batch["scene"], batch["frame"], names)]
        src = _BatchFrames(tasks, self._scene)
        s = self.settings
        ok, reason, timings = {}, {}, {}
        try:
            plan = OutputPlan(self.job.out, names, s.save_npz)
        except UserError as e:  # the output path is not a directory on this worker
            plan, err = None, str(e)
        if plan is None:
            for name in names:
                ok[name], reason[name], timings[name] = False, err, {}
        else:
            stream = self.pipe.stream(src, workers=s.decode_workers, keep_images=s.mosaic)
            try:
                for fr in write_results(stream, plan, mosaic=s.mosaic, record=self.record,
                                        truth=FrameTruth(src, self.pipe.grid)):
                    ok[fr.frame_id], reason[fr.frame_id], timings[fr.frame_id] = fr.ok, fr.error or "", dict(fr.timings)
            except WriteError as e:  # no room or a read-only output: the batch's other frames are not computed
                for name in names:
                    if name not in ok:
                        ok[name], reason[name], timings[name] = False, str(e), {}
        return {"name": names, "order": orders, "ok": [ok[n] for n in names], "reason": [reason[n] for n in names],
                "fatal": [False] * len(names), "timings": [json.dumps(timings[n]) for n in names],
                "worker": [worker] * len(names)}


def _quiet_ray_data() -> None:
    """Ray Data's INFO lines (execution plans, progress logging) off the console: the CLI has its own
    progress bar and summary; Ray's full logs stay in its session log dir."""
    for h in logging.getLogger("ray.data").handlers:
        if type(h).__name__ == "PlainRayHandler" or (isinstance(h, logging.StreamHandler)
                                                      and not isinstance(h, logging.FileHandler)):
            h.setLevel(logging.ERROR)
    import ray.data

    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False


# Lines Ray's C++ core worker logs at error level on a run that is fine. Ray Data passes its own actors' context
# and map function by object reference and asks for actor restarts; Ray warns that a restart would fail should
# those references be lost (ray-project/ray#53727), which only happens if the driver dies, ending the job anyway.
NOT_ERRORS = ("has constructor arguments in the object store and max_restarts > 0",)


class NativeStderrFilter:
    """Drop NOT_ERRORS lines that native code (Ray's C++ core worker) writes to file descriptor 2.

    fd 2 becomes a pipe read by a thread that passes every other line on to the real stderr; Python's own
    `sys.stderr` is pointed at a copy of the real stderr meanwhile, so progress bars still see a terminal.
    `stop()` restores both. Best effort: where fds cannot be juggled, nothing is filtered.
    """

    def __init__(self, patterns: tuple[str, ...] = NOT_ERRORS):
        self.patterns = patterns
        self._saved = self._thread = self._py = None
        try:
            sys.stderr.flush()
            self._saved = os.dup(2)
            r, w = os.pipe()
            os.dup2(w, 2)
            os.close(w)
        except (OSError, ValueError, AttributeError):
            self._saved = None
            return
        try:
            python_on_fd2 = sys.stderr.fileno() == 2
        except (OSError, ValueError, AttributeError):
            python_on_fd2 = False  # captured (a test harness, a notebook): it does not write to fd 2
        if python_on_fd2:
            self._py = sys.stderr
            sys.stderr = open(os.dup(self._saved), "w", buffering=1,
                              encoding=getattr(self._py, "encoding", None) or "utf-8", errors="backslashreplace")
        self._thread = threading.Thread(target=self._pump, args=(r,), name="gbev-stderr-filter", daemon=True)
        self._thread.start()

    def _pump(self, r: int) -> None:
        with os.fdopen(r, "rb") as src:
            for line in src:
                if not any(p.encode() in line for p in self.patterns):
                    try:
                        os.write(self._saved, line)
                    except OSError:
                        pass

    def stop(self) -> None:
        if self._saved is None:
            return
        try:
            sys.stderr.flush()
            os.dup2(self._saved, 2)  # closes the pipe's write end: the pump reads to the end and stops
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._py is not None:
            filtered, sys.stderr = sys.stderr, self._py
            filtered.close()
        os.close(self._saved)
        self._saved = None


def cluster_cpus(ray) -> float:
    return float(ray.cluster_resources().get("CPU", 0.0))


def batch_size_for(n_frames: int, workers: int) -> int:
    """Frames per map_batches call: at most MAX_BATCH, and at least ~4 calls per worker when there are
    few frames (so that every worker gets some)."""
    return max(1, min(MAX_BATCH, math.ceil(n_frames / (4 * max(1, workers)))))


def run_frames(ray, tasks: list[FrameTask], model_dir: str | os.PathLike, settings: InferSettings, job: WorkerJob,
               workers: int | None, started_here: bool) -> Iterator[FrameResult]:
    """Run `tasks` on `workers` actors of `job.threads` CPUs each; yield one FrameResult per frame
    (no BevResult: the outputs are already written), in completion order. A fatal worker problem raises
    UserError (once, one line)."""
    import ray.data

    if not tasks:
        return
    threads = job.threads
    cpus = cluster_cpus(ray)
    if workers is None:
        workers = max(1, int(cpus // threads))
    elif started_here and workers * threads > cpus:
        raise ParameterError("workers", f"{{name}} {workers} x {threads} thread(s) per worker needs "
                                        f"{workers * threads} "
                                        f"CPUs; the local Ray instance has {cpus:g}")
    _quiet_ray_data()
    model = ray.put(model_bytes(model_dir))
    batch = batch_size_for(len(tasks), workers)
    blocks = math.ceil(len(tasks) / batch)
    workers = min(workers, blocks)  # no idle actors (each loads the model) for a short list
    items = [{"scene": t.scene, "frame": t.frame, "name": t.name, "order": t.order} for t in tasks]
    ds = ray.data.from_items(items, override_num_blocks=blocks)
    ds = ds.map_batches(
        InferWorker,
        fn_constructor_kwargs={"model": [model], "settings": settings, "job": job},  # model: ray.get'ed by the actor
        batch_size=batch,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=workers),
        num_cpus=threads,
    )
    for row in ds.iter_rows():
        if row["fatal"]:
            raise UserError(str(row["reason"]))
        t = json.loads(row["timings"]) if row["timings"] else {}
        yield FrameResult(int(row["order"]), str(row["name"]), error=None if row["ok"] else str(row["reason"]),
                          timings=Timings(**t))


def results(src, todo: list[int], model_dir, plan, record: RunRecord, settings: InferSettings, where: RayOptions):
    """(FrameResults of the `todo` frames of `src`, run with `settings` and written by Ray workers, on the
    cluster and actors `where` names; a function that stops the Ray instance this call started, or None)."""
    ray, started = connect(where.address)
    tasks = [FrameTask(str(src.refs[i].scene.root.resolve()), src.refs[i].frame_id, src.frame_ids[i], k)
             for k, i in enumerate(todo)]
    job = WorkerJob(out=str(plan.out.resolve()), record=record.to_json(), threads=where.threads_per_worker,
                    model_name=Path(model_dir).name)
    quiet = NativeStderrFilter()

    def stop() -> None:
        if started:
            ray.shutdown()
        quiet.stop()

    return run_frames(ray, tasks, model_dir, settings, job, where.workers, started), stop
