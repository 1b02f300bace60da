"""``hopper-serve LIBRARY [--host --port --workers]``: the trajectory service on uvicorn.

Scaling: the library is read-only and held in memory by every worker, so ``--workers N``
scales up on one machine (each worker loads its own copy), and replicas behind any load
balancer scale out; no state is shared between requests.

Signals (to this process, the supervisor when ``--workers`` > 1):

- SIGTERM, SIGINT: stop accepting, let the requests in flight finish (at most
  ``--drain-timeout`` s, default the ``drain_timeout`` setting), exit 0.
- SIGHUP: every worker re-reads the library, validates it in full and swaps it in, or
  refuses it and keeps serving the old one (:mod:`server.reload`). uvicorn's own SIGHUP
  (a rolling restart of the workers) is replaced by this.

Per run, a private control directory holds the reload pointer the workers watch and,
with several workers, the Prometheus multiprocess files (``PROMETHEUS_MULTIPROC_DIR``,
unless already set); it is removed at exit.

Exit codes: 0 after a clean shutdown, 3 for a usage error (one line on stderr), 4 if the
server could not start (e.g. the port is in use).
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
from pathlib import Path

EXIT_USAGE = 3
EXIT_STARTUP = 4  # the server could not start (e.g. the port is taken)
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
        "--drain-timeout",
        type=float,
        default=None,
        help="on SIGTERM, longest wait for in-flight requests, s (default the "
        "HOPPER_DRAIN_TIMEOUT setting, 10)",
    )
    p.add_argument(
        "--access-log",
        action="store_true",
        help="one JSON line per request on stderr (or set HOPPER_ACCESS_LOG=1)",
    )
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
    if args.drain_timeout is not None and not 0 < args.drain_timeout <= 600:
        raise _Usage(f"--drain-timeout must lie in (0, 600] s, but got {args.drain_timeout}")


def _control_dir() -> Path:
    """A fresh private directory of this run (the reload pointer, metrics files)."""
    return Path(tempfile.mkdtemp(prefix="hopper-serve-"))


def _supervisor(control: Path):
    """uvicorn's worker supervisor: draining workers, and SIGHUP as a library reload."""
    from uvicorn.supervisors import multiprocess as uvicorn_multiprocess

    from .drain import DrainProcess
    from .reload import trigger

    # The supervisor builds its workers by this module-level name (at start, on respawn
    # and on SIGTTIN); this is the hopper-serve supervisor process only.
    uvicorn_multiprocess.Process = DrainProcess

    class Supervisor(uvicorn_multiprocess.Multiprocess):
        def handle_hup(self) -> None:
            trigger(control)

        def handle_term(self) -> None:
            self._stop_listening()
            super().handle_term()

        def handle_int(self) -> None:
            self._stop_listening()
            super().handle_int()

        def _stop_listening(self) -> None:
            # The supervisor's own copy of the listening socket would keep it open after
            # every draining worker closed theirs: new connections would then queue in
            # its backlog, unanswered, and be reset at exit. Closed, they are refused.
            for sock in self.sockets:
                sock.close()

        def keep_subprocess_alive(self) -> None:
            before = {p.pid for p in self.processes}
            super().keep_subprocess_alive()
            gone = before - {p.pid for p in self.processes}
            if gone and "PROMETHEUS_MULTIPROC_DIR" in os.environ:
                from prometheus_client import multiprocess

                for pid in gone:  # a dead worker's live gauges leave /metrics
                    multiprocess.mark_process_dead(pid)

    return Supervisor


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
    library = os.path.abspath(args.library)
    os.environ["HOPPER_LIBRARY"] = library
    if args.access_log:
        os.environ["HOPPER_ACCESS_LOG"] = "1"
    try:
        from pydantic import ValidationError

        from .settings import ServiceSettings

        drain = args.drain_timeout or ServiceSettings().drain_timeout
    except ValidationError as exc:  # a bad HOPPER_* variable: say which, in one line
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        print(f"hopper-serve: error: HOPPER_{where.upper()}: {first['msg']}", file=sys.stderr)
        return EXIT_USAGE
    control = _control_dir()
    try:
        return _run(uvicorn, args, library, control, drain)
    finally:
        shutil.rmtree(control, ignore_errors=True)


def _run(uvicorn, args: argparse.Namespace, library: str, control: Path, drain: float) -> int:
    from .drain import DrainServer, drain_split
    from .reload import trigger, write_pointer

    os.environ["HOPPER_CONTROL_DIR"] = str(control)
    write_pointer(control, library)
    if args.workers > 1 and "PROMETHEUS_MULTIPROC_DIR" not in os.environ:
        (control / "metrics").mkdir()
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(control / "metrics")
    # uvicorn drains on SIGTERM/SIGINT, then re-raises the signal to the handler that was
    # installed before it: make that one return, so a clean shutdown exits 0.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: None)
    signal.signal(signal.SIGHUP, lambda *_: trigger(control))
    config = uvicorn.Config(
        "server.app:app_from_env",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_level=args.log_level,
        timeout_graceful_shutdown=drain_split(drain)[1],
    )
    if args.workers > 1:
        _supervisor(control)(config, sockets=[config.bind_socket()]).run()
        return 0
    server = DrainServer(config)
    server.run()
    return 0 if server.started else EXIT_STARTUP


if __name__ == "__main__":
    sys.exit(main())
