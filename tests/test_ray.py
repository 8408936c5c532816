"""`gbev infer --ray` on a local Ray instance (2 CPUs, started once for this module): the same bytes as the
local run for every frame of a root of scene dirs, a bad frame reported the same way, reruns that skip what is
done, a killed job that a rerun completes, and a worker that cannot open the model failing in one line."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="gbev infer --ray needs the ray extra (pip install -e '.[ray]'); "
                                        ".ci/run installs it")
pytest.importorskip("ray.data", reason="gbev infer --ray needs Ray Data (the ray extra installs ray[data])")

# Ray Data's own DataContext warns about its deprecated fields when it is first built
pytestmark = pytest.mark.filterwarnings("ignore:.*deprecated.*:DeprecationWarning")

SCENES = (("a", 3), ("b/x", 2), ("b/y", 3))


@pytest.fixture(scope="module")
def ray_address():
    """One local Ray instance for the module; in-process CLI runs join it, subprocesses by its address."""
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def model_dir(exported):
    return exported.model_dir


@pytest.fixture(scope="module")
def root(tmp_path_factory, write_scene):
    """Three scene dirs at two depths, one frame with an undecodable image."""
    root = tmp_path_factory.mktemp("ray-root")
    for rel, n in SCENES:
        write_scene(root / rel, n, ext=".jpg")
    (root / "a" / "CAM_BACK" / "000001.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    return root


def _files(out: Path) -> dict[str, bytes]:
    """Every output file (not temp files, which start with a dot) by relative path, with its bytes."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and not p.name.startswith(".")}


def test_ray_run_equals_the_local_run_byte_for_byte_and_reruns(ray_address, root, model_dir, tmp_path, run_cli):
    base = ["infer", "--scene-dir", root, "--model", model_dir, "--save-npz", "--splat", "numpy"]
    code, local_out, local_err = run_cli(base + ["--out", tmp_path / "local"])
    assert code == 1, local_err
    code, stdout, err = run_cli(base + ["--out", tmp_path / "ray", "--ray", "--ray-workers", "2"])
    assert code == 1, err
    bad = f"frame a/000001: {root / 'a' / 'CAM_BACK' / '000001.jpg'}: not a decodable image (corrupt or unsupported)"
    assert bad in local_err and bad in err
    assert stdout.startswith("7 frames in ") and stdout.rstrip().endswith("; 1 failed: a/000001")
    assert local_out.startswith("7 frames in ") and local_out.rstrip().endswith("; 1 failed: a/000001")
    local, remote = _files(tmp_path / "local"), _files(tmp_path / "ray")
    assert len(local) == 14 and "b/y/000002.png" in local and "a/000001.png" not in local
    assert sorted(remote) == sorted(local)
    for name, data in local.items():  # the same PNG bytes (run record included) and npz bytes
        assert remote[name] == data, name
    assert not [p for p in (tmp_path / "ray").rglob(".*")]  # no temp files left

    code, stdout, err = run_cli(base + ["--out", tmp_path / "ray", "--ray", "--ray-workers", "2"])
    assert code == 1 and stdout.startswith("0 frames in ") and "7 skipped" in stdout and "1 failed: a/000001" in stdout
    assert bad in err
    code, stdout, err = run_cli(base + ["--out", tmp_path / "ray", "--ray", "--no-mosaic"])  # other settings: refused
    assert code == 2 and "made with picture bev+cameras (now bev)" in err and "--overwrite" in err


def test_killed_ray_job_is_completed_by_a_rerun(ray_address, model_dir, tmp_path, run_cli, write_scene):
    root = tmp_path / "root"
    for rel in ("s1", "s2", "s3"):
        write_scene(root / rel, 8)
    out = tmp_path / "out"
    args = ["infer", "--scene-dir", root, "--model", model_dir, "--splat", "numpy", "--out", out, "--ray",
            "--ray-address", ray_address, "--ray-workers", "1"]
    job = subprocess.Popen([sys.executable, "-c", "from gaussianbev.cli.main import main; main()", *map(str, args)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, OMP_NUM_THREADS="1"))
    try:
        deadline = time.monotonic() + 240
        while not any(p.name.endswith(".png") and not p.name.startswith(".") for p in out.rglob("*.png")):
            assert job.poll() is None, job.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "no output within 240 s"
            time.sleep(0.02)
        job.send_signal(signal.SIGKILL)  # the driver dies mid-run; Ray ends its job's actors
    finally:
        job.wait(timeout=60)
    written = len([p for p in out.rglob("*.png") if not p.name.startswith(".")])
    assert 0 < written < 24, f"{written} of 24 frames were written before the kill"

    code, stdout, err = run_cli(args)  # the rerun (in-process, same cluster) computes what is missing
    assert code == 0, err
    done, skipped = int(stdout.split(" frame")[0]), int(stdout.split(" skipped")[0].rsplit("; ", 1)[1])
    assert done + skipped == 24 and skipped >= written  # (an actor ending as the job died may have added one)
    code, _, err = run_cli(["infer", "--scene-dir", root, "--model", model_dir, "--splat", "numpy",
                            "--out", tmp_path / "local"])
    assert code == 0, err
    local = _files(tmp_path / "local")
    assert _files(out) == local and len(local) == 24


def test_a_worker_that_cannot_open_the_model_fails_in_one_line(ray_address, root, model_dir, tmp_path, run_cli):
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime ships CUDA")
    code, stdout, err = run_cli(["infer", "--scene-dir", root / "b", "--model", model_dir, "--out", tmp_path / "o",
                                 "--ray", "--provider", "cuda", "--ray-workers", "1"])
    # Ray's raylet may print its own note about the killed actor (ANSI-coloured, "(raylet) ..."): not ours
    ours = [ln for ln in stdout.splitlines() if "(raylet)" not in ln]
    assert code == 2 and ours == []
    lines = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1 and "Ray worker on " in lines[0]
    assert "execution provider 'cuda' (CUDAExecutionProvider) is not available" in lines[0]


def test_ray_workers_hash_the_inputs_as_the_local_run_does(ray_address, model_dir, tmp_path, run_cli, write_scene):
    """--verify-inputs on Ray: each worker records the hash of its frames' bytes, the same the local run takes
    (a local rerun finds every frame done by them), and the settings reach the workers whole."""
    write_scene(tmp_path / "s", 2, ext=".jpg")
    args = ["infer", "--scene-dir", tmp_path / "s", "--model", model_dir, "--splat", "numpy", "--no-mosaic",
            "--verify-inputs", "--threshold", "0.4"]
    code, stdout, err = run_cli(args + ["--out", tmp_path / "ray", "--ray", "--ray-workers", "1"])
    assert code == 0 and stdout.startswith("2 frames in "), err
    code, stdout, err = run_cli(args + ["--out", tmp_path / "ray", "--threads", "1"])
    assert code == 0 and "2 skipped (outputs exist; inputs matched by their bytes" in stdout, err
    code, _, err = run_cli(args + ["--out", tmp_path / "local", "--threads", "1"])
    assert code == 0, err
    assert _files(tmp_path / "ray") == _files(tmp_path / "local")
