"""Running `gbev` in-process through its console entry point, as a user's shell would."""

from __future__ import annotations

import sys


def run_cli(args: list, capsys) -> tuple[int, str, str]:
    """`gbev ARGS` through `cli.main.main` (UserError -> exit 2); returns (exit code, stdout, stderr)."""
    from gaussianbev.cli.main import main

    old = sys.argv
    sys.argv = ["gbev", *map(str, args)]
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old
    out, err = capsys.readouterr()
    return code, out, err
