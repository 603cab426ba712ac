"""Every file this package writes appears whole or not at all: written to a temporary name in
the same folder, flushed to disk, then renamed over the target (``os.replace``). A kill or a full
disk mid-write leaves the old file (or none), never a truncated one beside complete ones.

The temporary file is created exclusively and without following links (``O_EXCL|O_NOFOLLOW``),
so a link planted at its predictable name cannot redirect the write; ``os.replace`` replaces a
link at the target itself, it does not write through it.
"""
from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)


def temporary_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """``with atomic_output(path) as tmp:`` write ``tmp`` (by name, e.g. ``savefig(tmp)``); on a
    clean exit it is synced and renamed to ``path``, on an error removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    tmp.unlink(missing_ok=True)  # a leftover of a killed writer with this pid (a link is removed, not followed)
    os.close(os.open(tmp, _FLAGS, 0o644))
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    with atomic_output(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """A text file (UTF-8) written atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"))
