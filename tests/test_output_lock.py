"""An output lock that cannot be taken (OUT/.gbev-infer.lock a directory, a dangling link, a file this user
cannot open) refuses the run in one line naming it, with nothing written: two runs would otherwise both
go on unlocked and mix their frames in one output."""

from __future__ import annotations

import errno
import os

import pytest

from gaussianbev.runtime.errors import UserError
from gaussianbev.runtime.outputs.files import LOCK_NAME, OutputPlan


@pytest.fixture(scope="module")
def scene(tmp_path_factory, write_scene):
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, 2, n_cams=2)
    return root


def _infer(scene, out, model_dir, *extra):
    return ["infer", "--scene-dir", scene, "--out", out, "--model", model_dir, "--splat", "numpy", "--threads", "1",
            *extra]


def _listing(folder):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def test_a_lock_that_is_a_directory_refuses_both_runs(scene, exported, tmp_path, run_cli):
    out = tmp_path / "out"
    (out / LOCK_NAME).mkdir(parents=True)
    want = (f"error: {out / LOCK_NAME}: cannot take the output's lock (it is a directory); remove it if no gbev "
            "infer is running, or give another --out")
    for threshold in ("0.5", "0.3"):  # the two runs that both wrote into one dir
        code, stdout, err = run_cli(_infer(scene, out, exported.model_dir, "--threshold", threshold))
        assert (code, stdout, err.strip()) == (2, "", want)
    assert _listing(out) == [LOCK_NAME]  # nothing written
    (out / LOCK_NAME).rmdir()
    code, stdout, err = run_cli(_infer(scene, out, exported.model_dir))
    assert code == 0 and stdout.startswith("2 frames in "), err
    assert _listing(out) == ["000000.png", "000001.png"]  # and the lock removed when the run ended


def test_a_dangling_lock_link_refuses_the_run_beside_a_png(scene, exported, tmp_path, run_cli):
    lock = tmp_path / f".one.png{LOCK_NAME}"
    os.symlink(tmp_path / "gone" / "lock", lock)
    code, stdout, err = run_cli(_infer(scene, tmp_path / "one.png", exported.model_dir, "--frame-range", "0"))
    assert code == 2 and stdout == "" and len(err.strip().splitlines()) == 1
    assert err.startswith(f"error: {lock}: cannot take the output's lock (cannot open it for writing: No such file")
    assert not (tmp_path / "one.png").exists()


def test_a_lock_file_this_user_cannot_open_refuses(tmp_path, monkeypatch):
    """EACCES on the lock in a folder this user can write (a lock left by another user): refused. Where the
    folder itself cannot be written, nobody writes outputs there: the run goes on (a rerun that skips)."""
    plan = OutputPlan(tmp_path / "out", ["000000"])
    real_open = os.open

    def no_access(path, flags, *args, **kwargs):
        if os.fspath(path) == os.fspath(plan.lock_path):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fspath(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", no_access)
    with pytest.raises(UserError, match=r"lock \(cannot open it for writing: Permission denied\); remove it"):
        with plan.lock():
            pytest.fail("the run went on without its lock")
    from gaussianbev.runtime.outputs import files

    monkeypatch.setattr(files, "_writable", lambda folder: False)  # a read-only output dir
    with plan.lock():
        pass


def test_a_filesystem_without_locks_runs_unlocked_with_one_warning(tmp_path, monkeypatch):
    import warnings

    from gaussianbev.runtime.errors import GbevWarning
    from gaussianbev.runtime.outputs import files

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, os.strerror(errno.ENOLCK))

    monkeypatch.setattr(files.fcntl, "flock", no_locks)
    plan = OutputPlan(tmp_path / "out", ["000000"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with plan.lock():
            pass
    lines = [str(w.message) for w in caught if issubclass(w.category, GbevWarning)]
    assert lines == [f"{plan.lock_path}: the filesystem has no file locks (No locks available); this run goes on "
                     f"unlocked, so start no second run into {tmp_path / 'out'} until it ends"]
