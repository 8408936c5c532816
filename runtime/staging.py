"""Staging directories: an output dir is written under a hidden sibling name and renamed into place.

    with staging_dir(target) as tmp:
        ...write everything into tmp...
    # now `target` holds exactly what was written; a failed or interrupted run leaves nothing

Used by every writer of a whole directory (`gbev synth`, `gbev export`, `gbev nuscenes-to-scene-dir`),
so they share one answer to "what does a crash leave":

- the dir is created with the umask's mode (a plain mkdir), so the output others deploy is readable
  as any other file the user writes (tempfile.mkdtemp would make it 0700);
- it holds a marker, `.gbev-staging` (pid, host, boot, process start time, target name), locked with
  flock for as long as the dir is in use; a run removes the staging dirs of its own target whose owner
  is provably gone (same host and user, lock free, process dead or its pid reused), never a concurrent
  run's (lock held or process alive) nor one it cannot read the owner of (another host, no marker);
- SIGTERM / SIGINT while it is open remove it before the process ends: the handlers are installed for
  the duration only, chain to the previous ones (SIGINT still raises KeyboardInterrupt) and leave an
  ignored signal ignored; the few steps that must not be cut in half (creating the dir and its marker,
  the renames, the removal) hold a signal back until they are done, and a signal that code inside
  catches and turns into another error (torch.onnx.export does) still ends the run as the signal;
- an existing target (overwrite / --force) is moved aside into a marked `.old` sibling, the new dir
  renamed in, the old one removed: the target is never missing for more than two renames, and put
  back when the second fails.

Marker-less hidden dirs (left by versions before this module) are not touched: whose they are cannot
be decided.

A base module of the runtime (standard library and `errors` only) although no runtime part uses it: its
writers live in three wings (the data writers of gaussianbev/data, export/, cli/), and the runtime is
the one wing all of them may import.
"""

from __future__ import annotations

import errno
import json
import os
import secrets
import shutil
import signal
import socket
import stat
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import WriteError

try:
    import fcntl
except ImportError:  # Windows: no flock, and no safe "is that pid alive" (os.kill terminates there)
    fcntl = None

MARKER = ".gbev-staging"
MARKER_FORMAT = "gaussianbev-staging/1"


class Terminated(SystemExit):
    """SIGTERM arrived while a staging dir was open.

    Raised in the main thread so every `with` and `finally` above unwinds (worker pools, progress
    bars, the staging dir itself); as a SystemExit it ends the program with status 128 + signal.
    """

    def __init__(self, signum: int):
        super().__init__(128 + signum)
        self.signum = signum


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _start_ticks(pid: int) -> int | None:
    """Start time of `pid` (clock ticks since boot, /proc/PID/stat field 22): tells a reused pid apart."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
        return int(text[text.rindex(")") + 2:].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, someone else's
    return True


def _owner_record(target_name: str, kind: str) -> dict:
    pid = os.getpid()
    return {"format": MARKER_FORMAT, "target": target_name, "kind": kind, "pid": pid, "host": socket.gethostname(),
            "boot_id": _boot_id(), "start_ticks": _start_ticks(pid), "created": time.time()}


def _owner_gone(rec: dict, target_name: str) -> bool:
    """True only when the record proves its process is gone (the lock being free was checked first)."""
    if rec.get("format") != MARKER_FORMAT or rec.get("target") != target_name:
        return False
    if rec.get("host") != socket.gethostname() or not isinstance(rec.get("pid"), int):
        return False  # another machine's pids and locks are not ours to judge
    boot = _boot_id()
    if boot is not None and rec.get("boot_id") is not None and rec["boot_id"] != boot:
        return True  # this host rebooted since: every process of that boot is gone
    if not _pid_alive(rec["pid"]):
        return True
    now, then = _start_ticks(rec["pid"]), rec.get("start_ticks")
    return now is not None and then is not None and now != then  # alive pid, but another process


class _Owner:
    """A created, marked and locked staging (or aside) dir; the lock lives as long as `fd` is open."""

    def __init__(self, path: Path, fd: int):
        self.path, self.fd = path, fd

    @classmethod
    def create(cls, parent: Path, target_name: str, kind: str) -> _Owner:
        for _ in range(100):
            path = parent / f".{target_name}.{kind}-{secrets.token_hex(4)}.tmp"
            try:
                os.mkdir(path, 0o777)  # the umask applies, as for a plain mkdir
                break
            except FileExistsError:
                continue
        else:
            raise FileExistsError(f"{parent}: no unused staging name for {target_name}")
        fd = -1
        try:
            fd = os.open(path / MARKER, os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    pass  # a filesystem without locks: the pid in the marker still protects the dir
            # written after the lock is held: a marker a cleaner can parse is a locked one
            os.write(fd, json.dumps(_owner_record(target_name, kind)).encode())
        except BaseException:
            if fd >= 0:
                os.close(fd)
            shutil.rmtree(path, ignore_errors=True)
            raise
        return cls(path, fd)

    def unmark(self) -> None:
        """Drop the marker file (the output must not contain it); the lock stays until close()."""
        try:
            os.unlink(self.path / MARKER)
        except FileNotFoundError:
            pass

    def remove(self) -> None:
        """Contents first, the marker last: a run killed half-way still leaves a dir marked as its own."""
        if not self.path.exists():
            return
        for entry in os.scandir(self.path):
            if entry.name == MARKER:
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                try:
                    os.unlink(entry.path)
                except OSError:
                    pass
        self.unmark()
        try:
            os.rmdir(self.path)
        except OSError:
            pass

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def remove_stale(target: str | os.PathLike) -> list[Path]:
    """Remove the staging dirs of `target` whose owner is provably gone; returns the ones removed."""
    target = Path(target)
    removed: list[Path] = []
    if fcntl is None:
        return removed
    prefix = f".{target.name}."
    try:
        entries = [e for e in os.scandir(target.parent) if e.name.startswith(prefix)]
    except OSError:
        return removed
    for entry in entries:
        if not entry.is_dir(follow_symlinks=False):
            continue
        marker = os.path.join(entry.path, MARKER)
        try:
            fd = os.open(marker, os.O_RDWR | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            continue  # no marker (or not ours to open): undecidable, kept
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_uid != os.geteuid():
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue  # its owner is running
            except OSError:
                pass  # no locks on this filesystem: decide by the record alone
            try:
                rec = json.loads(os.pread(fd, 1 << 16, 0) or b"null")
            except (OSError, ValueError):
                continue
            if isinstance(rec, dict) and _owner_gone(rec, target.name):
                _Owner(Path(entry.path), -1).remove()  # holding its lock: no second cleaner races us
                removed.append(Path(entry.path))
        finally:
            os.close(fd)
    return removed


class _Signals:
    """SIGINT / SIGTERM handlers for the duration of a write; `hold()` defers a signal over a step."""

    SIGNALS = tuple(s for s in (getattr(signal, "SIGINT", None), getattr(signal, "SIGTERM", None)) if s is not None)

    def __init__(self) -> None:
        self.previous: dict[int, object] = {}
        self.holding = 0
        self.pending: tuple[int, object] | None = None
        self.received: int | None = None  # a signal we turned into KeyboardInterrupt / Terminated

    def __enter__(self) -> _Signals:
        if threading.current_thread() is not threading.main_thread():
            return self  # only the main thread may set handlers (and Python runs them there)
        for signum in self.SIGNALS:
            prev = signal.getsignal(signum)
            if prev in (signal.SIG_IGN, None):
                continue  # ignored (nohup, a background job) or set outside Python: leave it so
            self.previous[signum] = prev
            signal.signal(signum, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for signum, prev in self.previous.items():
            signal.signal(signum, prev)
        self.previous.clear()

    def _handler(self, signum, frame) -> None:
        if self.holding:
            self.pending = self.pending or (signum, frame)
            return
        self._deliver(signum, frame)

    def _deliver(self, signum, frame) -> None:
        prev = self.previous.get(signum, signal.SIG_DFL)
        if callable(prev) and prev is not signal.default_int_handler:
            prev(signum, frame)  # someone else's handler: theirs to decide
            return
        self.received = signum
        raise self.interrupt()

    def interrupt(self) -> BaseException:
        """The exception the received signal stands for (SIGINT: KeyboardInterrupt, as Python's own)."""
        return KeyboardInterrupt() if self.received == getattr(signal, "SIGINT", None) else Terminated(self.received)

    @contextmanager
    def hold(self) -> Iterator[None]:
        """Defer SIGINT / SIGTERM over the block, then act on one that came (even if the block failed)."""
        self.holding += 1
        try:
            yield
        finally:
            self.holding -= 1
            if not self.holding and self.pending is not None:
                signum, frame = self.pending
                self.pending = None
                self._deliver(signum, frame)


def _swap_in(new: Path, target: Path) -> None:
    """Rename `new` onto `target`; an existing target goes aside first (a marked .old dir), then away."""
    if not os.path.lexists(target):
        os.replace(new, target)
        return
    aside = _Owner.create(target.parent, target.name, "old")
    try:
        os.replace(target, aside.path / target.name)
        try:
            os.replace(new, target)
        except BaseException:
            os.replace(aside.path / target.name, target)  # put the old one back
            raise
    finally:
        aside.remove()  # the replaced target, or nothing when it was put back
        aside.close()


def preflight(target: str | os.PathLike, need_bytes: int = 0, what: str = "the output") -> None:
    """Before any work: a one-line WriteError when the directory `target` cannot be written beside its
    parent (a file in the way, a read-only or full filesystem), or the parent's filesystem holds less
    than `need_bytes` (a generous estimate of what the writer will write)."""
    target = Path(target)
    if os.path.lexists(target) and not target.is_dir():
        raise WriteError(f"{target}: exists and is not a directory (give a directory path for {what})")
    parent = target.parent
    above = parent
    while not os.path.lexists(above) and above != above.parent:
        above = above.parent
    if not above.is_dir():
        raise WriteError(f"{above}: is a file, not a directory (cannot hold {what} {target})", errno.ENOTDIR)
    made = [parent, *parent.parents][:len(parent.parts) - len(above.parts)]  # the folders mkdir creates
    try:
        _preflight_write(target, parent, need_bytes, what)
    except BaseException:
        for d in made:  # a refused run leaves no empty folders behind
            try:
                os.rmdir(d)
            except OSError:
                break
        raise


def _preflight_write(target: Path, parent: Path, need_bytes: int, what: str) -> None:
    try:
        parent.mkdir(parents=True, exist_ok=True)
        probe = parent / f".{target.name}.probe-{secrets.token_hex(4)}.tmp"
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o600)
        try:
            os.write(fd, b"x")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise WriteError(f"{parent}: cannot write {what} there ({e.strerror or e})", e.errno) from None
    try:
        free = shutil.disk_usage(parent).free
    except OSError:
        return
    if free < need_bytes:
        raise WriteError(f"{parent}: {free / 2**20:.0f} MiB free, but {what} needs up to "
                         f"{need_bytes / 2**20:.0f} MiB", errno.ENOSPC)


def _write_failure(e: BaseException, target: Path, owner: _Owner | None) -> WriteError | None:
    """The one-line error of an OSError met writing the staging dir of `target` (no room, a read-only
    filesystem, ...), or None for any other error (raised as it is)."""
    if isinstance(e, WriteError) or not isinstance(e, OSError):
        return None
    inside = owner is not None and str(e.filename or "").startswith(str(owner.path))
    if e.errno in WriteError.STOP_ERRNOS or (inside and e.errno in (errno.EACCES, errno.EPERM)):
        return WriteError(f"{target}: cannot write it ({e.strerror or e}); nothing was left there", e.errno)
    return None


@contextmanager
def staging_dir(target: str | os.PathLike) -> Iterator[Path]:
    """A fresh hidden dir beside `target`, renamed onto it when the block succeeds, removed otherwise.

    Checking whether `target` may be replaced is the caller's: an existing one is replaced. An OSError
    for lack of room or a read-only filesystem (creating the dir, or inside the block) comes out as one
    `WriteError` line naming `target`, after the staging dir is removed.
    """
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise WriteError(f"{target.parent}: cannot write there ({e.strerror or e})", e.errno) from None
    remove_stale(target)
    with _Signals() as signals:
        owner = None
        try:
            with signals.hold():  # a signal here lands after `owner` is set, so the dir is removed
                try:
                    owner = _Owner.create(target.parent, target.name, "partial")
                except OSError as e:
                    raise WriteError(f"{target.parent}: cannot write there ({e.strerror or e})", e.errno) from None
            yield owner.path
            with signals.hold():
                owner.unmark()
                _swap_in(owner.path, target)
        except BaseException as e:
            if owner is not None:
                with signals.hold():
                    owner.remove()
            if signals.received is not None and not isinstance(e, (KeyboardInterrupt, SystemExit)):
                # code under the block caught our exception and raised another (torch.onnx.export wraps
                # anything, even an import cut short, in TorchExportError): the signal is still the cause
                raise signals.interrupt() from e
            failure = _write_failure(e, target, owner)
            if failure is not None:
                raise failure from None
            raise
        finally:
            if owner is not None:
                owner.close()
