"""What the writers leave on disk.

- Modes: a model dir / scene dir and everything in it get what a plain mkdir / open gives under the
  umask (tempfile.mkdtemp's 0700 made an exported model unreadable to the service meant to run it).
- Leftovers: a killed run's hidden staging dir is removed by the next run for the same target when
  its owner is provably gone; a concurrent run's survives, and so does anything undecidable.
- Signals: SIGTERM / SIGINT mid-write remove the staging dir; handlers are restored afterwards.
- Install hints name a command that works from a checkout and from a wheel.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from gaussianbev.runtime import staging
from gaussianbev.runtime.fileio import atomic_write_bytes, file_mode
from gaussianbev.runtime.staging import MARKER, Terminated, remove_stale, staging_dir

REPO = Path(__file__).resolve().parents[1]


@contextmanager
def umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def _modes(root: Path) -> dict[str, int]:
    out = {".": root.stat().st_mode & 0o777}
    for p in root.rglob("*"):
        out[str(p.relative_to(root))] = p.stat().st_mode & 0o777
    return out


def _hidden(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


# --- modes -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_staging_dir_and_its_files_get_umask_modes(tmp_path, mask):
    target = tmp_path / "out"
    with umask(mask):
        with staging_dir(target) as d:
            atomic_write_bytes(d / "atomic.bin", b"x")
            (d / "sub").mkdir()
            (d / "sub" / "plain.txt").write_text("y")
        (target / "later.bin").touch()  # what open() gives now, for comparison
        assert file_mode() == 0o666 & ~mask  # follows the umask as it is now, not at import
    modes = _modes(target)
    assert modes == {".": 0o777 & ~mask, "sub": 0o777 & ~mask, "atomic.bin": 0o666 & ~mask,
                     "sub/plain.txt": 0o666 & ~mask, "later.bin": 0o666 & ~mask}
    assert MARKER not in os.listdir(target)  # the owner marker never reaches the output
    assert _hidden(tmp_path) == []


def test_exported_model_dir_has_umask_modes(tmp_path, tiny_config, random_model):
    for mod in ("torch", "onnx", "onnxscript"):
        pytest.importorskip(mod, reason="exporting needs the train extra (torch, onnx, onnxscript)")
    from gaussianbev.export.onnx_export import export_model

    cfg = tiny_config()
    with umask(0o027):  # neither mkdtemp's 0700 nor the 0644 of a mode computed at import
        report = export_model(random_model(cfg), cfg, tmp_path / "model")
    modes = _modes(report.out_dir)
    assert modes.pop(".") == 0o750
    assert sorted(modes) == ["generator.onnx", "head.onnx", "manifest.json", "model.onnx"]
    assert set(modes.values()) == {0o640}, modes
    assert sorted(os.listdir(tmp_path)) == ["model"]


# --- leftovers of earlier runs ------------------------------------------------------------------------

HOLDER = textwrap.dedent(
    """
    import os, signal, sys, time
    from gaussianbev.runtime.staging import staging_dir

    with staging_dir(sys.argv[1]) as d:
        print(d, flush=True)
        if sys.argv[2] == "die":
            os.kill(os.getpid(), signal.SIGKILL)  # as a killed run: no cleanup at all
        time.sleep(120)
    """
)


def _holder(target: Path, mode: str) -> tuple[subprocess.Popen, Path]:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(target), mode], stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline().strip()
    assert line, f"holder exited with {proc.wait()}"
    return proc, Path(line)


def _fake_staging(parent: Path, name: str, record: dict | None) -> Path:
    d = parent / name
    d.mkdir()
    (d / "calib.json").write_text("{}")
    if record is not None:
        (d / MARKER).write_text(json.dumps(record))
    return d


def test_next_run_removes_a_dead_owners_staging_dir_and_keeps_a_live_ones(tmp_path):
    from gaussianbev.data.synth import SynthParams, generate_scene_dir
    from gaussianbev.runtime.geometry.bev_grid import BevGrid

    target = tmp_path / "scene"
    dead, dead_dir = _holder(target, "die")
    assert dead.wait(timeout=60) == -signal.SIGKILL and dead_dir.is_dir()
    live, live_dir = _holder(target, "hold")
    try:
        me = staging._owner_record("scene", "partial")
        legacy = _fake_staging(tmp_path, ".scene.partial-abc123", None)  # pre-marker versions: undecidable
        elsewhere = _fake_staging(tmp_path, ".scene.partial-host.tmp", dict(me, host="another-host", pid=1))
        reused = _fake_staging(tmp_path, ".scene.partial-reused.tmp",
                               dict(me, start_ticks=(me["start_ticks"] or 0) + 1))
        running = _fake_staging(tmp_path, ".scene.partial-alive.tmp", me)  # this process, alive, same start
        other_target = _fake_staging(tmp_path, ".scene.b.partial-x.tmp", dict(me, target="scene.b", pid=dead.pid))

        params = SynthParams(width=32, height=18, grid=BevGrid(-4.0, 4.0, -4.0, 4.0, 1.0))
        generate_scene_dir(target, 1, params=params)  # the next run of the same target

        assert (target / "calib.json").is_file()
        assert not dead_dir.exists()
        assert live_dir.is_dir() and (live_dir / MARKER).is_file(), "a concurrent run's staging dir was removed"
        assert legacy.is_dir() and elsewhere.is_dir() and running.is_dir() and other_target.is_dir()
        if me["start_ticks"] is not None:  # Linux: a live pid with another start time is a reused pid
            assert not reused.exists()
    finally:
        live.send_signal(signal.SIGTERM)
        rc = live.wait(timeout=60)
    assert rc == 128 + signal.SIGTERM  # Terminated: the holder removed its own dir on the way out
    assert not live_dir.exists()


def test_remove_stale_keeps_what_it_cannot_read(tmp_path):
    me = staging._owner_record("t", "partial")
    gone = dict(me, pid=2**22 + 12345)  # above pid_max's default: no such process
    _fake_staging(tmp_path, ".t.partial-a.tmp", gone)
    _fake_staging(tmp_path, ".t.partial-b.tmp", {"format": "something else"})
    (tmp_path / ".t.partial-c.tmp").mkdir()
    (tmp_path / ".t.partial-c.tmp" / MARKER).write_text("not json")
    (tmp_path / ".t.x.tmp").write_text("a file, as atomic_write_bytes leaves")
    assert [p.name for p in remove_stale(tmp_path / "t")] == [".t.partial-a.tmp"]
    assert _hidden(tmp_path) == [".t.partial-b.tmp", ".t.partial-c.tmp", ".t.x.tmp"]


def test_replacing_an_existing_target_leaves_only_the_new_one(tmp_path):
    target = tmp_path / "m"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with staging_dir(target) as d:
        (d / "new.txt").write_text("new")
    assert os.listdir(tmp_path) == ["m"] and os.listdir(target) == ["new.txt"]


class _FakeNuScenes:
    """The part of NuScenesFrames that convert_to_scene_dirs reads: one scene of two synthetic frames."""

    scene_names = ["scene-0001"]
    image_scale = 0.5  # the re-encoding path: images and ground truth come from load_images / load_gt
    root, version = Path("/nonexistent"), "v1.0-fake"

    def __init__(self, on_load=None):
        from types import SimpleNamespace

        from gaussianbev.data.synth import SynthParams, make_frame
        from gaussianbev.data.synth.generate import calib_for
        from gaussianbev.runtime.geometry.bev_grid import BevGrid

        params = SynthParams(width=32, height=18, grid=BevGrid(-4.0, 4.0, -4.0, 4.0, 1.0))
        self._calib = calib_for(params, 0, 2)
        self._frames = [make_frame(0, i, params)[1:] for i in range(2)]
        self.samples = [SimpleNamespace(cam_calib="same", token=f"tok{i}", index=i) for i in range(2)]
        self.on_load = on_load

    def scene_indices(self, scene):
        return [0, 1]

    def calib(self, i):
        return self._calib

    def load_images(self, i):
        if self.on_load:
            self.on_load(i)
        return self._frames[i][0].images

    def load_gt(self, i):
        return self._frames[i][1]


def test_nuscenes_conversion_cleans_stale_dirs_and_uses_umask_modes(tmp_path):
    from gaussianbev.data.nuscenes.convert import convert_to_scene_dirs

    out = tmp_path / "scenes"
    out.mkdir()
    dead, dead_dir = _holder(out / "scene-0001", "die")
    assert dead.wait(timeout=60) == -signal.SIGKILL and dead_dir.is_dir()
    with umask(0o077):
        convert_to_scene_dirs(_FakeNuScenes(), out)
    assert os.listdir(out) == ["scene-0001"]
    modes = _modes(out / "scene-0001")
    assert {m for name, m in modes.items() if (out / "scene-0001" / name).is_dir()} == {0o700}
    assert {m for name, m in modes.items() if not (out / "scene-0001" / name).is_dir()} == {0o600}


def test_sigterm_mid_nuscenes_conversion_leaves_nothing(tmp_path):
    from gaussianbev.data.nuscenes.convert import convert_to_scene_dirs

    def term(i):
        if i == 1:  # frame 0 is written
            signal.raise_signal(signal.SIGTERM)

    with pytest.raises(Terminated):
        convert_to_scene_dirs(_FakeNuScenes(on_load=term), tmp_path)
    assert os.listdir(tmp_path) == []


# --- signals -------------------------------------------------------------------------------------------


def test_sigterm_mid_synth_leaves_nothing(tmp_path):
    gbev = shutil.which("gbev", path=str(Path(sys.executable).parent)) or shutil.which("gbev")
    out = tmp_path / "D"
    proc = subprocess.Popen([gbev, "synth", "--out", str(out), "--frames", "50"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not any(tmp_path.glob(".D.*/gt/*.npz")):  # mid-write: at least one frame is on disk
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no staging dir appeared"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert os.listdir(tmp_path) == []


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler for the test: a shell starts background jobs (`cmd &`, nohup) with
    SIGINT ignored, which staging_dir rightly leaves ignored (test_an_ignored_signal_stays_ignored)."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@pytest.mark.usefixtures("python_sigint")
def test_sigint_inside_raises_keyboard_interrupt_and_cleans_up(tmp_path):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with staging_dir(tmp_path / "t") as d:
            (d / "f").write_text("x")
            signal.raise_signal(signal.SIGINT)
            time.sleep(5)  # the handler raises before this ends
    assert os.listdir(tmp_path) == []
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_sigterm_inside_raises_terminated_and_cleans_up(tmp_path):
    with pytest.raises(Terminated) as info:
        with staging_dir(tmp_path / "t") as d:
            (d / "f").write_text("x")
            signal.raise_signal(signal.SIGTERM)
            time.sleep(5)
    assert info.value.code == 128 + signal.SIGTERM
    assert os.listdir(tmp_path) == []
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_a_signal_that_code_inside_wraps_still_ends_the_run(tmp_path):
    # torch.onnx.export turns any exception raised inside it (a signal's included) into TorchExportError
    with pytest.raises(Terminated):
        with staging_dir(tmp_path / "t"):
            try:
                signal.raise_signal(signal.SIGTERM)
                time.sleep(5)
            except BaseException as e:
                raise RuntimeError("Failed to export the model with torch.export") from e
    assert os.listdir(tmp_path) == []


def test_an_ignored_signal_stays_ignored(tmp_path):
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as for a background job or nohup
    try:
        with staging_dir(tmp_path / "t") as d:
            signal.raise_signal(signal.SIGINT)
            (d / "f").write_text("x")
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, old)
    assert os.listdir(tmp_path) == ["t"]


@pytest.mark.usefixtures("python_sigint")
def test_a_signal_during_a_held_step_waits_for_the_step():
    done = []
    with staging._Signals() as sig:
        with pytest.raises(KeyboardInterrupt):
            with sig.hold():
                signal.raise_signal(signal.SIGINT)
                time.sleep(0.01)
                done.append(True)  # reached: the rename / removal is not cut in half
    assert done == [True]


@pytest.mark.usefixtures("python_sigint")
def test_a_signal_while_the_staging_dir_is_created_still_removes_it(tmp_path, monkeypatch):
    record = staging._owner_record

    def record_then_signal(*args):
        signal.raise_signal(signal.SIGINT)  # between mkdir and the marker being written
        return record(*args)

    monkeypatch.setattr(staging, "_owner_record", record_then_signal)
    with pytest.raises(KeyboardInterrupt):
        with staging_dir(tmp_path / "t"):
            pytest.fail("the body must not run")
    assert os.listdir(tmp_path) == []


# --- install hints -------------------------------------------------------------------------------------


def test_install_hint_works_from_a_checkout_and_a_wheel():
    from importlib.metadata import version as metadata_version

    from gaussianbev import __version__
    from gaussianbev.data.nuscenes.devkit import INSTALL_HINT as NUSCENES_HINT
    from gaussianbev.export.random_export import INSTALL_HINT
    from gaussianbev.runtime.errors import install_hint

    assert install_hint("train") == (
        "install the train extra: pip install -e '.[train]' from a checkout, "
        f"or pip install 'gaussianbev-{__version__}-py3-none-any.whl[train]' from a wheel"
    )
    assert INSTALL_HINT == install_hint("train")
    assert NUSCENES_HINT.startswith(install_hint("nuscenes"))
    pyproject = (REPO / "pyproject.toml").read_text()
    # the wheel's file name: pyproject reads the version from runtime/version.py, its one source
    assert 'version = { attr = "gaussianbev.runtime.version.__version__" }' in pyproject
    assert metadata_version("gaussianbev") == __version__


def test_no_source_names_the_unresolvable_install_command():
    # cli/ joins this list once its messages use install_hint too
    bad = []
    for folder in ("gaussianbev", "runtime", "export"):
        for f in (REPO / folder).rglob("*.py"):
            for n, line in enumerate(f.read_text().splitlines(), 1):
                if re.search(r"""pip install ['"]gaussianbev\[""", line):
                    bad.append(f"{f.relative_to(REPO)}:{n}")
    assert bad == []
