"""Test helper: how each pose dropout of a run's event stream ended (docs/ARCHITECTURE.md §4.10)."""

from __future__ import annotations

ENDINGS = ("dropout_recovered", "sight_lost")


def dropout_endings(names: list[str]) -> list[str]:
    """Per ``dropout`` event, the first of ``dropout_recovered`` (the gap was bridged) or ``sight_lost``
    (the gap ran into the blind region, whose logic takes over) after it; ``"open"`` if neither came."""
    out = []
    for i, name in enumerate(names):
        if name == "dropout":
            out.append(next((n for n in names[i + 1:] if n in ENDINGS), "open"))
    return out
