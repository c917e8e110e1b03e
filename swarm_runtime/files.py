"""Files whole or not at all: written through a temporary name and one rename (the temporary removed
when the write fails, on a full disk say), read with one error.

A reader (a resumed run, a launcher reading a run folder) never sees a torn file, even when the
writer is killed halfway; an .npz that is damaged or not an .npz (a file, or bytes off the wire)
is one ``ValueError``, never the zip module's own exceptions.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


@contextlib.contextmanager
def atomic_path(path: Path, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to: renamed onto ``path`` when the block ends,
    removed when it raises (a full disk, an interrupt), so ``path`` holds the old file or the new
    one, never a torn one, and no temporary is left. ``keep_suffix``: ``NAME.tmp.SUFFIX`` (for a
    writer that infers the format from the suffix, as matplotlib does), else ``NAME.tmp``."""
    path = Path(path)
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}" if keep_suffix else path.name + ".tmp")
    try:
        yield tmp
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomically(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        if isinstance(data, str):
            tmp.write_text(data)
        else:
            tmp.write_bytes(data)


def npz_bytes(arrays: dict[str, Any]) -> bytes:
    """Arrays as the bytes of an .npz file (what a job or a result carries, or a part stores)."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def read_npz(source: bytes | Path) -> dict[str, Any]:
    """Every array of an .npz (bytes or a file), read now; ValueError if it cannot be read whole."""
    try:
        # np.load refuses pickled objects by default: nothing in the file is executed
        with np.load(io.BytesIO(source) if isinstance(source, bytes) else source) as npz:
            return {k: npz[k] for k in npz.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(str(exc) or type(exc).__name__) from exc


def strict_json(value: Any, indent: int | None = 2) -> str:
    """JSON as RFC 8259 has it: a float that is not finite becomes null (Python's default writes
    ``NaN`` and ``Infinity``, which other readers refuse)."""

    def finite(item: Any) -> Any:
        if isinstance(item, float):
            return item if math.isfinite(item) else None
        if isinstance(item, dict):
            return {k: finite(v) for k, v in item.items()}
        if isinstance(item, list | tuple):
            return [finite(v) for v in item]
        return item

    return json.dumps(finite(value), indent=indent, allow_nan=False)
