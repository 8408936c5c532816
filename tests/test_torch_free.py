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
