"""Small wording helpers shared by the runtime's and the CLI's messages."""

from __future__ import annotations


def plural(n: int, word: str, many: str | None = None) -> str:
    """`1 frame`, `2 frames` (`many` for irregular plurals)."""
    return f"{n} {word if n == 1 else (many or word + 's')}"
