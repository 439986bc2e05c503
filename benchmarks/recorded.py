"""Shared by the benchmark scripts that write pages under benchmarks/results/."""
from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def repo_relative(path) -> str:
    """Recorded pages name repository files by their path in the repository, not this machine's."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except (ValueError, OSError):
        return str(path)


def bytecode_env(env=None) -> dict:
    """``env`` (default: this process's) for fresh child processes that may write bytecode: under a sandbox's
    PYTHONDONTWRITEBYTECODE=1 every cold-start child compiled cranio's edited sources (~100 ms CPU that an
    installed wheel never pays: pip compiles at install). Run one untimed child first to write it."""
    return {k: v for k, v in (os.environ if env is None else env).items() if k != "PYTHONDONTWRITEBYTECODE"}
