"""The deployment runtime runs where torch cannot be imported; `gbev export` says what to install."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import cv2

from exported_model import exported, write_scene

# Installed first in the child: any `import torch` (or onnx / onnxscript, export-only tools) raises.
BLOCK = textwrap.dedent(
    """
    import sys, importlib.abc

    class _Block(importlib.abc.MetaPathFinder):
        BLOCKED = ("torch", "onnx", "onnxscript", "torchvision")

        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in self.BLOCKED:
                raise ImportError(f"No module named {name!r} (blocked by test_torch_free)", name=name)
            return None

    sys.meta_path.insert(0, _Block())
    """
)


def run_blocked(body: str, *argv: str) -> subprocess.CompletedProcess:
    code = BLOCK + textwrap.dedent(body)
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=300, check=False)


def test_infer_runs_without_torch(tmp_path):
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
        str(scene), str(out), str(exported().model_dir),
    )
    assert proc.returncode == 0, proc.stderr
    assert "LOADED [] CODE 0" in proc.stdout and "TORCH_BLOCKED" in proc.stdout, proc.stdout + proc.stderr
    assert cv2.imread(str(out / "000001.png")) is not None and (out / "000000.npz").is_file()


def test_cli_help_does_not_import_torch():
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


def test_export_without_torch_says_what_to_install(tmp_path):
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
    assert proc.stderr.strip() == "error: gbev export needs torch: pip install 'gaussianbev[train]'"
