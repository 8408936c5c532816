"""The deployment runtime runs where torch cannot be imported; `gbev export` says what to install."""

from __future__ import annotations

import cv2

from gaussianbev.runtime.errors import install_hint


def test_infer_runs_without_torch(tmp_path, exported, write_scene, run_blocked):
    scene = tmp_path / "scene"
    write_scene(scene, 2)
    out = tmp_path / "out"
    proc = run_blocked(
        """
        import sys
        from gaussianbev.cli.main import main
        sys.argv = ["gbev", "infer", "--scene-dir", sys.argv[1], "--out", sys.argv[2], "--model", sys.argv[3],
                    "--save-npz"]  # default --splat auto: the numba splatter where installed
        try:
            main()
        except SystemExit as e:
            code = e.code
        else:
            code = 0
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "onnx", "onnxscript"))
        print("LOADED", loaded, "CODE", code)
        try:
            import torch
        except ImportError:
            print("TORCH_BLOCKED")
        """,
        str(scene), str(out), str(exported.model_dir),
    )
    assert proc.returncode == 0, proc.stderr
    assert "LOADED [] CODE 0" in proc.stdout and "TORCH_BLOCKED" in proc.stdout, proc.stdout + proc.stderr
    assert cv2.imread(str(out / "000001.png")) is not None and (out / "000000.npz").is_file()


def test_cli_help_does_not_import_torch(run_blocked):
    proc = run_blocked(
        """
        import sys
        from gaussianbev.cli.main import app
        from typer.testing import CliRunner
        r = CliRunner().invoke(app, ["--help"])
        print("RC", r.exit_code, "infer" in r.output, "export" in r.output)
        """
    )
    assert proc.returncode == 0, proc.stderr
    assert "RC 0 True True" in proc.stdout


def test_export_without_torch_says_what_to_install(tmp_path, run_blocked):
    proc = run_blocked(
        """
        import sys
        from gaussianbev.cli.main import main
        sys.argv = ["gbev", "export", "--ckpt", sys.argv[1]]
        main()
        """,
        str(tmp_path / "model.pt"),
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: gbev export needs torch: " + install_hint("train")


def test_listed_model_onnx_runs_without_onnx_and_composing_says_what_to_install(tmp_path, exported, write_scene,
                                                                                run_blocked, monkeypatch):
    """A dir that lists model.onnx runs --splat graph with onnxruntime alone; composing one (the shipped
    models) needs the onnx package and says so in one line."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # nothing composed yet
    scene = tmp_path / "scene"
    write_scene(scene, 1)
    proc = run_blocked(
        """
        import sys
        from gaussianbev.cli.main import main

        scene, out, model, out2 = sys.argv[1:5]

        def gbev(*args):
            sys.argv = ["gbev", *args]
            try:
                main()
            except SystemExit as e:
                return e.code
            return 0

        ok = gbev("infer", "--scene-dir", scene, "--out", out, "--model", model, "--splat", "graph")
        hint = gbev("infer", "--scene-dir", scene, "--out", out2, "--splat", "graph")
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "onnx", "onnxscript"))
        print("CODES", ok, hint, "LOADED", loaded)
        """,
        str(scene), str(tmp_path / "out"), str(exported.model_dir), str(tmp_path / "out2"),
    )
    assert "CODES 0 2 LOADED []" in proc.stdout, proc.stdout + proc.stderr
    assert ("building the single-graph model needs the onnx package: " + install_hint("graph")) in proc.stderr
    assert (tmp_path / "out" / "000000.png").is_file() and not (tmp_path / "out2").exists()
