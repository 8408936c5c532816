"""`gbev bench`: statistics, the JSON record (every field, consistent numbers), the torch comparison,
--splat-only's bound, user errors, and the saved optimized ONNX Runtime graphs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from gaussianbev.runtime.engine.pipeline import STAGES, Pipeline
from gaussianbev.runtime.errors import UserError, install_hint
from gaussianbev.runtime.evaluation import bench as rb

STAT_FIELDS = set(rb.STAT_KEYS) | {"n"}


@pytest.fixture(scope="module")
def scene(tmp_path_factory, write_scene):
    root = tmp_path_factory.mktemp("scene")
    write_scene(root, 2, ext=".jpg")
    return root


def check_stats(st: dict, n: int) -> None:
    assert set(st) == STAT_FIELDS and st["n"] == n
    assert 0 < st["min"] <= st["p50"] <= st["p90"] <= st["p99"] <= st["max"]
    assert st["min"] <= st["mean"] <= st["max"]


def test_summarize_and_loop():
    st = rb.summarize(np.arange(1, 101) / 1e3)  # 1..100 ms
    assert st["min"] == pytest.approx(1.0) and st["max"] == pytest.approx(100.0)
    assert st["p50"] == pytest.approx(50.5) and st["p90"] == pytest.approx(90.1) and st["p99"] == pytest.approx(99.01)
    assert st["mean"] == pytest.approx(50.5) and st["n"] == 100
    seen = []
    assert rb.Loop(warmup=2, iters=3).run(seen.append) == 3 and seen == [-2, -1, 0, 1, 2]
    assert rb.Loop(warmup=0, iters=None, duration=1e-6).run(lambda i: None) >= 1
    for kw in ({"iters": 3, "duration": 1.0}, {"iters": 0}, {"warmup": -1}, {"iters": None, "duration": 0.0}):
        with pytest.raises(UserError):
            rb.Loop(**kw)


def test_machine_info():
    info = rb.machine_info()
    assert info["cpu"] and info["logical_cores"] >= 1 and 1 <= info["physical_cores"] <= info["logical_cores"]
    assert info["onnxruntime"] and rb.peak_rss_mib() > 10


def test_bench_json_has_every_field(scene, tmp_path, exported, run_cli):
    ex = exported
    out = tmp_path / "bench.json"
    code, text, err = run_cli(["bench", "--model", ex.model_dir, "--scene-dir", scene, "--iters", 3, "--warmup", 1,
                               "--splat", "numpy", "--compare-torch", "--json", out])
    assert code == 0, err
    rep = json.loads(out.read_text())
    assert rep["format"] == rb.JSON_FORMAT and rep["kind"] == "pipeline"
    for key in ("cpu", "logical_cores", "physical_cores", "usable_cores", "load_avg_1_5_15", "onnxruntime", "numpy"):
        assert key in rep["machine"]
    assert set(rep["stages"]) == set(STAGES)
    for st in rep["stages"].values():
        assert set(st) == STAT_FIELDS and st["n"] == 3 and st["min"] >= 0
    for name in ("generator", "splat", "head", "decode", "preprocess"):
        check_stats(rep["stages"][name], 3)
    check_stats(rep["e2e"], 3)
    check_stats(rep["compute"], 3)
    # the stages are disjoint parts of an iteration's wall time
    assert sum(rep["stages"][s]["mean"] for s in STAGES) <= rep["e2e"]["mean"] * 1.001
    assert rep["compute"]["mean"] == pytest.approx(rep["e2e"]["mean"] - rep["stages"]["decode"]["mean"], rel=1e-9)
    assert (rep["fps"] == pytest.approx(1e3 / rep["e2e"]["mean"])
            and rep["fps_p50"] == pytest.approx(1e3 / rep["e2e"]["p50"]))
    assert rep["iterations"] == 3 and rep["peak_rss_mib"] > 10
    m = rep["model"]
    assert m["preset"] == "tiny" and m["weights"] == "checkpoint" and m["input_hw"] == [32, 64]
    assert m["cameras"] == 6 and m["camera_wh"] == [96, 54] and m["gaussians"] == 6 * 4 * 8
    assert m["embed_dim"] == 8 and m["bev_hw"] == [20, 20]
    st = rep["settings"]
    assert st["splat"] == "numpy" and st["providers"] == ["CPUExecutionProvider"] and st["provider"] == "cpu"
    assert st["threads"] >= 1 and st["warmup"] == 1 and st["iters"] == 3 and st["frames"] == 2
    assert isinstance(st["allow_spinning"], bool) and "decode" in st
    assert rep["splat_stats"]["n_input"] == 192 and rep["splat_stats"]["pairs_composited"] > 0
    t = rep["torch"]
    check_stats(t["e2e"], 3)
    assert t["speedup_p50"] == pytest.approx(t["e2e"]["p50"] / rep["e2e"]["p50"])
    assert t["speedup_mean"] == pytest.approx(t["e2e"]["mean"] / rep["e2e"]["mean"])
    assert t["max_abs_diff_probs"] < 1e-3 and t["threads"] == st["threads"]
    assert "speedup" in text and "generator" in text and "peak RSS" in text


def test_bench_preset_says_weights_are_random(scene, tmp_path, monkeypatch, exported, run_cli):
    from gaussianbev.cli import bench_cmd

    ex = exported
    calls = []

    def fake_export(preset, root, console):  # the real one exports in a child process (~30 s for tiny)
        calls.append(preset)
        return ex.ckpt, ex.model_dir

    monkeypatch.setattr(bench_cmd, "_export_random", fake_export)
    out = tmp_path / "b.json"
    code, text, err = run_cli(["bench", "--preset", "tiny", "--scene-dir", scene, "--iters", 1, "--warmup", 0,
                               "--json", out])
    assert code == 0, err
    rep = json.loads(out.read_text())
    assert calls == ["tiny"] and rep["model"]["weights"] == "random" and "torch" not in rep
    assert "RANDOM weights" in text


def test_splat_only_bound(tmp_path, run_cli):
    out = tmp_path / "s.json"
    code, text, err = run_cli(["bench", "--splat-only", "--splat", "numpy", "--iters", 1, "--warmup", 0, "--json", out])
    assert code == 0, err
    rep = json.loads(out.read_text())
    assert rep["kind"] == "splat-only"
    assert rep["workload"] == {"seed": 0, "gaussians": 10_080, "channels": 128, "bev_hw": [200, 200],
                               "resolution_m": 0.5}
    b = rep["backends"]["numpy"]
    assert list(rep["backends"]) == ["numpy"] and b["pairs"] > 100_000
    assert b["bound_ms"] == pytest.approx(2 * b["pairs"] * 128 / (rep["matmul_gflops"] * 1e9) * 1e3)
    assert b["ratio_p50"] == pytest.approx(b["time"]["p50"] / b["bound_ms"]) and b["target_ratio"] == 10.0
    assert b["met"] == (b["ratio_p50"] <= 10.0) and "bound" in text


def test_splat_only_fits_80_columns_and_prints_no_missed_target(tmp_path, run_cli, monkeypatch):
    """At 80 columns the 10-column table was cut to `back…`, `1,29…`, `MISS…`; a ratio above
    its target read like a failure. Now rows of numbers that fit, the targets in the JSON only."""
    import re

    from gaussianbev.cli.bench_print import splat_report_lines

    monkeypatch.setenv("COLUMNS", "80")
    out = tmp_path / "s.json"
    code, text, err = run_cli(["bench", "--splat-only", "--splat", "numpy", "--iters", 1, "--warmup", 0, "--json", out])
    assert code == 0, err
    lines = text.splitlines()
    assert max(map(len, lines)) <= 80 and "…" not in text and "MISS" not in text and "met" not in text.split()
    assert lines[0].startswith("gbev bench --splat-only: M = 10,080, C = 128, BeV 200x200 at 0.5 m, seed 0")
    header = next(ln for ln in lines if ln.startswith("backend"))
    assert header.split() == ["backend", "min", "p50", "p90", "p99", "mean", "p50/bound", "CPU/bound"]
    rep = json.loads(out.read_text())
    b = rep["backends"]["numpy"]
    row = re.fullmatch(r"numpy" + r"\s+([\d.]+)" * 5 + r"\s+([\d.]+)x\s+([\d.]+)x", next(ln for ln in lines
                                                                                      if ln.startswith("numpy")))
    assert row and float(row.group(2)) == round(b["time"]["p50"], 1) and float(row.group(6)) == round(b["ratio_p50"], 1)
    assert f"P = {b['pairs']:,} pairs composited" in text and "target_ratio" in b and "met" in b  # still recorded
    assert lines[-1].startswith("splat-only, ") and "numpy" in lines[-1]
    many = {**rep, "matmul_contended": True, "backends": {n: b for n in ("numpy", "numba", "graph")}}
    assert max(map(len, splat_report_lines(many))) <= 78


@pytest.mark.parametrize("args,message", [
    (["--model", "x", "--preset", "tiny"], "not both"),
    (["--iters", "3", "--duration", "2", "--model", "x"], "not both"),
    (["--splat-only", "--compare-torch"], "--splat-only"),
    (["--splat", "cuda", "--model", "x"], "--splat"),
    (["--preset", "huge"], "--preset"),
])
def test_user_errors(args, message, run_cli):
    code, _, err = run_cli(["bench", *args])
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_compare_torch_needs_the_checkpoint(scene, tmp_path, exported, run_cli):
    model = tmp_path / "elsewhere"
    shutil.copytree(exported.model_dir, model)  # no checkpoint beside this copy
    code, _, err = run_cli(["bench", "--model", model, "--scene-dir", scene, "--compare-torch", "--iters", 1])
    assert code == 2 and "--ckpt" in err


def test_compare_torch_loads_only_a_checkpoint_a_manifest_sha256_covers(scene, tmp_path, exported, run_cli):
    """With 40 bytes of model.pt flipped, --compare-torch loaded it silently and timed torch
    on it (loading a checkpoint unpickles it). Its sha256 is recorded at export (`versions.source.sha256`)."""
    from gaussianbev.runtime.engine.manifest import read_manifest, sha256_file
    from gaussianbev.runtime.errors import ParameterError

    model, ckpt = tmp_path / exported.model_dir.name, tmp_path / exported.ckpt.name
    shutil.copytree(exported.model_dir, model, ignore=shutil.ignore_patterns("*.ort-opt.*"))
    shutil.copy(exported.ckpt, ckpt)
    m = read_manifest(model)
    assert m.versions["source"]["sha256"] == sha256_file(ckpt)
    assert rb.source_checkpoint(model, m) == ckpt
    data = bytearray(ckpt.read_bytes())
    data[len(data) // 2: len(data) // 2 + 40] = bytes(40)
    ckpt.write_bytes(bytes(data))
    with pytest.raises(ParameterError, match=r"sha256 does not match the one in .*manifest.json \(modified or "
                                             r"corrupt\); not loaded; pass ckpt to time torch") as e:
        rb.source_checkpoint(model, m)
    assert e.value.param == "ckpt"
    code, _, err = run_cli(["bench", "--model", model, "--scene-dir", scene, "--compare-torch", "--iters", 1,
                            "--warmup", 0])
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert f"error: {ckpt}: sha256 does not match" in err and "pass --ckpt to time torch" in err
    old = dict(m.versions["source"])
    m.versions["source"].pop("sha256")  # a dir exported before checkpoints were recorded
    with pytest.raises(ParameterError, match="holds no sha256 of it"):
        rb.source_checkpoint(model, m)
    shutil.copy(exported.ckpt, model / ckpt.name)  # inside the dir (as the shipped model.pt): `files` covers it
    ckpt.unlink()
    m.files[ckpt.name] = sha256_file(model / ckpt.name)
    assert rb.source_checkpoint(model, m) == model / ckpt.name
    m.versions["source"] = old
    assert rb.source_checkpoint(model, m) == model / ckpt.name


def test_optimized_graphs_saved_and_reused(tmp_path, monkeypatch, exported, rig):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    model = tmp_path / "model"
    shutil.copytree(exported.model_dir, model, ignore=shutil.ignore_patterns("*.ort-opt.*"))
    before = sorted(p.name for p in model.iterdir())
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 3, 32, 64)).astype(np.float32)
    cams = rig(64, 32, n=2)
    k = np.stack([c.K for c in cams]).astype(np.float32)
    c2e = np.stack([c.cam2ego for c in cams]).astype(np.float32)
    ref = Pipeline(model, save_optimized=False).run_arrays(x, k, c2e).probs
    cache = tmp_path / "cache" / "gaussianbev" / "ort-optimized"
    assert not cache.exists()
    Pipeline(model).run_arrays(x, k, c2e)  # first load writes them to the user cache dir
    saved = {}
    for name in ("generator", "head"):
        (opt,) = cache.glob(f"*/{name}.ort-opt.onnx")
        meta = json.loads(opt.with_suffix(".json").read_text())
        assert meta["size"] == opt.stat().st_size
        saved[name] = opt
    stamp = saved["generator"].stat().st_mtime_ns
    np.testing.assert_array_equal(Pipeline(model).run_arrays(x, k, c2e).probs, ref)  # reused, same numbers
    assert saved["generator"].stat().st_mtime_ns == stamp
    assert sorted(p.name for p in model.iterdir()) == before  # nothing ever written beside the model
    # a damaged saved graph is ignored
    gen = saved["generator"]
    gen.write_bytes(b"\0" * gen.stat().st_size)
    np.testing.assert_array_equal(Pipeline(model).run_arrays(x, k, c2e).probs, ref)


def test_bench_runs_without_torch(scene, tmp_path, exported, run_blocked):
    body = """
        import sys
        from gaussianbev.cli.main import main
        sys.argv = ["gbev", "bench", "--model", sys.argv[1], "--scene-dir", sys.argv[2], "--iters", "1",
                    "--warmup", "0", *sys.argv[3:]]
        try:
            main()
        except SystemExit as e:
            print("CODE", e.code)
        else:
            print("CODE", 0)
        print("LOADED", sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "onnx", "onnxscript")))
        """
    args = (str(exported.model_dir), str(scene))
    proc = run_blocked(body, *args)
    assert "CODE 0" in proc.stdout and "LOADED []" in proc.stdout, proc.stderr
    proc = run_blocked(body, *args, "--compare-torch")
    assert "CODE 2" in proc.stdout and "--compare-torch needs torch: " + install_hint("train") in proc.stderr


def test_compare_torch_times_bf16_autocast_too(scene, tmp_path, exported, run_cli):
    out = tmp_path / "bf16.json"
    code, text, err = run_cli(["bench", "--model", exported.model_dir, "--scene-dir", scene, "--iters", 3,
                               "--warmup", 1, "--splat", "numpy", "--compare-torch", "--torch-bf16", "--json", out])
    assert code == 0, err
    rep = json.loads(out.read_text())
    t, b = rep["torch"], rep["torch_bf16"]
    check_stats(b["e2e"], 3)
    # the float32 fields keep their names; bf16 is a section of its own with the same fields
    assert {"e2e", "speedup_p50", "speedup_mean", "max_abs_diff_probs", "threads"} <= set(t) & set(b)
    assert b["speedup_p50"] == pytest.approx(b["e2e"]["p50"] / rep["e2e"]["p50"])
    assert b["speedup_mean"] == pytest.approx(b["e2e"]["mean"] / rep["e2e"]["mean"])
    assert t["bf16_speedup_p50"] == pytest.approx(t["e2e"]["p50"] / b["e2e"]["p50"])
    assert b["threads"] == t["threads"] == rep["settings"]["threads"] and "bfloat16" in b["autocast"]
    # bfloat16 keeps ~3 significant digits: the probabilities move, but not by much
    assert 0 < b["max_abs_diff_probs"] < 0.2 and b["max_abs_diff_probs_vs_torch"] < 0.2
    assert rep["model"]["precision"] == {"generator": "float32", "head": "float32"}
    assert "torch bf16" in text and "generator float32, head float32" in text
    code, _, err = run_cli(["bench", "--model", exported.model_dir, "--scene-dir", scene, "--iters", 1, "--warmup", 0,
                            "--splat", "numpy", "--compare-torch", "--no-torch-bf16", "--json", out])
    assert code == 0, err
    rep = json.loads(out.read_text())
    assert "torch" in rep and "torch_bf16" not in rep and "bf16_speedup_p50" not in rep["torch"]


@pytest.mark.parametrize("native", [False, True])
def test_torch_bf16_is_timed_by_default_only_where_bfloat16_is_native(scene, tmp_path, exported, run_cli,
                                                                      monkeypatch, native):
    from gaussianbev.runtime import cpu_features

    monkeypatch.setattr(cpu_features, "native_bf16", lambda: native)
    out = tmp_path / "auto.json"
    code, text, err = run_cli(["bench", "--model", exported.model_dir, "--scene-dir", scene, "--iters", 1,
                               "--warmup", 0, "--splat", "numpy", "--compare-torch", "--json", out])
    assert code == 0, err
    rep = json.loads(out.read_text())
    assert "torch" in rep and ("torch_bf16" in rep) == native
    assert ("torch bf16 autocast not timed: bfloat16 is not native on this CPU" in text) == (not native)


def test_bench_prints_the_precision_of_each_graph(scene, tmp_path, exported, run_cli):
    pytest.importorskip("onnx")
    from gaussianbev.export.quantize import quantize_model

    q = quantize_model(exported.model_dir, scene, tmp_path / "head_int8", frames=1, graphs=["head"],
                       splat="numpy").out_dir
    out = tmp_path / "q.json"
    code, text, err = run_cli(["bench", "--model", q, "--scene-dir", scene, "--iters", 1, "--warmup", 0,
                               "--splat", "numpy", "--json", out])
    assert code == 0, err
    assert "generator float32, head int8" in text
    assert json.loads(out.read_text())["model"]["precision"] == {"generator": "float32", "head": "int8"}


def test_bench_engine_openvino_is_recorded(scene, tmp_path, exported, run_cli):
    pytest.importorskip("openvino", reason="the OpenVINO engine is the openvino extra")
    out = tmp_path / "ov.json"
    code, text, err = run_cli(["bench", "--model", exported.model_dir, "--scene-dir", scene, "--iters", 1,
                               "--warmup", 0, "--splat", "numpy", "--engine", "openvino", "--json", out])
    assert code == 0, err
    rep = json.loads(out.read_text())
    assert rep["settings"]["engine"] == "openvino" and rep["settings"]["providers"][0].startswith("OpenVINO")
    assert "engine openvino" in text
    code, _, err = run_cli(["bench", "--model", exported.model_dir, "--engine", "tvm"])
    assert code == 2 and "--engine 'tvm'" in err
