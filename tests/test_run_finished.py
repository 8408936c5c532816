"""scripts/run_finished.py reads metrics.jsonl through the training's run_log: a log whose last line a
killed run cut short is an unfinished run (resume it), said without a traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "run_finished.py"


def _run(tmp_path: Path, text: str) -> subprocess.CompletedProcess:
    (tmp_path / "metrics.jsonl").write_text(text)
    return subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)


def test_a_line_cut_short_is_an_unfinished_run(tmp_path):
    done = json.dumps({"final": {"step": 4000, "total_steps": 4000}}) + "\n"
    assert _run(tmp_path, '{"step": 20, "sec_per_step": 1.5}\n' + done).returncode == 0
    cut = _run(tmp_path, '{"step": 20, "sec_per_step": 1.5}\n{"final": {"step": 40')
    assert (cut.returncode, cut.stderr) == (1, "")
