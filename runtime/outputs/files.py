"""Results to files for batch runs (`gbev infer`): where each frame goes, what is already done,
writing on a background thread, and the run's summary line.

Rendering and PNG encoding are ~20 % of a tiny-preset frame, so they run on one writer thread while
the next frame infers; at most `ahead` frames wait there, so memory stays bounded. Every file is
written atomically (a killed run never leaves a half-written output) and carries the record of what
made it (`provenance`), so a rerun skips a frame only when its files exist, decode and were made by
the same settings.
"""

from __future__ import annotations

import errno
import os
import shutil
import socket
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from ..engine.provenance import RunRecord, existing_output
from ..engine.result import FrameResult, Timings
from ..errors import ParameterError, UserError, WriteError, warn
from ..fileio import atomic_write_bytes
from ..scene.gt_utils import crop_gt
from ..text import plural

try:
    import fcntl
except ImportError:  # Windows: no flock, no output lock
    fcntl = None

PER_FRAME_BYTES = 2 << 20  # a generous bound of one frame's PNG + npz, for the free-space preflight
LOCK_NAME = ".gbev-infer.lock"
# names that say "a file", never a directory of PNGs (`--out x.jpg` would otherwise make a folder x.jpg/)
RESULTS_BAG_SUFFIX = ".mcap"  # `--out results.mcap`: a ROS 2 bag of results (outputs.mcap_results)
FILE_SUFFIXES = (".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".gif", ".npz", ".npy", ".json", ".txt")


class OutputPlan:
    """`out` ending in .png: that file (and .npz beside it) for exactly one frame; otherwise a directory
    with `<frame id>.png` (and `.npz`) per frame."""

    def __init__(self, out: str | os.PathLike, frame_ids: list[str], save_npz: bool = False):
        self.out = Path(out)
        self.save_npz = save_npz
        self.kind = "dir"
        if self.out.suffix.lower() == RESULTS_BAG_SUFFIX:  # one results bag for every frame (mcap_results)
            if save_npz:
                raise ParameterError("save_npz", f"{self.out}: {{name}} writes .npz files beside PNGs; a results "
                                                 ".mcap holds the probabilities itself (foxglove Grid)")
            if self.out.is_dir():
                raise UserError(f"{self.out}: is an existing directory, not a results .mcap file")
            self.kind = "mcap"
            self._files = {f: [] for f in frame_ids}
        elif self.out.suffix.lower() == ".png":
            self.kind = "png"
            if len(frame_ids) != 1:
                raise ParameterError("out", f"{self.out}: {{name}} is a .png file but {len(frame_ids)} frames are "
                                            "selected; give a directory")
            if self.out.is_dir():
                raise UserError(f"{self.out}: is an existing directory, not a .png file (give another path, "
                                "or the directory without the .png name)")
            self._files = {frame_ids[0]: [self.out] + ([self.out.with_suffix(".npz")] if save_npz else [])}
        else:
            if self.out.suffix.lower() == ".rrd" and not self.out.is_dir():
                raise UserError(f"{self.out}: is a Rerun recording's name: give it to --rerun (rerun= in Python); "
                                "the output is a directory, a .png or a results .mcap")
            if self.out.suffix.lower() in FILE_SUFFIXES and not self.out.is_dir():
                raise UserError(f"{self.out}: gbev infer writes PNG files (and .npz beside them): give a .png "
                                "path for one frame, or a directory")
            if self.out.exists() and not self.out.is_dir():
                raise UserError(f"{self.out}: exists and is not a directory (give a directory, or a .png path for "
                                "one frame)")
            self._files = {f: [self.out / f"{f}.png"] + ([self.out / f"{f}.npz"] if save_npz else [])
                           for f in frame_ids}

    def files(self, frame_id: str) -> list[Path]:
        """The files a frame's run writes, PNG first."""
        return self._files[frame_id]

    def is_done(self, frame_id: str) -> bool:
        """Whether every output file exists (see `state` for whether they are valid and by whom); never for a
        results bag, which is written whole by each run."""
        return self.kind != "mcap" and all(p.exists() for p in self._files[frame_id])

    @property
    def single_file(self) -> bool:
        """One file (a .png of one frame, a results .mcap) rather than a directory of frames."""
        return self.kind != "dir"

    def state(self, frame_id: str, record: RunRecord) -> tuple[str, str]:
        """("done" | "todo" | "differs", why) of a frame's existing outputs against this run's record.

        done: every file exists, decodes and carries `record`; todo: a file is missing or does not
        decode (it is recomputed); differs: a valid file made by other settings (the reason says which).
        """
        if self.kind == "mcap":
            return "todo", ""
        for path in self._files[frame_id]:
            status, made_by = existing_output(path)
            if status == "missing":
                return "todo", f"{path}: missing"
            if status == "corrupt":
                return "todo", f"{path}: does not decode"
            if made_by is None:
                return "differs", f"{path}: has no run record (made by an older gbev or another tool)"
            diff = record.differences(made_by)
            if diff:
                return "differs", f"{path}: made with {', '.join(diff)}"
        return "done", ""

    @property
    def lock_path(self) -> Path:
        """The lock file of this output: `OUT/.gbev-infer.lock`, or `.NAME.gbev-infer.lock` beside a .png or .mcap."""
        if self.single_file:
            return self.out.parent / f".{self.out.name}{LOCK_NAME}"
        return self.out / LOCK_NAME

    @contextmanager
    def lock(self) -> Iterator[None]:
        """Hold this output's lock (flock) for a run: a second run into the same output while one is
        running is refused in one line instead of both writing and one run's files silently replaced.

        A lock that cannot be taken where outputs could be written (the lock path is a directory, a
        file this user cannot open, a dangling link) refuses the run in one line naming it: two runs
        would otherwise both go on unlocked. Where the folder cannot be written at all (nobody writes
        there; the preflight names it if there is work) the run goes on unlocked; on a filesystem without
        locks too, with one warning. The lock file is removed when the run ends."""
        path = self.lock_path
        fd = _open_lock(path) if fcntl is not None else -1
        held = False
        try:
            while fd >= 0:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    who = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another process"
                    raise UserError(f"{self.out}: another gbev infer is writing there ({who}); wait for it to "
                                    "end or give another --out") from None
                except OSError as e:  # a filesystem without locks (some NFS mounts): said, not refused
                    warn(f"{path}: the filesystem has no file locks ({e.strerror or e}); this run goes on unlocked, "
                         f"so start no second run into {self.out} until it ends")
                    break
                try:  # a run that just ended may have unlinked the file we locked: lock the one at the path
                    same = os.stat(path).st_ino == os.fstat(fd).st_ino
                except OSError:
                    same = False
                if same:
                    held = True
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}".encode(), 0)
                    break
                os.close(fd)
                fd = -1
                fd = _open_lock(path)
            yield
        finally:
            if fd >= 0:
                if held:
                    try:
                        os.unlink(path)
                    except OSError:
                        pass
                os.close(fd)

    def preflight(self, n_frames: int) -> None:
        """UserError before any frame is computed when the outputs cannot be written: the directory cannot
        be created or written, or the disk holds less than a generous estimate of what the run writes."""
        folder = self.out.parent if self.single_file else self.out
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".gbev-write-probe.", dir=folder)
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            raise UserError(f"{folder}: cannot write outputs there ({e.strerror or e})") from None
        need = n_frames * PER_FRAME_BYTES // (1 if self.save_npz else 2)
        free = shutil.disk_usage(folder).free
        if free < need:
            raise UserError(f"{folder}: {free / 2**20:.0f} MiB free, but {n_frames} frames need up to "
                            f"{need / 2**20:.0f} MiB")


UNWRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)


def _open_lock(path: Path) -> int:
    """The lock file's descriptor; -1 where its folder cannot be made or written (no outputs can be
    written there either); a UserError naming the lock where the folder is writable but the lock is not."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return -1  # the preflight names the folder that cannot be made
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
    except OSError as e:
        if e.errno in UNWRITABLE and not _writable(path.parent):
            return -1
        why = "it is a directory" if os.path.isdir(path) else f"cannot open it for writing: {e.strerror or e}"
        raise UserError(f"{path}: cannot take the output's lock ({why}); remove it if no gbev infer is running, "
                        "or give another --out") from None


def _writable(folder: Path) -> bool:
    """Whether a file can be made in `folder` (tried, not guessed from mode bits: root, ACLs, read-only mounts)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".gbev-write-probe.", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(probe)
    return True


def plan_frames(plan: OutputPlan, frame_ids: list[str], record: RunRecord, overwrite: bool,
                inputs: Callable[[int], dict | None] | None = None) -> tuple[list[int], int]:
    """(positions in frame_ids to compute, count skipped as done). Without `overwrite`, outputs made by
    other settings, or from another input, are refused (a UserError naming the first and what differs)
    before anything runs. `inputs(k)`: what frame_ids[k] is made from now (`frames.frame_input`; the
    record of a done frame must name the same scene dir, frame and digest)."""
    if overwrite:
        return list(range(len(frame_ids))), 0
    if plan.kind == "mcap":
        if plan.out.exists():
            raise ParameterError("overwrite", f"{plan.out}: exists (a results bag is written whole by each run); "
                                              "pass {name} to replace it, or write elsewhere", python="overwrite=True")
        return list(range(len(frame_ids))), 0

    def state(k: int) -> tuple[str, str]:
        return plan.state(frame_ids[k], record.for_input(inputs(k)) if inputs is not None else record)

    todo, skipped, differs = [], 0, []
    # decoding existing outputs (~15 ms per mosaic PNG) is most of a rerun's planning: threads (OpenCV and
    # zlib release the GIL) over a root of many scene dirs
    threads = min(8, os.cpu_count() or 1) if len(frame_ids) >= 16 else 1
    states: list[tuple[str, str]] = []
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="gbev-plan") as pool:
        for start in range(0, len(frame_ids), 4096):  # bounded: a fleet has millions of frames
            states += pool.map(state, range(start, min(start + 4096, len(frame_ids))))
    for i, (state, why) in enumerate(states):
        if state == "done":
            skipped += 1
        elif state == "todo":
            todo.append(i)
        else:
            differs.append(why)
    if differs:
        more = f" (and {len(differs) - 1} more frame(s))" if len(differs) > 1 else ""
        raise ParameterError("overwrite", f"{differs[0]}{more}; pass {{name}} to recompute, or write elsewhere",
                             python="overwrite=True")
    return todo, skipped


class FrameTruth:
    """The ground truth a frame's picture draws as its `truth` panel, as `gbev demo` does: the frame
    source's gt/<frame>.npz cropped to the model's grid, or None where the source has none.

    Ground truth that cannot be drawn (unreadable, or on a grid the model's is no exact crop of) leaves
    the panel out with one warning per scene dir: the prediction is still written."""

    def __init__(self, source, grid):
        self.source, self.grid = source, grid
        self._warned: set[str] = set()

    def __call__(self, fr: FrameResult):
        has_gt = getattr(self.source, "has_gt", None)
        if not callable(has_gt) or not has_gt(fr.index):
            return None
        where = self.source.gt_where(fr.index)
        try:
            return crop_gt(self.source.load_gt(fr.index), self.grid, where)["masks"]
        except (UserError, ValueError) as e:
            scene = str(Path(where).parent.parent)
            if scene not in self._warned:
                self._warned.add(scene)
                warn(f"{e}; the pictures of {scene} are drawn without a truth panel")
            return None


def _write(plan: OutputPlan, fr: FrameResult, mosaic: bool, record: RunRecord | None, sinks=(),
           truth: Callable[[FrameResult], object] | None = None) -> FrameResult:
    paths = plan.files(fr.frame_id)
    record = record.for_input(fr.source) if record is not None else None  # what this frame was made from
    png = None
    if paths or any(s.needs_picture for s in sinks):
        png = fr.result.png_bytes(fr.images if mosaic else None, truth(fr) if truth is not None else None,
                                  title=f"frame {fr.frame_id}", record=record)
    if paths:
        _save(paths[0], png)
        if plan.save_npz:
            fr.result.save_npz(paths[1], record=record)
    for sink in sinks:  # one results file each (results.mcap, out.rrd), written frame by frame in order
        sink.write(fr, png)
    return fr


def _save(path: Path, blob: bytes) -> None:
    try:
        atomic_write_bytes(path, blob)
    except OSError as e:
        raise WriteError.of(path, e) from None


def _done(fr: FrameResult) -> Future:
    f: Future = Future()
    f.set_result(fr)
    return f


def write_results(results: Iterable[FrameResult], plan: OutputPlan, mosaic: bool = True,
                  ahead: int = 2, record: RunRecord | None = None, sinks=(),
                  truth: Callable[[FrameResult], object] | None = None) -> Iterator[FrameResult]:
    """Write each good frame's outputs (with `record` inside, for the input each was made from) on a
    writer thread; yield every frame, in order, once its files are written (a write that fails turns the
    frame into a failed one, with the reason). A write that fails for lack of room or on a read-only
    filesystem ends the run there (a WriteError naming the file): no later frame is computed in vain.
    `truth(fr)`: the (4, H, W) ground-truth masks the frame's picture draws as its truth panel, or None
    (`FrameTruth`); loaded on the writer thread too.

    `sinks`: results files that hold every frame (`mcap_results.McapResults`, `rerun_out.RerunRecording`):
    opened first, handed each good frame in order (with its PNG picture when `needs_picture`), renamed
    into place when the run ends, removed when it ends otherwise (an error, an interrupt, a consumer that
    stops early): never a half-written results file."""
    opened = []
    try:
        for sink in sinks:
            sink.open()
            opened.append(sink)
        yield from _write_all(results, plan, mosaic, ahead, record, tuple(sinks), truth)
    except BaseException:
        for sink in opened:
            sink.abort()
        raise
    for sink in opened:
        sink.finish()


def _write_all(results: Iterable[FrameResult], plan: OutputPlan, mosaic: bool, ahead: int,
               record: RunRecord | None, sinks: tuple, truth=None) -> Iterator[FrameResult]:
    written = 0
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="gbev-write") as writer:
        pending: deque[tuple[FrameResult, Future]] = deque()

        def finished(keep: int) -> Iterator[FrameResult]:
            nonlocal written
            while len(pending) > keep:
                fr, fut = pending.popleft()
                try:
                    done = fut.result()
                except WriteError as e:
                    if e.stops:
                        for _, f in pending:
                            f.cancel()
                        raise WriteError(f"{e}; stopped after {written} frame(s) written (the rest not computed; "
                                         "a rerun skips the frames done)", e.errno) from None
                    fr.error, fr.result = str(e), None
                    yield fr
                    continue
                except UserError as e:
                    fr.error, fr.result = str(e), None
                    yield fr
                    continue
                written += done.ok
                yield done

        for fr in results:
            pending.append((fr, writer.submit(_write, plan, fr, mosaic, record, sinks, truth) if fr.ok else _done(fr)))
            yield from finished(ahead)
        yield from finished(0)


@dataclass
class RunSummary:
    """Counts and speed of a batch run: frames done / skipped / failed, wall and compute frames/s."""

    skipped: int = 0
    done: int = 0
    failed: list[str] = field(default_factory=list)
    bad_sources: list[str] = field(default_factory=list)  # scene dirs that could not be opened (skipped)
    notes: list[str] = field(default_factory=list)  # what the frame source says of its input (a bag's skipped sets)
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
        text = (f"{plural(self.done, 'frame')} in {elapsed:.2f} s "
                f"({self.done / elapsed if elapsed > 0 else 0.0:.2f} frames/s)")
        if self.done:
            compute = self.totals.compute / self.done
            text += f"; compute {compute * 1e3:.0f} ms/frame ({1.0 / compute if compute > 0 else 0.0:.2f} frames/s)"
        if self.skipped:
            text += f"; {self.skipped} skipped (outputs exist; {redo})"
        if self.failed:
            text += f"; {len(self.failed)} failed: {', '.join(self.failed)}"
        if self.bad_sources:
            text += f"; {len(self.bad_sources)} scene dir(s) unusable: {', '.join(self.bad_sources)}"
        for note in self.notes:
            text += f"; {note}"
        return text
