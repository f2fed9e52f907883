"""Crash-safe file writes: write to a temporary name in the same folder, fsync, then rename.

A reader therefore sees either the old complete file or the new complete file, never a partial one, even if
the process is killed with SIGKILL mid-write (rename is atomic on POSIX file systems). A write that runs out of
space (ENOSPC, a quota, a file-size limit) leaves the old file as it was and raises `DiskFullError` naming the
path, so the command stops with one clear line and can be run again once there is room.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
from collections.abc import Iterator
from pathlib import Path

from orad.errors import DiskFullError
from orad.faults import kill_point

_NO_SPACE = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_NO_SPACE_TEXT = ("no space left on device", "disk quota exceeded", "file too large", "database or disk is full")


def is_out_of_space(err: BaseException) -> bool:
    """Whether an error is a write that ran out of room (h5py and SQLite report it only in their message)."""
    return getattr(err, "errno", None) in _NO_SPACE or any(t in str(err).lower() for t in _NO_SPACE_TEXT)


def free_bytes(folder: str | os.PathLike) -> int:
    """Room left for this user on the file system holding `folder`."""
    try:
        stats = os.statvfs(folder)
    except OSError:
        return -1
    return stats.f_bavail * stats.f_frsize


def out_of_space(path: str | os.PathLike, err: BaseException, kept: str = "") -> DiskFullError:
    """The DiskFullError of a failed write to `path` (`kept`: what is intact, said to the user)."""
    code = getattr(err, "errno", None)
    text = str(err).lower()
    reason = os.strerror(code) if code in _NO_SPACE else next((t for t in _NO_SPACE_TEXT if t in text), "no space")
    return DiskFullError(f"{path}: no space left to write it ({reason}); "
                         f"{kept or 'no partial file is left, and the one there before (if any) is intact'}; "
                         "free some space and run the same command again")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it replaces `path`, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_orphans(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        kill_point("fileio.before_rename")
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except (OSError, RuntimeError) as err:  # h5py raises RuntimeError for some failed writes
        if is_out_of_space(err):
            raise out_of_space(path, err) from None
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def remove_orphans(path: str | os.PathLike) -> None:
    """Delete temporary files of `path` left by writers that were killed (their process is gone)."""
    path = Path(path)
    for orphan in path.parent.glob(f".{path.name}.tmp-*"):
        pid = orphan.name.rsplit("-", 1)[-1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            orphan.unlink(missing_ok=True)
        except PermissionError:
            pass  # another user's live process


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def append_text(path: str | os.PathLike, text: str) -> None:
    """Append to a log (metrics.jsonl, a CSV): a line cut short by a full disk is skipped by its readers."""
    try:
        with open(path, "a") as f:
            f.write(text)
            f.flush()
    except OSError as err:
        if is_out_of_space(err):
            raise out_of_space(path, err, "its complete lines are intact") from None
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json(path: str | os.PathLike, obj) -> None:
    write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def truncate_jsonl(path: str | os.PathLike, max_step: int, key: str = "step") -> None:
    """Keep the complete lines of a JSONL log whose `key` is at most `max_step` (a resumed run restarts there)."""
    path = Path(path)
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get(key, 0) <= max_step:
                kept.append(line + "\n")
        except ValueError:
            continue  # a line cut short by a kill
    write_bytes(path, "".join(kept).encode())


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Every complete JSON line of a log (a line cut short by a kill is skipped)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return rows
