"""Atomic file writes: a temporary file in the same folder, then ``os.replace``, so a
crash or Ctrl-C never leaves a half-written result under the final name; and
:class:`StagedOutput`, the same for a command's whole set of outputs."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import pathlib
import secrets
import shutil
import signal
import threading

__all__ = ["write_bytes_atomic", "write_csv", "StagedOutput", "staging_folders"]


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


def read_csv_rows(path: str | os.PathLike, what: str, error: type[Exception]) -> list[list[str]]:
    """Every row of a CSV table (UTF-8, with or without the byte-order mark spreadsheet
    programs write); a missing or unreadable file is ``error`` naming it and ``what`` table
    it was meant to be."""
    p = pathlib.Path(path)
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:
            return list(csv.reader(fh))
    except FileNotFoundError:
        raise error(f"{p}: {what} table not found") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise error(f"{p}: not a readable CSV file: {exc}") from None


def write_csv(path: str | os.PathLike, rows: list[dict], fieldnames: list[str]) -> None:
    """Write ``rows`` (dicts keyed by ``fieldnames``) as a CSV table with a header,
    atomically, with ``\\n`` line ends."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fieldnames, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    write_bytes_atomic(path, buffer.getvalue().encode("utf-8"))


STAGING_PREFIX = ".fowljax-staging-"


def staging_folders(target: str | os.PathLike) -> list[pathlib.Path]:
    """The staging folders of :class:`StagedOutput` for ``target`` that exist now (none once
    a command has finished, whether it succeeded, failed or was interrupted)."""
    target = pathlib.Path(target).absolute()
    return sorted(target.parent.glob(f"{STAGING_PREFIX}{target.name}.*"))


class StagedOutput:
    """All or nothing for a command's outputs: ``with StagedOutput(OUT, folder=True) as
    out:`` writes everything under ``out``, a hidden folder beside ``OUT``; when the block
    ends normally each file is moved to its place under ``OUT`` (``folder=False``: ``OUT``
    is a file, ``out`` its staged path, and files beside it move beside ``OUT``), with
    Ctrl-C held back until the moves are done. When the block raises (an error, Ctrl-C) the
    staging folder is removed and ``OUT`` is as it was. Files of ``OUT`` that are not
    rewritten stay; :attr:`replaced` lists the ones that were (existing files of the same
    name), so the caller can say so."""

    def __init__(self, target: str | os.PathLike, *, folder: bool):
        self.target = pathlib.Path(target)
        self.folder = folder
        self.replaced: list[pathlib.Path] = []
        self._stage: pathlib.Path | None = None

    def __enter__(self) -> pathlib.Path:
        place = self.target.absolute().parent
        self._made = [p for p in (place, *place.parents) if not p.exists()]
        place.mkdir(parents=True, exist_ok=True)
        self._stage = place / f"{STAGING_PREFIX}{self.target.name}.{secrets.token_hex(4)}"
        self._stage.mkdir()
        return self._stage if self.folder else self._stage / self.target.name

    def __exit__(self, kind, exc, tb) -> None:
        try:
            if kind is None:
                with _interrupts_held():
                    self._commit()
        finally:
            shutil.rmtree(self._stage, ignore_errors=True)
            if kind is not None:
                for folder in self._made:  # the folders made for the staging, if still empty
                    with contextlib.suppress(OSError):
                        folder.rmdir()

    def _commit(self) -> None:
        home = self.target if self.folder else self.target.absolute().parent
        for path in sorted(p for p in self._stage.rglob("*") if not p.is_dir()):
            final = home / path.relative_to(self._stage)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():
                self.replaced.append(final)
            os.replace(path, final)
        if self.folder:
            home.mkdir(parents=True, exist_ok=True)  # a command that wrote nothing


@contextlib.contextmanager
def _interrupts_held():
    """Hold SIGINT back for the block (in the main thread), then raise it as
    KeyboardInterrupt if it came."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came = []
    previous = signal.signal(signal.SIGINT, lambda *_: came.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if came:
        raise KeyboardInterrupt("after the outputs were written")
