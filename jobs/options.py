"""Checks of the build job's options: the output path, the workers, the Dask scheduler.

``hopper-library`` and :func:`jobs.build_library.build` check these before they read a
spec's shards, solve or connect to anything; each bad value is an :class:`OptionError`
naming the option, the value and what is allowed, which the CLI prints on one line with
exit code 3 (docs/library.md). The grid spec itself is checked by :mod:`jobs.grid`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import urlsplit

from trajlib import TrajlibError

__all__ = [
    "OptionError",
    "DASK_SCHEMES",
    "check_out_path",
    "check_workers",
    "check_scheduler_address",
]

# Dask distributed's network transports (distributed.comm.registry, less "inproc", which
# only reaches a scheduler in the same process). A bare HOST:PORT means tcp.
DASK_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")
MAX_PORT = 65535
_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?")  # a DNS name or IPv4 address
_IPV6 = re.compile(r"[0-9A-Fa-f:.]+")  # inside brackets


class OptionError(TrajlibError, ValueError):
    """A command-line option (or the matching :func:`build` argument) has a bad value."""


def check_out_path(out: str | os.PathLike) -> Path:
    """The output file of a build, refused if it cannot name a file.

    Parameters
    ----------
    out : path-like
        ``--out``: not empty, not a directory (``/``, ``.``, ``..``, an existing
        directory, a path ending in a separator).

    Returns
    -------
    Path

    Raises
    ------
    OptionError
    """
    text = os.fsdecode(os.fspath(out))
    path = Path(text)
    if not text.strip() or path.name in ("", ".", "..") or text.endswith(("/", os.sep)):
        raise OptionError(f"`--out` must name a file, but got {text!r}.")
    if path.is_dir():
        raise OptionError(f"`--out` must name a file, but {text!r} is a directory.")
    return path


def check_workers(workers: object) -> int:
    """``--workers``: an integer >= 1 (not a bool)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise OptionError(f"`--workers` must be an integer >= 1, but got {workers!r}.")
    return workers


def check_scheduler_address(address: object) -> str:
    """A Dask scheduler address, checked before any client is created.

    A malformed address given to ``distributed.Client`` raises only once the client has
    half started, whose destructor then hangs for twice the connect timeout; this check
    refuses it first.

    Parameters
    ----------
    address : str
        ``SCHEME://HOST:PORT`` with a scheme of :data:`DASK_SCHEMES`, or ``HOST:PORT``
        (tcp). HOST is a DNS name, an IPv4 address or a bracketed IPv6 address; PORT is
        1..65535.

    Returns
    -------
    str
        ``address`` as given.

    Raises
    ------
    OptionError
    """
    expected = (
        f"an address SCHEME://HOST:PORT or HOST:PORT (SCHEME one of {', '.join(DASK_SCHEMES)}; "
        f"PORT 1..{MAX_PORT})"
    )
    refused = OptionError(f"`--scheduler` must be {expected}, but got {address!r}.")
    if not isinstance(address, str) or not address or any(c.isspace() for c in address):
        raise refused
    try:  # urlsplit itself refuses an unclosed bracket or a name in brackets
        parts = urlsplit(address if "://" in address else f"tcp://{address}")
    except ValueError:
        raise refused from None
    try:
        port = parts.port
    except ValueError:  # not a number, or out of range
        port = None
    host = parts.hostname or ""
    bracketed = parts.netloc.startswith("[")
    if bracketed and not parts.netloc.partition("]")[2].startswith(":"):
        raise refused  # urlsplit drops what stands between `]` and the port
    host_ok = bool(_IPV6.fullmatch(host) if bracketed else _HOST.fullmatch(host))
    if (
        parts.scheme not in DASK_SCHEMES
        or not host_ok
        or port is None
        or not 1 <= port <= MAX_PORT
        or parts.username is not None
        or parts.path
        or parts.query
        or parts.fragment
    ):
        raise refused
    return address
