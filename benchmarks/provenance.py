"""Where a benchmark's numbers came from: the commit of this checkout.

Imported by the benchmark scripts as a sibling module (``python benchmarks/X.py`` puts this
folder first on ``sys.path``).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def git_commit() -> str | None:
    """HEAD of this checkout; None without git or outside a repository (a release tarball)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                             text=True, timeout=10, check=True)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None
