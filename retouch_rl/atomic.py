"""Atomic file writes: a reader sees the old file or the whole new one, never a half-written one.

Every file retouch-rl writes (checkpoints, exports, metadata, tables, plots, videos) goes through
``atomic_path``: the writer fills a temporary file in the same folder, which is fsynced and then
renamed over the target with one ``os.replace``. On any error the temporary file is removed and
the target is left as it was. A kill (SIGKILL) skips that clean-up: the temp file it leaves is
hidden (``.<stem>.<random><suffix>``), never read as the target, and removed by the next write of
that name through :func:`remove_stale_temps`.
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | Path, prefix: str | None = None, *, sole_writer: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix, so writers that pick a format by file
    extension still work); on a clean exit it replaces ``path``. ``sole_writer``: only this process
    ever writes ``path`` (a checkpoint, an export), so any temp file of it is a killed write's and is
    removed first (:func:`remove_stale_temps`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if sole_writer:
        remove_stale_temps(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix or f".{path.stem}.", suffix=path.suffix or ".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:  # the rename must not land before the data
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text_atomic(path: str | Path, text: str, prefix: str | None = None) -> Path:
    """Write ``text`` to ``path`` atomically and return ``path``."""
    with atomic_path(path, prefix) as tmp:
        tmp.write_text(text)
    return Path(path)


def temp_name_pattern(path: Path) -> str:
    """The glob of the temp files ``atomic_path`` makes for ``path`` (``.last.*.pt``)."""
    return f".{path.stem}.*{path.suffix or '.tmp'}"


def remove_stale_temps(path: str | Path) -> list[Path]:
    """Remove the temp files a killed save of ``path`` left beside it; return them."""
    path = Path(path)
    stale = [p for p in path.parent.glob(temp_name_pattern(path)) if p.is_file()] if path.parent.is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return stale
