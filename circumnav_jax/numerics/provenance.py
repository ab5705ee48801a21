"""Where a result came from: the git commit of the checkout the package runs from."""

from __future__ import annotations

import os
import subprocess

__all__ = ["git_commit"]


def git_commit() -> str | None:
    """HEAD of the git checkout holding this package, or None (an installed copy, no git)."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        r = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return (r.stdout.strip() or None) if r.returncode == 0 else None
