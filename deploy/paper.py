"""Reproductions of the paper's experiments (section 5)."""

from __future__ import annotations

from pathlib import Path

EXPERIMENTS = ("formation", "figure-eight", "obstacles", "recovery", "wind")


def run_experiments(name: str, out: Path, *, seeds: int | None, quiet: bool) -> None:
    raise NotImplementedError(name)
