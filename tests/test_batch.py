"""`runtime.outputs.batch`: the batch run as a library object gives what `gbev infer` gives (the same files,
skip-done, the summary), and refuses what it refuses."""

from __future__ import annotations

import pytest

from gaussianbev.runtime import BatchRun, ParameterError, RayOptions, UserError, run_batch
from gaussianbev.runtime.engine.options import default_model_dir

pytestmark = pytest.mark.skipif(default_model_dir() is None, reason="uses the shipped default model")
OPTIONS = {"splat": "numpy", "threads": 1, "save_npz": True}


@pytest.fixture(scope="module")
def scene(tmp_path_factory, write_scene):
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, 3)
    return root


def files(folder) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_library_run_writes_what_gbev_infer_writes_and_skips_it_after(scene, tmp_path, run_cli):
    seen = []
    summary = run_batch(scene, tmp_path / "lib", on_frame=seen.append, **OPTIONS)
    assert (summary.done, summary.skipped, summary.failed, summary.bad_sources) == (3, 0, [], [])
    assert [fr.frame_id for fr in seen] == ["000000", "000001", "000002"] and all(fr.ok for fr in seen)
    code, stdout, err = run_cli(["infer", "--scene-dir", scene, "--out", tmp_path / "cli", "--splat", "numpy",
                                 "--threads", "1", "--save-npz"])
    assert code == 0, err
    lib = files(tmp_path / "lib")
    assert sorted(lib) == [f"{f}.{ext}" for f in ("000000", "000001", "000002") for ext in ("npz", "png")]
    assert lib == files(tmp_path / "cli")  # byte for byte, the run record inside included

    with BatchRun(scene, tmp_path / "lib", **OPTIONS) as run:  # a rerun: every frame is done
        assert run.todo == [] and run.summary.skipped == 3
        assert list(run) == []
    assert (run.summary.done, run.summary.skipped) == (0, 3) and "3 skipped" in run.summary.line()
    assert files(tmp_path / "lib") == lib


def test_failed_frames_are_counted_and_the_run_goes_on(tmp_path, write_scene):
    write_scene(tmp_path / "s", 3)
    bad = next((tmp_path / "s").glob("*/000001.png"))
    bad.write_bytes(b"not a png")
    with BatchRun(tmp_path / "s", tmp_path / "out", frame_range="0:3", **OPTIONS) as run:
        assert run.todo == [0, 1, 2]
        results = list(run)
    assert [fr.ok for fr in results] == [True, False, True] and "not a decodable image" in results[1].error
    assert (run.summary.done, run.summary.failed) == (2, ["000001"])
    assert sorted(p.name for p in (tmp_path / "out").glob("*.png")) == ["000000.png", "000002.png"]


def test_the_run_holds_the_output_lock_and_plans_only_inside_with(scene, tmp_path):
    run = BatchRun(scene, tmp_path / "out", frame_range="0:1", **OPTIONS)
    assert run.todo is None and not (tmp_path / "out").exists()  # opening writes nothing
    with pytest.raises(RuntimeError, match="inside `with run:`"):
        next(iter(run))
    with run:
        with pytest.raises(UserError, match="another gbev infer is writing there"):
            with BatchRun(scene, tmp_path / "out", frame_range="0:1", **OPTIONS):
                pass
    with BatchRun(scene, tmp_path / "out", frame_range="0:1", **OPTIONS) as again:  # released: a second run may start
        assert again.todo == [0]


def test_option_errors_name_the_python_parameter(scene, tmp_path):
    with pytest.raises(ParameterError, match=r"^threads sets the local run's threads"):
        BatchRun(scene, tmp_path / "out", threads=2, ray=RayOptions())
    with pytest.raises(ParameterError, match=r"^workers must be >= 1, got 0"):
        RayOptions(workers=0)
    with pytest.raises(ParameterError, match=r"^splat 'cuda': choose from"):
        BatchRun(scene, tmp_path / "out", splat="cuda")
    assert not (tmp_path / "out").exists()


def test_ray_branch_hands_the_planned_frames_over_and_reports_failures_in_frame_order(tmp_path, write_scene,
                                                                                      monkeypatch):
    """Without the ray extra: the run's Ray branch with `ray_infer`'s two entry points stubbed (tests/test_ray.py
    runs the real one where Ray is installed)."""
    from gaussianbev.runtime.engine.result import FrameResult, Timings
    from gaussianbev.runtime.outputs import ray_infer

    write_scene(tmp_path / "s", 3)
    calls, stopped = [], []

    def results(src, todo, model_dir, plan, record, settings, where):
        calls.append((list(todo), where.address, where.workers, where.threads_per_worker, record.splat,
                      settings.save_npz))
        rows = [FrameResult(k, src.frame_ids[i], error="bad" if k != 1 else None, timings=Timings())
                for k, i in enumerate(todo)]
        return iter(rows[::-1]), lambda: stopped.append(True)  # completion order, not frame order

    monkeypatch.setattr(ray_infer, "import_ray", lambda: None)
    monkeypatch.setattr(ray_infer, "results", results)
    opts = {"splat": "numpy", "save_npz": True, "ray": RayOptions("HEAD:6379", 2, 3)}
    with BatchRun(tmp_path / "s", tmp_path / "out", **opts) as run:
        assert run.pipeline is None  # the driver only plans: no sessions
        assert [fr.frame_id for fr in run] == ["000002", "000001", "000000"]
    assert calls == [([0, 1, 2], "HEAD:6379", 2, 3, "numpy", True)] and stopped == [True]
    assert (run.summary.done, run.summary.failed) == (1, ["000000", "000002"])
