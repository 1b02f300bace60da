"""The stance fast path (server.fastpath) answers exactly what the FastAPI route answers.

Two apps over the same library, one with the fast path and one without, get the same
requests: valid ones (answered by the fast path) and refused ones (passed on to the
route). Status, body bytes and the checksum header must be identical.
"""

from __future__ import annotations

import asyncio

import orjson
import pytest
from fastapi.testclient import TestClient

from server import ServiceSettings, create_app
from server.fastpath import StanceFastPath
from server.observe import CHECKSUM_HEADER, CHECKSUM_KEY

GOOD = {"gamma": 0.09, "dx": 0.4, "dl": -2.45}
VALID = [
    {"point": GOOD},
    {"point": GOOD, "channels": ["F", "tau", "psi"], "samples": 7},
    {"point": GOOD, "times": [0.0, 0.05, 0.1], "psi0": 0.01, "liftoff_shift": 0.02},
    {"point": GOOD, "include_nodes": True, "channels": ["l"], "dpsi0": 0.3},
    {"point": {"gamma": 0.095, "dx": 0.41, "dl": -2.44}, "require_feasible": False, "samples": 2},
]
REFUSED = [
    {"point": {**GOOD, "gamma": 0.5}},  # outside the grid (schema bound)
    {"point": {**GOOD, "gamma": 0.08, "dx": 0.36}},  # failed cell
    {"point": GOOD, "times": [0.0, 1.0]},  # a time past T
    {"point": {"gamma": 0.105, "dx": 0.44, "dl": -2.41}, "require_feasible": True},
    {"point": {**GOOD, "gamma": 0.08, "dx": 0.36}, "solve_online": True},  # online solve
    {"point": {**GOOD, "gamma": "0.09"}},
    {"point": GOOD, "colour": "red"},
]


@pytest.fixture(scope="module")
def clients(damaged_tiny_library):
    lib = damaged_tiny_library
    fast = TestClient(create_app(ServiceSettings(library=lib)))
    slow = TestClient(create_app(ServiceSettings(library=lib, fast_path=False)))
    return fast, slow


def _middleware(client: TestClient) -> StanceFastPath | None:
    layer = client.app.middleware_stack
    while layer is not None and not isinstance(layer, StanceFastPath):
        layer = getattr(layer, "app", None)
    return layer


def _same(fast, slow, body: bytes, content_type: str = "application/json"):
    headers = {"content-type": content_type}
    a = fast.post("/v1/stance", content=body, headers=headers)
    b = slow.post("/v1/stance", content=body, headers=headers)
    assert a.status_code == b.status_code, (a.text, b.text)
    assert a.content == b.content
    assert a.headers.get("content-type") == b.headers.get("content-type")
    assert a.headers.get(CHECKSUM_HEADER.decode()) == b.headers.get(CHECKSUM_HEADER.decode())
    return a


@pytest.mark.parametrize("request_body", VALID + REFUSED)
def test_fast_path_answers_byte_for_byte_like_the_route(clients, request_body):
    _same(*clients, orjson.dumps(request_body))


def test_fast_path_answers_valid_queries_itself_and_passes_the_rest_on(clients):
    fast, slow = clients
    assert fast.post("/v1/stance", json={"point": GOOD}).status_code == 200
    assert _middleware(slow) is None
    mw = _middleware(fast)
    assert mw is not None
    for body in VALID:
        scope = {"headers": []}
        content, media = mw._answer(scope, orjson.dumps(body), None)
        assert media == "application/json"
        assert orjson.loads(content)["checksum"] == scope[CHECKSUM_KEY]
    for body in REFUSED:
        assert mw._answer({"headers": []}, orjson.dumps(body), None) is None


@pytest.mark.parametrize(
    "body, content_type",
    [
        (orjson.dumps({"point": GOOD}), "text/plain"),
        (orjson.dumps({"point": GOOD}), "application/json; charset=utf-8"),
        (b"{point", "application/json"),
        (b"", "application/json"),
        (b'{"point": {"gamma": NaN, "dx": 0.4, "dl": -2.45}}', "application/json"),
    ],
)
def test_other_content_types_and_broken_bodies_get_the_routes_answer(clients, body, content_type):
    r = _same(*clients, body, content_type)
    assert r.status_code in (200, 415, 422)


def test_a_streamed_body_past_the_limit_gets_the_same_413(damaged_tiny_library):
    apps = [
        TestClient(create_app(ServiceSettings(library=damaged_tiny_library, **kw)))
        for kw in ({"max_body_bytes": 2000}, {"max_body_bytes": 2000, "fast_path": False})
    ]
    payload = orjson.dumps({"point": GOOD, "times": [0.0] * 800})  # over 2000 bytes

    def chunks():  # no content-length: the limit is found while the body streams in
        yield payload[:1500]
        yield payload[1500:]

    answers = [
        c.post("/v1/stance", content=chunks(), headers={"content-type": "application/json"})
        for c in apps
    ]
    assert [a.status_code for a in answers] == [413, 413]
    assert answers[0].content == answers[1].content
    assert answers[0].json()["allowed"] == "<= 2000 bytes"


class _Downstream:
    """The app behind the middleware, recording what reaches it (it answers 204)."""

    def __init__(self):
        self.calls: list[list[dict]] = []

    async def __call__(self, scope, receive, send):
        got = [await receive()]
        while got[-1]["type"] == "http.request" and got[-1].get("more_body"):
            got.append(await receive())
        self.calls.append(got)
        await send({"type": "http.response.start", "status": 204, "headers": []})
        await send({"type": "http.response.body", "body": b""})


def _drive(mw: StanceFastPath, messages: list[dict]) -> list[dict]:
    """Run ``mw`` on one POST /v1/stance with ``messages`` as what the client sends."""
    scope = {
        "type": "http",
        "method": "POST",
        "path": "/v1/stance",
        "headers": [(b"content-type", b"application/json")],
    }
    queue, sent = list(messages), []

    async def receive():
        return queue.pop(0) if queue else {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    asyncio.run(mw(scope, receive, send))
    return sent


def _in_two(body: bytes) -> list[dict]:
    return [
        {"type": "http.request", "body": body[:7], "more_body": True},
        {"type": "http.request", "body": body[7:], "more_body": False},
    ]


def test_valid_queries_never_reach_the_route_and_the_rest_arrive_whole(clients):
    fast, slow = clients
    assert fast.post("/v1/stance", json={"point": GOOD}).status_code == 200
    mw = _middleware(fast)
    down = _Downstream()
    probe = StanceFastPath(down, mw.path, mw.model, mw.holder)
    for body in map(orjson.dumps, VALID):
        sent = _drive(probe, _in_two(body))
        assert not down.calls  # answered here, in two chunks read whole
        assert sent[0]["status"] == 200
        route = slow.post("/v1/stance", content=body, headers={"content-type": "application/json"})
        assert sent[1]["body"] == route.content
    for body in map(orjson.dumps, REFUSED):
        down.calls.clear()
        _drive(probe, _in_two(body))
        (got,) = down.calls
        assert got == [{"type": "http.request", "body": body, "more_body": False}]


def test_a_client_gone_mid_body_reaches_the_route_as_a_disconnect(clients):
    assert clients[0].post("/v1/stance", json={"point": GOOD}).status_code == 200
    mw = _middleware(clients[0])
    down = _Downstream()
    probe = StanceFastPath(down, mw.path, mw.model, mw.holder)
    body = orjson.dumps({"point": GOOD})
    _drive(probe, [{"type": "http.request", "body": body[:7], "more_body": True}])
    (got,) = down.calls
    assert got == [
        {"type": "http.request", "body": body[:7], "more_body": True},
        {"type": "http.disconnect"},
    ]
