"""``hopper-serve LIBRARY [--host --port --workers]``: the trajectory service on uvicorn.

Scaling: the library is read-only and held in memory by every worker, so ``--workers N``
scales up on one machine (each worker loads its own copy), and replicas behind any load
balancer scale out; no state is shared between requests.

Exit codes: 0 after a clean shutdown, 3 for a usage error (one line on stderr).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

EXIT_USAGE = 3
MAX_WORKERS = 64


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hopper-serve", description="Serve a stance library over HTTP (FastAPI on uvicorn)."
    )
    p.add_argument("library", help="stance library file (HDF5), e.g. out/library/default.h5")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port, 0 for any (default 8000)")
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes (default 1)")
    p.add_argument(
        "--log-level",
        default="warning",
        choices=("critical", "error", "warning", "info", "debug"),
        help="uvicorn log level (default warning)",
    )
    return p


class _Usage(Exception):
    pass


def _check(args: argparse.Namespace) -> None:
    if not args.library.strip():
        raise _Usage("LIBRARY must be a file path, but got an empty string")
    if not 0 <= args.port <= 65535:
        raise _Usage(f"--port must lie in [0, 65535], but got {args.port}")
    if not 1 <= args.workers <= MAX_WORKERS:
        raise _Usage(f"--workers must lie in [1, {MAX_WORKERS}], but got {args.workers}")
    if args.workers > 1 and args.port == 0:
        raise _Usage("--port 0 (any port) needs --workers 1: the workers must share one port")


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
        _check(args)
    except SystemExit as exc:  # argparse already printed its usage line
        return 0 if exc.code == 0 else EXIT_USAGE
    except _Usage as exc:
        print(f"hopper-serve: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        import uvicorn
    except ImportError:
        print(
            "hopper-serve: error: uvicorn is missing; pip install 'hopper-trajlib[server]'",
            file=sys.stderr,
        )
        return EXIT_USAGE
    os.environ["HOPPER_LIBRARY"] = os.path.abspath(args.library)
    # uvicorn drains on SIGTERM/SIGINT, then re-raises the signal to the handler that was
    # installed before it: make that one return, so a clean shutdown exits 0.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: None)
    uvicorn.run(
        "server.app:app_from_env",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_level=args.log_level,
        timeout_graceful_shutdown=10,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
