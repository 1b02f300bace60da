"""The stance fast path (server.fastpath) answers exactly what the FastAPI route answers.

Two apps over the same library, one with the fast path and one without, get the same
requests: valid ones (answered by the fast path) and refused ones (passed on to the
route). Status, body bytes and the checksum header must be identical.
"""

from __future__ import annotations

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
        scope = {}
        answer = mw._answer(scope, orjson.dumps(body))
        assert answer is not None and orjson.loads(answer)["checksum"] == scope[CHECKSUM_KEY]
    for body in REFUSED:
        assert mw._answer({}, orjson.dumps(body)) is None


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


def test_a_chunked_body_is_read_whole(clients):
    fast, _ = clients
    payload = orjson.dumps({"point": GOOD, "channels": ["F"]})

    def chunks():
        yield payload[:10]
        yield payload[10:]

    r = fast.post("/v1/stance", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 200 and len(r.json()["channels"]["F"]) > 2
