"""The client's lean HTTP/1.1 transport (client.wire) against httpx's own transport.

A scripted server on 127.0.0.1 answers each request with given bytes; every answer that
is valid HTTP must come out of :class:`KeepAliveTransport` exactly as out of
``httpx.HTTPTransport`` (status, headers, body), which is the independent reference.
Broken answers, timeouts, refused connections and closed kept-alive connections must
raise httpx's exceptions, and no request may be sent twice.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import httpx
import pytest

from client.http import ServiceLookup, ServiceTimeout, ServiceUnreachable
from client.wire import MAX_HEADER_BYTES, KeepAliveTransport


class Scripted:
    """An HTTP server answering request k (in arrival order) with ``answers[k]`` (bytes).

    An answer may be a callable of the socket, for answers that stall. After answer k the
    connection is closed if ``close_after`` holds k. One thread per connection.
    """

    def __init__(self, answers, close_after=()):
        self.answers, self.close_after = list(answers), set(close_after)
        self.requests: list[bytes] = []
        self.connections = 0
        self.lock = threading.Lock()
        self.closed = threading.Semaphore(0)  # released once per connection the server closed
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        threading.Thread(target=self._accept, daemon=True).start()

    @staticmethod
    def _read_request(conn, buf: bytes) -> tuple[bytes | None, bytes]:
        while b"\r\n\r\n" not in buf:
            data = conn.recv(65536)
            if not data:
                return None, b""
            buf += data
        head, _, rest = buf.partition(b"\r\n\r\n")
        n = 0
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                n = int(value)
        while len(rest) < n:
            rest += conn.recv(65536)
        return head + b"\r\n\r\n" + rest[:n], rest[n:]

    def _accept(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            with self.lock:
                self.connections += 1
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn):
        try:
            self._answer_all(conn)
        finally:
            conn.close()
            self.closed.release()

    def _answer_all(self, conn):
        buf = b""
        while True:
            request, buf = self._read_request(conn, buf)
            if request is None:
                return
            with self.lock:
                if not self.answers:
                    return
                k = len(self.requests)
                self.requests.append(request)
                answer = self.answers.pop(0)
            answer(conn) if callable(answer) else conn.sendall(answer)
            if k in self.close_after:
                return

    def wait_closed(self, n: int = 1) -> None:
        """Until the server has closed ``n`` connections (its FIN is then on the way)."""
        for _ in range(n):
            assert self.closed.acquire(timeout=5), "the server did not close the connection"

    def close(self):
        self.sock.close()


@contextlib.contextmanager
def serving(answers, close_after=()):
    """A scripted server and a lean transport, both closed at the end."""
    server, transport = Scripted(answers, close_after), KeepAliveTransport()
    try:
        yield server, transport
    finally:
        transport.close()
        server.close()


def _request(url: str, method: str = "GET", content: bytes | None = None, timeout=2.0):
    return httpx.Request(
        method,
        url + "/x",
        content=content,
        extensions={"timeout": httpx.Timeout(timeout).as_dict()},
    )


def _exchange(transport, url, **kw):
    response = transport.handle_request(_request(url, **kw))
    response.read()
    return response.status_code, list(response.headers.multi_items()), response.content


VALID = {
    "content-length": b"HTTP/1.1 200 OK\r\nContent-Length: 5\r\nX-A: 1\r\n\r\nhello",
    "empty body": b"HTTP/1.1 200 OK\r\nContent-Length: 0\r\n\r\n",
    "chunked with trailers": (
        b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n"
        b"5;ext=1\r\nhello\r\n6\r\n world\r\n0\r\nX-Trailer: t\r\n\r\n"
    ),
    "no framing, read to close": b"HTTP/1.1 200 OK\r\nConnection: close\r\n\r\nuntil the end",
    "204": b"HTTP/1.1 204 No Content\r\nX-B: 2\r\n\r\n",
    "interim 100 then 422": (
        b"HTTP/1.1 100 Continue\r\n\r\n"
        b"HTTP/1.1 422 Unprocessable\r\nContent-Length: 2\r\nContent-Type: a/b\r\n\r\n{}"
    ),
    "HTTP/1.0": b"HTTP/1.0 200 OK\r\nContent-Length: 3\r\n\r\nabc",
    "odd header spacing": b"HTTP/1.1 200 OK\r\nX-C:   spaced  \r\nContent-Length: 1\r\n\r\nz",
    "304 naming a length": b"HTTP/1.1 304 Not Modified\r\nContent-Length: 9\r\n\r\n",
    "close among other tokens": (
        b"HTTP/1.1 200 OK\r\nConnection: keep-alive, Close\r\nContent-Length: 1\r\n\r\nq"
    ),
    "no reason phrase": b"HTTP/1.1 200\r\nContent-Length: 2\r\n\r\nok",
}
# answers after which the server closes the connection (as the answer announces)
CLOSES = {"no framing, read to close", "HTTP/1.0", "close among other tokens"}


@pytest.mark.parametrize("name", list(VALID))
def test_a_valid_answer_reads_as_httpx_reads_it(name):
    """Each answer, then a second one on the same connection where the first keeps it."""
    got, connections = {}, {}
    follow = VALID["content-length"]
    for key, transport in (("lean", KeepAliveTransport()), ("httpx", httpx.HTTPTransport())):
        server = Scripted([VALID[name], follow], close_after=[0] if name in CLOSES else [])
        try:
            got[key] = [
                _exchange(transport, server.url, method="POST", content=b'{"a": 1}'),
                _exchange(transport, server.url),
            ]
            assert server.requests[0].endswith(b'{"a": 1}')
            connections[key] = server.connections
        finally:
            transport.close()
            server.close()
    assert got["lean"] == got["httpx"]
    assert connections["lean"] == connections["httpx"]


def test_a_repeated_equal_length_frames_the_body():
    twice = b"HTTP/1.1 200 OK\r\nContent-Length: 1\r\nContent-Length: 1\r\n\r\nr"
    with serving([twice, VALID["content-length"]]) as (server, t):
        assert _exchange(t, server.url)[2] == b"r"
        assert _exchange(t, server.url)[2] == b"hello" and server.connections == 1


def test_a_streamed_request_body_is_sent_whole_with_its_length():
    with serving([VALID["content-length"], VALID["content-length"]]) as (server, t):
        chunks = (b"ab", b"cd", b"")
        request = httpx.Request(
            "POST",
            server.url + "/x",
            content=iter(chunks),
            extensions=_request(server.url).extensions,
        )
        assert b"transfer-encoding" in {k.lower() for k, _ in request.headers.raw}
        response = t.handle_request(request)
        response.read()
        assert response.content == b"hello"
        sent = server.requests[0].lower()
        assert b"content-length: 4\r\n" in sent and b"transfer-encoding" not in sent
        assert sent.endswith(b"\r\n\r\nabcd")
        _exchange(t, server.url, method="POST")  # an empty POST names its length 0
        assert b"content-length: 0\r\n" in server.requests[1].lower()


def test_the_connections_of_ended_threads_are_closed():
    ok = VALID["content-length"]
    with serving([ok] * 4) as (server, t):
        for _ in range(3):
            worker = threading.Thread(target=lambda: _exchange(t, server.url))
            worker.start()
            worker.join(5)
        _exchange(t, server.url)  # a new connection closes those of the ended threads
        server.wait_closed(3)  # and the server sees them end


def test_a_head_answer_has_no_body_though_it_names_a_length():
    with serving([b"HTTP/1.1 200 OK\r\nContent-Length: 5\r\n\r\n", VALID["204"]]) as (server, t):
        assert _exchange(t, server.url, method="HEAD")[2] == b""
        assert _exchange(t, server.url)[0] == 204  # the connection was still in step
        assert server.connections == 1


def test_a_chunked_answer_with_trailers_leaves_the_connection_in_step():
    with serving([VALID["chunked with trailers"], VALID["content-length"]]) as (server, t):
        assert _exchange(t, server.url)[2] == b"hello world"
        assert _exchange(t, server.url)[2] == b"hello"
        assert server.connections == 1  # the trailers were read, nothing was left over


def test_a_kept_alive_connection_is_reused_and_its_requests_are_sent_once():
    ok = VALID["content-length"]
    with serving([ok, ok, ok]) as (server, t):
        for _ in range(3):
            assert _exchange(t, server.url)[2] == b"hello"
        assert server.connections == 1 and len(server.requests) == 3


def test_a_connection_the_server_closed_while_idle_is_replaced_before_sending():
    ok = VALID["content-length"]
    # the server closes after the first answer, silently
    with serving([ok, ok], close_after=[0]) as (server, t):
        assert _exchange(t, server.url)[2] == b"hello"
        server.wait_closed()
        time.sleep(0.01)  # loopback: the FIN is in the socket once close() returned
        assert _exchange(t, server.url)[2] == b"hello"
        assert server.connections == 2 and len(server.requests) == 2


def test_connection_close_in_an_answer_closes_the_connection():
    close = b"HTTP/1.1 200 OK\r\nConnection: close\r\nContent-Length: 1\r\n\r\na"
    with serving([close, VALID["content-length"]], close_after=[0]) as (server, t):
        assert _exchange(t, server.url)[2] == b"a"
        assert _exchange(t, server.url)[2] == b"hello"
        assert server.connections == 2


BROKEN = {
    "not HTTP": b"SMTP ready\r\n\r\n",
    "status not three digits": b"HTTP/1.1 20 OK\r\n\r\n",
    "header without a colon": b"HTTP/1.1 200 OK\r\nbroken\r\n\r\n",
    "body cut short": b"HTTP/1.1 200 OK\r\nContent-Length: 10\r\n\r\nshort",
    "bad length": b"HTTP/1.1 200 OK\r\nContent-Length: ten\r\n\r\n",
    "negative length": b"HTTP/1.1 200 OK\r\nContent-Length: -1\r\n\r\n",
    "bad chunk size": b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n",
    "chunk without CRLF": b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n1\r\nab",
    "headers cut short": b"HTTP/1.1 200 OK\r\nContent-Len",
    "headers too long": b"HTTP/1.1 200 OK\r\nX: " + b"a" * (MAX_HEADER_BYTES + 10),
    "four-digit status": b"HTTP/1.1 2000 OK\r\nContent-Length: 0\r\n\r\n",
    "signed length": b"HTTP/1.1 200 OK\r\nContent-Length: +5\r\n\r\nhello",
    "underscored length": b"HTTP/1.1 200 OK\r\nContent-Length: 1_0\r\n\r\n",
    "two lengths": b"HTTP/1.1 200 OK\r\nContent-Length: 1\r\nContent-Length: 2\r\n\r\nab",
    "0x chunk size": b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n0x5\r\nhello\r\n",
    "space before the colon": b"HTTP/1.1 200 OK\r\nX-D : 1\r\nContent-Length: 0\r\n\r\n",
}


@pytest.mark.parametrize("name", list(BROKEN))
def test_a_broken_answer_is_a_protocol_error_and_drops_the_connection(name):
    with serving([BROKEN[name], VALID["content-length"]], close_after=[0]) as (server, t):
        with pytest.raises(httpx.RemoteProtocolError):
            _exchange(t, server.url)
        assert _exchange(t, server.url)[2] == b"hello"  # a fresh connection, in step
        assert server.connections == 2


def test_an_answer_that_never_comes_is_a_read_timeout_within_the_timeout():
    with serving([lambda conn: time.sleep(1.0)]) as (server, t):
        t0 = time.perf_counter()
        with pytest.raises(httpx.ReadTimeout):
            _exchange(t, server.url, timeout=0.1)
        assert 0.09 < time.perf_counter() - t0 < 0.6


def test_a_refused_connection_is_a_connect_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, never listening: refused
        with pytest.raises(httpx.ConnectError):
            _exchange(KeepAliveTransport(), f"http://127.0.0.1:{port}")


def test_https_is_refused_by_the_lean_transport_and_left_to_httpx():
    with pytest.raises(httpx.UnsupportedProtocol):
        KeepAliveTransport().handle_request(httpx.Request("GET", "https://127.0.0.1:1/x"))
    with (
        ServiceLookup("https://127.0.0.1:1") as secure,
        ServiceLookup("http://127.0.0.1:1") as plain,
    ):
        assert isinstance(secure._transport, httpx.HTTPTransport)
        assert isinstance(plain._transport, KeepAliveTransport)


def test_threads_get_their_own_connections():
    ok = VALID["content-length"]
    with serving([ok, ok, ok]) as (server, t):
        results = []
        results.append(_exchange(t, server.url)[2])
        worker = threading.Thread(target=lambda: results.append(_exchange(t, server.url)[2]))
        worker.start()
        worker.join(5)
        results.append(_exchange(t, server.url)[2])  # the main thread's own, kept alive
        assert results == [b"hello"] * 3 and server.connections == 2


def test_the_client_retries_connect_errors_and_maps_timeouts():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with (
            ServiceLookup(f"http://127.0.0.1:{port}", retries=2, backoff=0.001) as look,
            pytest.raises(ServiceUnreachable, match="after 3 attempts"),
        ):
            look.library_info()
    server = Scripted([lambda conn: time.sleep(1.0)])
    try:
        with ServiceLookup(server.url, timeout=0.1, retries=3) as look:
            with pytest.raises(ServiceTimeout):
                look.library_info()
        assert len(server.requests) == 1  # a timeout is not retried
    finally:
        server.close()
