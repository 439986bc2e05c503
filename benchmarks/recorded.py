"""Shared by the benchmark scripts that write pages under benchmarks/results/."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def repo_relative(path) -> str:
    """Recorded pages name repository files by their path in the repository, not this machine's."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except (ValueError, OSError):
        return str(path)
