"""Atomic output: write to a temporary file beside the target, then rename.

A reader never sees a half-written mesh or report; Ctrl-C, SIGTERM or a crash
leaves the previous file (or nothing) and no temporary litter, because the
temporary name is removed on any exception, including KeyboardInterrupt and
the SystemExit the CLI raises from its SIGTERM handler.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

from ..errors import OutputError

TMP_PREFIX = ".mcube-tmp-"
#: Temporary files currently open, so an interrupt that lands between two
#: bytecodes of the cleanup below can still be mopped up by the CLI.
_LIVE: set[str] = set()


def remove_partial_outputs() -> None:
    """Delete every temporary file still open (called by the CLI on an interrupt)."""
    for tmp in list(_LIVE):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        _LIVE.discard(tmp)


def check_writable(path: Path, overwrite: bool) -> None:
    """Fail early (before any work) if ``path`` cannot or must not be written."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputError(f"{path} already exists; pass --overwrite to replace it (or choose another -o)")
    check_folder(path.parent if str(path.parent) else Path("."), for_file=path)


def check_folder(folder: Path, for_file: Path | None = None) -> None:
    """Fail early if files cannot be created in ``folder`` (made when missing: its nearest existing
    ancestor must then be a writable folder)."""
    folder = Path(folder)
    what = f"cannot write {for_file}" if for_file is not None else f"cannot write into {folder}"
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{what}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputError(f"{what}: folder {probe} is not writable")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file next to ``path``; rename it over ``path`` on success."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # Signals wait until the name is registered: no window where a
        # Ctrl-C could leave an unregistered temporary behind.
        blocked = _block_signals()
        try:
            fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, suffix=path.suffix, dir=path.parent)
            _LIVE.add(tmp)
        finally:
            _unblock_signals(blocked)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
        _LIVE.discard(tmp)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        _LIVE.discard(tmp)
        if isinstance(exc, OSError):
            # Disk full, quota, target is a folder...: the user's to fix, not a bug.
            raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
        raise


def _block_signals():
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})


def _unblock_signals(previous) -> None:
    import signal

    if previous is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))
