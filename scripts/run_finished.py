"""Exit 0 when a `gbev train` run dir has finished its schedule: metrics.jsonl's last "final" line is at
the schedule's last step (a --stop-after stop also writes a "final" line, at an earlier step). The build
scripts (ablation.sh, build_default_model.sh) skip finished runs and resume the others.

    python scripts/run_finished.py RUN_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def finished(run: Path) -> bool:
    log = run / "metrics.jsonl"
    if not log.is_file():
        return False
    finals = [json.loads(line)["final"] for line in log.read_text().splitlines() if '"final"' in line]
    return bool(finals) and finals[-1]["step"] >= finals[-1]["total_steps"]


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__.strip().splitlines()[-1].strip())
    sys.exit(0 if finished(Path(sys.argv[1])) else 1)
