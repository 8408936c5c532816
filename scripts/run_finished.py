"""Exit 0 when a `gbev train` run dir has finished its schedule: metrics.jsonl's last "final" line is at
the schedule's last step (a --stop-after stop also writes a "final" line, at an earlier step). The build
scripts (ablation.sh, build_default_model.sh) skip finished runs and resume the others.

    python scripts/run_finished.py RUN_DIR
"""

from __future__ import annotations

import sys
from pathlib import Path

from gaussianbev.training.run_log import read_run_log


def finished(run: Path) -> bool:
    if not (run / "metrics.jsonl").is_file():
        return False
    try:
        final = read_run_log(run).final
    except ValueError:  # a line cut short: the run was killed while writing it, so it has not finished
        return False
    return bool(final) and final["step"] >= final["total_steps"]


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__.strip().splitlines()[-1].strip())
    sys.exit(0 if finished(Path(sys.argv[1])) else 1)
