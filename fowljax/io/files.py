"""Atomic file writes: a temporary file in the same folder, then ``os.replace``, so a
crash or Ctrl-C never leaves a half-written result under the final name."""

from __future__ import annotations

import csv
import io
import os
import pathlib
import secrets

__all__ = ["write_bytes_atomic", "write_csv"]


def write_bytes_atomic(path: str | os.PathLike, payload: bytes) -> None:
    """Write ``payload`` to ``path`` atomically (fsync'd before the rename)."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0),
                 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_csv(path: str | os.PathLike, rows: list[dict], fieldnames: list[str]) -> None:
    """Write ``rows`` (dicts keyed by ``fieldnames``) as a CSV table with a header,
    atomically, with ``\\n`` line ends."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fieldnames, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(path, buffer.getvalue().encode("utf-8"))
