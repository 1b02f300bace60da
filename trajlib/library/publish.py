"""Crash-safe publication of a file: write a temporary beside the target, fsync, rename.

Used for the library file and for the build job's shard files. Temporaries left by a
killed publisher are swept by the next publish to the same directory.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import threading
import uuid
from pathlib import Path

__all__ = [
    "fsync_dir",
    "remove_stale_temporaries",
    "atomic_publish",
]

log = logging.getLogger(__name__)


def fsync_dir(directory: str | os.PathLike) -> None:
    """Flush a directory entry (after a rename into it) to disk.

    Used by every atomic publish (the library file, the build job's shard files). A
    directory that cannot be opened (platforms or filesystems without directory file
    descriptors) is skipped; an fsync that fails raises OSError.
    """
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_TMP_MARK = ".tmp-"  # temporaries are ".<name>.tmp-<pid>-<8 hex>" beside the target
_TMP_TAIL = re.compile(r"([0-9]{1,10})-[0-9a-f]{8}")  # what follows the mark
_IN_FLIGHT: set[str] = set()  # names of this process's temporaries being written
_IN_FLIGHT_LOCK = threading.Lock()


def _pid_alive(pid: int) -> bool:
    """Whether a process with this id exists in this PID namespace (POSIX)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):  # another user's process; or not a real pid
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete temporaries of ``path`` left by publishers that were killed (SIGKILL, power).

    Only names this module creates (``.<name>.tmp-<pid>-<8 hex digits>``) are considered.
    One is stale when its process no longer exists, or when it carries this process's
    own id but is not one this process is writing (a killed earlier run that had the
    same pid, as PID 1 in a container). A live publisher's temporary is never touched
    **within one PID namespace**: publishers in other containers or on other machines
    sharing the directory look dead, so do not publish one path from two of those at
    once. The sweep is housekeeping: a file it cannot remove is logged and skipped, it
    never fails a publish. On non-POSIX systems, where ``os.kill(pid, 0)`` is not an
    existence test, it does nothing.

    Parameters
    ----------
    path : path-like
        The published file whose temporaries to sweep.

    Returns
    -------
    list of Path
        The files removed.
    """
    if os.name != "posix":
        return []
    path = Path(path)
    removed = []
    prefix = f".{path.name}{_TMP_MARK}"
    me = os.getpid()
    try:
        candidates = list(path.parent.glob(f"{glob.escape(prefix)}*"))
    except OSError as exc:
        log.warning("cannot list %s for stale temporaries: %s", path.parent, exc)
        return []
    for tmp in candidates:
        match = _TMP_TAIL.fullmatch(tmp.name[len(prefix) :])
        if match is None:
            continue
        pid = int(match.group(1))
        with _IN_FLIGHT_LOCK:
            ours = tmp.name in _IN_FLIGHT
        if ours or (pid != me and _pid_alive(pid)):
            continue
        try:
            tmp.unlink(missing_ok=True)
        except OSError as exc:
            log.warning("cannot remove stale temporary %s: %s", tmp, exc)
            continue
        removed.append(tmp)
    if removed:
        log.info("removed %d stale temporary file(s) of %s", len(removed), path)
    return removed


def atomic_publish(path: str | os.PathLike, write) -> Path:
    """Publish a file crash-safely: ``write(tmp)``, fsync, rename onto ``path``, fsync the dir.

    ``path`` holds either its old content or the complete new one at every moment; a
    failed or interrupted ``write`` leaves no temporary file behind, and one left by a
    killed publisher is removed by the next publish (:func:`remove_stale_temporaries`).
    Used by the library writer and by the build job's shard store.

    Parameters
    ----------
    path : path-like
    write : callable
        ``write(tmp: Path)`` creates and fills the temporary file (it may close it).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    remove_stale_temporaries(path)
    tmp = path.with_name(f".{path.name}{_TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")
    with _IN_FLIGHT_LOCK:
        _IN_FLIGHT.add(tmp.name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        with _IN_FLIGHT_LOCK:
            _IN_FLIGHT.discard(tmp.name)
    return path
