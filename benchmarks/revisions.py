"""A git revision checked out beside this tree, for before/after benchmarks run in one sitting."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@contextmanager
def revision_tree(revision: str, folder: Path) -> Iterator[Path]:
    """``revision`` as a detached worktree at ``folder`` (put it on PYTHONPATH); removed on exit."""
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(folder), revision],
                   check=True, capture_output=True)  # fmt: skip
    try:
        yield folder
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(folder)], check=False)


def short_commit(revision: str = "HEAD") -> str:
    """The abbreviated hash of ``revision``, for the results JSON."""
    return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", revision],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
