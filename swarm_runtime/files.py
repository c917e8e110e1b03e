"""Writing a file whole or not at all: through a temporary name beside it, then one rename.

A reader (a resumed run, a launcher reading a run folder) never sees a torn file, even when the
writer is killed halfway.
"""

from __future__ import annotations

from pathlib import Path


def write_atomically(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` via ``path.tmp`` and a rename."""
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, str):
        tmp.write_text(data)
    else:
        tmp.write_bytes(data)
    tmp.replace(path)
