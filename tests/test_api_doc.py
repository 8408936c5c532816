"""docs/api.md's examples run as written (torch blocked), so the documented API cannot rot."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from gaussianbev.runtime.engine.options import default_model_dir

DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"
pytestmark = pytest.mark.skipif(default_model_dir() is None, reason="the examples use the shipped default model")


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


def test_api_examples_run_without_torch(tmp_path, run_blocked):
    blocks = python_blocks()
    assert len(blocks) >= 3
    # the first block shows two forms of open(); the later blocks are the runnable example
    body = "import os\nos.chdir(__import__('sys').argv[1])\n" + "\n".join(blocks[1:])
    proc = run_blocked(body, str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    again = run_blocked(body, str(tmp_path))  # safe to rerun where it ran before
    assert again.returncode == 0, again.stderr
    out = proc.stdout
    assert re.search(r"BeV \(4, 100, 100\) on 0.5 m cells; \d+ drivable cells", out), out
    for fid in ("000000", "000001", "000002"):
        assert re.search(rf"^{fid} \{{'decode': \d+, 'preprocess': \d+, 'generator': \d+", out, re.M), out
        assert (tmp_path / "out" / f"{fid}.png").is_file()
    ious = re.search(r"\{'vehicle': .*'drivable_area': ([0-9.]+)", out)
    assert ious and float(ious.group(1)) > 40.0, out  # the default model sees the road
    with np.load(tmp_path / "first.npz") as z:
        assert z["probs"].shape == (4, 100, 100) and set(z.files) == {"probs", "masks", "center", "offset", "grid"}


def test_library_errors_name_the_python_parameter(tmp_path, run_cli):
    """A library user reads `overwrite=True`, the CLI user `--overwrite`."""
    from gaussianbev.data.synth import generate_scene_dir
    from gaussianbev.runtime.errors import ParameterError

    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "x.txt").write_text("mine")
    with pytest.raises(ParameterError) as e:
        generate_scene_dir(tmp_path / "frames", frames=1)
    assert "pass overwrite=True to replace it" in str(e.value) and "--" not in str(e.value)
    with pytest.raises(ParameterError, match=r"^frames must be at least 1"):
        generate_scene_dir(tmp_path / "other", frames=0)
    code, _, err = run_cli(["synth", "--out", tmp_path / "frames", "--frames", "1"])
    assert code == 2 and "pass --overwrite to replace it" in err and "overwrite=True" not in err
