"""Where a benchmark's numbers came from: the commit of this checkout, and paths as a reader
of the committed results can use them.

Imported by the benchmark scripts as a sibling module (``python benchmarks/X.py`` puts this
folder first on ``sys.path``).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def git_commit() -> str | None:
    """HEAD of this checkout, with ``+dirty`` when tracked code or configs differ from it (the
    numbers then come from code no commit holds); None without git or outside a repository
    (a release tarball). Changed results do not count: benchmarks write them."""
    try:
        head = _git("rev-parse", "HEAD")
        changed = _git("status", "--porcelain", "--untracked-files=no", "--", "src", "configs",
                       "benchmarks/*.py")
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + "+dirty" if changed else head) or None


def _git(*args: str) -> str:
    out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10,
                         check=True)
    return out.stdout.strip()


def repo_path(path: Path) -> str:
    """``path`` relative to the repository when inside it (results and READMEs are committed,
    so an absolute path of one machine means nothing elsewhere), else as given."""
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)
