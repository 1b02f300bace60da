"""A lean HTTP/1.1 transport for httpx: one kept-alive TCP connection per thread.

A controller asks the service for one plan per touchdown and waits for it, so the
client's own time is part of every phase change. ``httpx.HTTPTransport`` goes through
httpcore's connection pool and the pure-Python h11 state machine, about 0.5 ms of Python
per request on the benchmark machine, as much as the service's lookup itself
(docs/service.md, "Benchmark"). :class:`KeepAliveTransport` is the same httpx transport
interface (``handle_request``: an ``httpx.Request`` in, an ``httpx.Response`` out) written
for exactly what the client needs:

* plain ``http://``, HTTP/1.1, one connection per thread and host, kept alive, with
  ``TCP_NODELAY`` (a request is one write);
* the request's own timeouts (httpx's ``timeout`` extension): connect, write and read, s;
* response bodies framed by ``Content-Length``, chunked, or the end of the connection;
  none for HEAD, 1xx, 204 and 304;
* a kept-alive connection that the server has closed while idle (readable before the
  request: an EOF) is replaced before the request is sent, so no request is sent twice;
  ``Connection: close`` in an answer (or HTTP/1.0) closes it after the answer, and the
  connections of threads that have ended are closed when another is opened;
* a streamed request body is read whole and sent with its ``Content-Length``;
* strict parsing: a three-digit status, one all-digit ``Content-Length``, hexadecimal
  chunk sizes, header lines with a colon and no space before it.

Failures are httpx's exceptions, so the client's retry policy reads them unchanged:
``ConnectError``/``ConnectTimeout``, ``WriteError``/``WriteTimeout``,
``ReadError``/``ReadTimeout``, and ``RemoteProtocolError`` for an answer that is not
HTTP/1.1 or ends early. The connection is dropped after any of them.

Not supported, by design: TLS (``https://`` uses ``httpx.HTTPTransport``), proxies,
HTTP/2, ``Expect: 100-continue``, and trailers (read and dropped). A server that answers
early and closes before the request is sent whole gives ``WriteError`` (httpcore would
read that answer first); the service does not do that.
"""

from __future__ import annotations

import select
import socket
import threading

import httpx

__all__ = ["KeepAliveTransport", "MAX_HEADER_BYTES"]

MAX_HEADER_BYTES = 64 * 1024  # an answer's status line and headers, bytes
_READ = 256 * 1024  # bytes asked of the socket per recv
_NO_BODY = frozenset((204, 304))
_HAS_POLL = hasattr(select, "poll")
_HEX = b"0123456789abcdefABCDEF"
_BODY_METHODS = frozenset(("POST", "PUT", "PATCH"))  # a Content-Length even when empty


class _Connection:
    """One TCP connection and the bytes read past the last answer."""

    def __init__(self, host: str, port: int, timeout: float | None):
        self.key = (host, port)
        try:
            self.sock = socket.create_connection((host, port), timeout=timeout)
        except TimeoutError as exc:
            raise httpx.ConnectTimeout(f"connect to {host}:{port}: {exc}") from exc
        except OSError as exc:
            raise httpx.ConnectError(f"connect to {host}:{port}: {exc}") from exc
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buffer = b""
        self.owner = threading.current_thread()

    def closed_by_peer(self) -> bool:
        """An idle connection that is readable has been closed (or sent garbage)."""
        if self.buffer:
            return True
        try:
            if _HAS_POLL:  # no limit on the descriptor's number, unlike select.select
                poller = select.poll()
                poller.register(self.sock, select.POLLIN)
                return bool(poller.poll(0))
            return bool(select.select([self.sock], [], [], 0)[0])  # pragma: no cover - Windows
        except (OSError, ValueError):  # pragma: no cover - a descriptor closed under us
            return True

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:  # pragma: no cover - closing a broken socket
            pass

    # --- reading ----------------------------------------------------------------------

    def _fill(self) -> bytes:
        try:
            data = self.sock.recv(_READ)
        except TimeoutError as exc:
            raise httpx.ReadTimeout(f"no answer within the read timeout ({exc})") from exc
        except OSError as exc:
            raise httpx.ReadError(str(exc)) from exc
        return data

    def read_until(self, marker: bytes, limit: int) -> bytes:
        """Bytes up to and without ``marker``, which is consumed."""
        while True:
            i = self.buffer.find(marker)
            if i >= 0:
                line, self.buffer = self.buffer[:i], self.buffer[i + len(marker) :]
                return line
            if len(self.buffer) > limit:
                raise httpx.RemoteProtocolError(f"answer headers longer than {limit} bytes")
            data = self._fill()
            if not data:
                raise httpx.RemoteProtocolError("the server closed the connection mid-answer")
            self.buffer += data

    def read_exactly(self, n: int) -> bytes:
        parts, have = [self.buffer[:n]], min(n, len(self.buffer))
        self.buffer = self.buffer[n:]
        while have < n:
            data = self._fill()
            if not data:
                raise httpx.RemoteProtocolError(
                    f"the server closed the connection {n - have} bytes before the body's end"
                )
            take = data[: n - have]
            parts.append(take)
            have += len(take)
            self.buffer = data[len(take) :]
        return b"".join(parts)

    def read_to_end(self) -> bytes:
        parts = [self.buffer]
        self.buffer = b""
        while data := self._fill():
            parts.append(data)
        return b"".join(parts)

    def read_chunked(self) -> bytes:
        parts = []
        while True:
            size_line = self.read_until(b"\r\n", MAX_HEADER_BYTES)
            digits = size_line.split(b";", 1)[0].strip()
            if not digits or digits.strip(_HEX):
                raise httpx.RemoteProtocolError(f"bad chunk size {size_line[:40]!r}")
            size = int(digits, 16)
            if size == 0:
                while self.read_until(b"\r\n", MAX_HEADER_BYTES):  # trailers, dropped
                    pass
                return b"".join(parts)
            parts.append(self.read_exactly(size))
            if self.read_exactly(2) != b"\r\n":
                raise httpx.RemoteProtocolError("a chunk does not end with CRLF")


def _head(line: bytes) -> tuple[int, bytes]:
    """Status code and HTTP version of a status line (``HTTP/1.x DDD[ reason]``)."""
    version, _, rest = line.partition(b" ")
    code, _, _ = rest.partition(b" ")
    if version not in (b"HTTP/1.1", b"HTTP/1.0") or len(code) != 3 or not code.isdigit():
        raise httpx.RemoteProtocolError(f"not an HTTP/1.1 status line: {line[:60]!r}")
    return int(code), version


def _tokens(value: bytes | None) -> list[bytes]:
    """The comma-separated tokens of a header value, lower case."""
    return [t.strip().lower() for t in value.split(b",")] if value else []


def _length(headers: list[tuple[bytes, bytes]]) -> int | None:
    """The body's Content-Length (None if absent); digits only, and one value."""
    values = {v for k, v in headers if k.lower() == b"content-length"}
    if not values:
        return None
    value = values.pop()
    if values or not value.isdigit():  # bytes.isdigit: ASCII digits only, no sign
        raise httpx.RemoteProtocolError(f"bad Content-Length {value[:40]!r}")
    return int(value)


def _headers(block: bytes) -> list[tuple[bytes, bytes]]:
    out = []
    for line in block.split(b"\r\n") if block else ():
        name, sep, value = line.partition(b":")
        if not sep or not name or name != name.strip():
            raise httpx.RemoteProtocolError(f"bad header line {line[:60]!r}")
        out.append((name, value.strip()))
    return out


class KeepAliveTransport(httpx.BaseTransport):
    """An httpx transport over one kept-alive HTTP/1.1 connection per thread (module doc)."""

    def __init__(self):
        self._local = threading.local()
        self._lock = threading.Lock()
        self._open: set[_Connection] = set()

    def _connection(self, host: str, port: int, timeout: float | None) -> _Connection:
        conn = getattr(self._local, "conn", None)
        if conn is not None and (conn.key != (host, port) or conn.closed_by_peer()):
            self._drop(conn)
            conn = None
        if conn is None:
            conn = _Connection(host, port, timeout)
            self._local.conn = conn
            with self._lock:
                # the connections of threads that have ended are closed here: threads
                # come and go, and each had its own
                ended = {c for c in self._open if not c.owner.is_alive()}
                self._open -= ended
                self._open.add(conn)
            for c in ended:
                c.close()
        return conn

    def _drop(self, conn: _Connection) -> None:
        conn.close()
        with self._lock:
            self._open.discard(conn)
        if getattr(self._local, "conn", None) is conn:
            self._local.conn = None

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        url = request.url
        if url.scheme != "http":
            raise httpx.UnsupportedProtocol(f"{url.scheme!r}: this transport speaks http only")
        timeouts = request.extensions.get("timeout", {})
        port = url.port or 80
        conn = self._connection(url.host, port, timeouts.get("connect"))
        try:
            response = self._exchange(conn, request, timeouts)
        except BaseException:
            self._drop(conn)
            raise
        return response

    def _exchange(self, conn: _Connection, request: httpx.Request, timeouts) -> httpx.Response:
        content = request.read()  # a streamed body is read whole: sent with its length
        lines = [b"%s %s HTTP/1.1" % (request.method.encode(), request.url.raw_path)]
        lines += [
            b"%s: %s" % (k, v)
            for k, v in request.headers.raw
            if k.lower() not in (b"transfer-encoding", b"content-length")
        ]
        if content or request.method in _BODY_METHODS:
            lines.append(b"Content-Length: %d" % len(content))
        message = b"\r\n".join(lines) + b"\r\n\r\n" + content
        sock = conn.sock
        sock.settimeout(timeouts.get("write"))
        try:
            sock.sendall(message)
        except TimeoutError as exc:
            raise httpx.WriteTimeout(f"request not sent within the write timeout ({exc})") from exc
        except OSError as exc:
            raise httpx.WriteError(str(exc)) from exc
        sock.settimeout(timeouts.get("read"))
        while True:  # skip interim (1xx) answers
            line, _, block = conn.read_until(b"\r\n\r\n", MAX_HEADER_BYTES).partition(b"\r\n")
            status, version = _head(line)
            headers = _headers(block)
            if not 100 <= status < 200:
                break
        fields = {k.lower(): v for k, v in headers}
        keep = version == b"HTTP/1.1" and b"close" not in _tokens(fields.get(b"connection"))
        coding = _tokens(fields.get(b"transfer-encoding"))
        if request.method == "HEAD" or status in _NO_BODY:
            body = b""
        elif coding:
            if coding[-1] != b"chunked":  # RFC 9112 6.3: the body then ends with the connection
                body, keep = conn.read_to_end(), False
            else:
                body = conn.read_chunked()
        elif (n := _length(headers)) is not None:
            body = conn.read_exactly(n)
        else:
            body, keep = conn.read_to_end(), False
        if not keep:
            self._drop(conn)
        return httpx.Response(
            status,
            headers=headers,
            stream=httpx.ByteStream(body),  # not content=: that would add a Content-Length
            request=request,
            extensions={"http_version": version},
        )

    def close(self) -> None:
        with self._lock:
            conns, self._open = list(self._open), set()
        for conn in conns:
            conn.close()
        self._local = threading.local()
