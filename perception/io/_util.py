"""Small shared helpers for the file readers: sizes and names in error messages."""

from __future__ import annotations

from pathlib import Path

__all__ = ["short_name", "read_bytes"]


def short_name(path: str | Path) -> str:
    """``parent/name`` of a path, which is what an error message needs to find the file."""
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.parent.name else p.name


def read_bytes(path: str | Path) -> bytes:
    """Read a whole file; a missing file is a ``FileNotFoundError`` naming it."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    return p.read_bytes()
