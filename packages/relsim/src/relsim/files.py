"""The workspace's rule for output files: write beside, replace when complete; and their checks and locks.

Every output (datasets, checkpoints, logs, results, reports) is written to a new file beside its
target and renamed over it only once complete and synced, so a crash or a full disk leaves the old
file; a lock file keeps two runs from writing one output.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO


def _probe(folder: Path, path: Path, flag: str) -> None:
    """Raise unless a file can be created in ``folder`` (a real try: permissions, read-only mounts, root)."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise ValueError(f"{flag}cannot write {path}: folder {folder} is not writable ({error.strerror})") from None


def check_writable(path: Path, *, flag: str = "") -> None:
    """Raise ``ValueError`` (prefixed with ``flag``, e.g. "--out") unless the file ``path`` can be created
    or replaced; for checking outputs before computing anything."""
    path, flag = Path(path), f"{flag}: " if flag else ""
    if path.is_dir():
        raise ValueError(f"{flag}{path} is a directory")
    if not path.parent.is_dir():
        raise ValueError(f"{flag}cannot write {path}: folder {path.parent} does not exist")
    _probe(path.parent, path, flag)


def check_writable_folder(path: Path, *, flag: str = "") -> None:
    """Raise ``ValueError`` unless ``path`` is a writable folder or can be made one (for run folders)."""
    path, flag = Path(path), f"{flag}: " if flag else ""
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag}{path} is a file, not a folder")
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"{flag}cannot make the folder {path}: {existing} is a file")
    _probe(existing, path, flag)


def check_output_file(path: Path, *, flag: str = "") -> None:
    """Raise ``ValueError`` unless the file ``path`` can be created or replaced once its missing folders are
    made (``relvox.argtypes.output_file`` makes them when it is written); for checking before computing."""
    path, prefix = Path(path), f"{flag}: " if flag else ""
    if path.is_dir():
        raise ValueError(f"{prefix}{path} is a folder; give a file")
    check_writable_folder(path.parent, flag=flag)


def replace_file(temporary: Path, path: Path) -> None:
    """Rename the complete (synced) file ``temporary`` over ``path`` and sync the folder, so that after a
    crash ``path`` is either the old file or the new one."""
    os.replace(temporary, path)
    with suppress(OSError, AttributeError):  # folders cannot be opened for syncing on some systems
        folder = os.open(Path(path).parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)


@contextmanager
def replace_when_complete(path: Path) -> Iterator[IO[bytes]]:
    """A binary stream to a new file beside ``path`` that replaces ``path`` (synced, atomically) when the
    block completes. On any error the new file is removed and ``path`` stays as it was; a failed write
    (disk full, read-only) raises ``ValueError`` saying so."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        stream = open(temporary, "wb")
    except OSError as error:
        raise ValueError(f"cannot write {path}: {error.strerror}") from None
    try:
        with stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        replace_file(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        raise ValueError(f"cannot write {path}: {error.strerror or error}; {path} is unchanged") from None
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


@contextmanager
def write_lock(path: Path) -> Iterator[None]:
    """Hold ``<path>.lock`` (an exclusive flock, released by the system however the run ends) while
    ``path`` is written; a second run is refused. Without flock (Windows) there is no lock."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on Linux or macOS
        yield
        return
    lock = path.with_name(path.name + ".lock")
    while True:
        try:
            descriptor = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise ValueError(f"cannot create the lock file {lock}: {error.strerror}") from None
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(descriptor, 32).decode(errors="replace").strip()
            os.close(descriptor)
            raise ValueError(
                f"another run (process {holder or '?'}) is writing {path}: it holds {lock}; wait for it to finish"
            ) from None
        try:
            current = os.stat(lock).st_ino == os.fstat(descriptor).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(descriptor)  # its holder removed the file after we opened it: lock the one there now
    try:
        with suppress(OSError):
            os.ftruncate(descriptor, 0)
            os.write(descriptor, f"{os.getpid()}\n".encode())
        yield
    finally:
        with suppress(OSError):
            os.unlink(lock)
        os.close(descriptor)
