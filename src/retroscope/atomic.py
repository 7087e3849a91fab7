"""Atomic file writes: a temp file in the same folder, fsync, rename over the target, fsync the folder.

A reader (or a crash) sees either no file or the whole file, never half of one. The one implementation
for every layer (profiles, driver state, captures); standard library only. Temp files are named
`.<name>.<pid>.<random>.tmp` so that a later cleanup can tell a dead writer's leftovers from a live one's.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

TEMP_SUFFIX = ".tmp"
_TEMP_RE = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp$")


class StorageFullError(OSError):
    """The file system has no room (ENOSPC / EDQUOT): nothing was stored."""

    def __str__(self) -> str:
        return self.strerror or super().__str__()


def temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TEMP_SUFFIX}")


def parse_temp_name(name: str) -> tuple[str, int] | None:
    """(target file name, writer pid) for one of our temp files, else None."""
    m = _TEMP_RE.match(name)
    return (m["name"], int(m["pid"])) if m else None


def pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, someone else's
        return True
    return True


def fsync_dir(folder: Path) -> None:
    """Make a rename in `folder` durable; best effort (not every file system lets a folder be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def is_disk_full(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)


def disk_full_error(path: Path, e: OSError) -> StorageFullError:
    try:
        st = os.statvfs(path.parent)
        free = f"{st.f_bavail * st.f_frsize / 1e6:.1f} MB free"
    except OSError:
        free = "free space unknown"
    err = StorageFullError(e.errno, f"disk full: could not write {str(path)!r} ({free} on its file system); "
                                    "nothing was stored")
    err.filename = str(path)
    return err


@contextmanager
def atomic_file(path: Path, hook: Callable[[str], None] | None = None) -> Iterator[BinaryIO]:
    """Open a temp file next to `path` for writing; on a clean exit it replaces `path`, on any error it vanishes.

    `hook(stage)` (tests only) is called with "temp-written" after the data is in the temp file and before
    it is renamed. A full disk is raised as `StorageFullError` naming the file and the free space.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(errno.ENOENT, f"folder {str(path.parent)!r} does not exist", str(path.parent))
    tmp = temp_name(path)
    f = open(tmp, "xb")  # 0o666 less the umask, like any new file (mkstemp would give 0o600)
    try:
        with f:
            yield f
            f.flush()
            if hook is not None:
                hook("temp-written")
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if is_disk_full(e):
            raise disk_full_error(path, e) from e  # type: ignore[arg-type]
        raise
    fsync_dir(path.parent)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    with atomic_file(path) as f:
        f.write(data)
