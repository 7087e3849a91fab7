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


_SHORT_WRITE_RE = re.compile(r"\d+ requested and \d+ written")  # numpy's tofile (tifffile) on a full disk


def is_disk_full(e: BaseException) -> bool:
    if not isinstance(e, OSError):
        return False
    return e.errno in (errno.ENOSPC, errno.EDQUOT) or (e.errno is None and bool(_SHORT_WRITE_RE.search(str(e))))


def device_of(path: Path) -> str:
    """The device (or file system) a path lives on, as `/proc/self/mounts` names it; else its mount point."""
    path = Path(path).resolve()
    best, dev = "", str(path)
    try:
        with open("/proc/self/mounts", encoding="utf-8") as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 2:
                    mnt = parts[1].replace("\\040", " ")
                    if (str(path) == mnt or str(path).startswith(mnt.rstrip("/") + "/")) and len(mnt) > len(best):
                        best, dev = mnt, f"{parts[0]} ({mnt})"
    except OSError:
        pass
    return dev


def free_mb(path: Path) -> float | None:
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        st = os.statvfs(p)
    except OSError:
        return None
    return st.f_bavail * st.f_frsize / 1e6


def disk_full_message(path: Path, what: str = "nothing was stored") -> str:
    """`disk full: N MB free on DEVICE, <what>`: the one wording of every writer's full disk."""
    free = free_mb(Path(path).parent)
    return (f"disk full: {free:.1f} MB free on {device_of(Path(path).parent)}, {what}" if free is not None
            else f"disk full: free space unknown on {device_of(Path(path).parent)}, {what}")


def disk_full_error(path: Path, e: OSError, what: str | None = None) -> StorageFullError:
    err = StorageFullError(e.errno or errno.ENOSPC,
                           disk_full_message(path, what or f"{Path(path).name} not stored; nothing was stored"))
    err.filename = str(path)
    return err


_ANY_TEMP_RE = re.compile(r"^\..+\.(?P<pid>\d+)(?:\.[0-9a-f]{8})?\.tmp$")  # also the scan's older `.<name>.<pid>.tmp`


def remove_stale_temps(root: Path) -> list[str]:
    """Remove the temp files of dead writers anywhere under `root` (at start: a crash or a full disk left them).
    A live writer's (its pid runs) are kept. Returns the paths removed."""
    removed: list[str] = []
    root = Path(root)
    if not root.is_dir():
        return removed
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            m = _ANY_TEMP_RE.match(name)
            if m and not pid_alive(int(m["pid"])):
                p = Path(dirpath) / name
                try:
                    p.unlink()
                    removed.append(str(p))
                except OSError:
                    pass
    return removed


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
