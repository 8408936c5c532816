"""`gbev synth`: write procedurally generated scene dirs (filled in by the synthetic-world work)."""

import typer


def register(app: typer.Typer) -> None:
    pass
