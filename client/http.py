"""A typed client of the trajectory service, with the interface of the in-process lookup.

:class:`ServiceLookup` answers :meth:`query`, :meth:`trajectories` and :meth:`answer` like
:class:`trajlib.StanceLookup`, returning the same types (:class:`trajlib.LookupResult`,
:class:`trajlib.Trajectory`, :class:`trajlib.StanceAnswer`), built from the same node data
the service's lookup produced: a simulator cannot tell a served answer from a local one.
:class:`AsyncServiceLookup` is the same over ``httpx.AsyncHTTPTransport``.

Only httpx and trajlib are needed (orjson is used when installed).

Behaviour on the wire:

* requests go straight to an httpx transport (``handle_request``), not through
  ``httpx.Client``: no proxy from the environment, no auth from the URL, no cookies,
  redirects or default headers (the service uses none of them). For ``http://`` the
  transport is :class:`client.wire.KeepAliveTransport`, one kept-alive HTTP/1.1
  connection per thread with none of httpcore's pool and h11 machinery; ``https://``
  uses ``httpx.HTTPTransport``;
* every request has an explicit timeout (``timeout``, s, > 0, for connect, read, write
  and the connection pool; settable on a live client);
* connect errors and 503 answers are retried up to ``retries`` times, with exponential
  backoff from ``backoff`` s (a 503's ``Retry-After`` is honoured up to
  ``MAX_RETRY_AFTER``); nothing else is retried;
* a problem document becomes the exception of its type (:data:`PROBLEM_EXCEPTIONS`);
  the lookup's own problems are raised as subclasses of trajlib's lookup errors, so
  ``except trajlib.OutsideGridError`` catches a served and a local refusal alike.

Exceptions::

    ServiceError
    ├── ServiceUnreachable      no connection after the retries
    ├── ServiceTimeout          no answer within the timeout
    ├── ProtocolError           an answer that is not what the service documents
    └── ProblemError            a problem document; one subclass per type:
        ├── OutsideGrid (trajlib.OutsideGridError)
        ├── UnconvergedCell (trajlib.UnconvergedCellError)
        ├── Infeasible (trajlib.InfeasibleCellError)
        ├── SolveFailed (trajlib.OnlineSolveError)
        ├── InvalidParameter (trajlib.ParameterError)
        ├── InvalidRequest, BodyTooLarge, UnsupportedMediaType, NotFound,
        ├── MethodNotAllowed, NotReady, Overloaded, InternalError
        └── Unauthorized, ReloadRefused       (the admin endpoint)
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np

import trajlib as tl
from trajlib.model.params import real

from .arrays import ARRAYS, unpack
from .protocol import API_PREFIX, JSON, PROBLEMS, slug_of
from .wire import KeepAliveTransport

try:  # faster decoding when available; the client does not require it
    import orjson

    _loads = orjson.loads
except ImportError:  # pragma: no cover - exercised only without the server extra
    _loads = json.loads

__all__ = [
    "ServiceLookup",
    "AsyncServiceLookup",
    "FlightAnswer",
    "ServiceError",
    "ServiceUnreachable",
    "ServiceTimeout",
    "ProtocolError",
    "ProblemError",
    "PROBLEM_EXCEPTIONS",
    "DEFAULT_TIMEOUT",
]

DEFAULT_TIMEOUT = 1.0  # s, connect + read + write of one request
DEFAULT_RETRIES = 2  # extra attempts on connect errors and 503s
DEFAULT_BACKOFF = 0.05  # s, first wait between attempts (doubles each time)
MAX_RETRY_AFTER = 2.0  # s, longest Retry-After honoured


class ServiceError(Exception):
    """Base class of the client's errors."""


class ServiceUnreachable(ServiceError):
    """No connection to the service after the bounded retries."""


class ServiceTimeout(ServiceError):
    """The service did not answer within the timeout."""


class ProtocolError(ServiceError):
    """The service answered something it does not document."""


class ProblemError(ServiceError):
    """The service answered with a problem document.

    Attributes
    ----------
    problem : dict
        The whole document (type, title, status, detail, and field/value/allowed, ...).
    status : int
    slug : str
    """

    def __init__(self, problem: dict):
        self.problem = problem
        self.status = int(problem.get("status", 0))
        self.slug = slug_of(problem.get("type", ""))
        Exception.__init__(self, f"[{self.status} {self.slug}] {problem.get('detail', '')}")


class OutsideGrid(ProblemError, tl.OutsideGridError):
    def __init__(self, problem: dict):
        ProblemError.__init__(self, problem)
        self.axis = str(problem.get("field", "")).removeprefix("point.")
        self.value, self.index = problem.get("value"), problem.get("index")
        self.bounds = problem.get("allowed")


class UnconvergedCell(ProblemError, tl.UnconvergedCellError):
    def __init__(self, problem: dict):
        ProblemError.__init__(self, problem)
        self.cell = tuple(problem.get("cell") or ())
        self.index = problem.get("index")


class Infeasible(ProblemError, tl.InfeasibleCellError):
    def __init__(self, problem: dict):
        ProblemError.__init__(self, problem)
        self.cell = tuple(problem.get("cell") or ())
        self.index, self.margins = problem.get("index"), {}


class SolveFailed(ProblemError, tl.OnlineSolveError):
    def __init__(self, problem: dict):
        ProblemError.__init__(self, problem)
        self.status_name, self.detail = None, problem.get("detail", "")


class InvalidParameter(ProblemError, tl.ParameterError):
    def __init__(self, problem: dict):
        ProblemError.__init__(self, problem)
        self.field, self.value = problem.get("field"), problem.get("value")
        self.reason = problem.get("allowed")


class InvalidRequest(ProblemError):
    pass


class BodyTooLarge(ProblemError):
    pass


class UnsupportedMediaType(ProblemError):
    pass


class NotFound(ProblemError):
    pass


class MethodNotAllowed(ProblemError):
    pass


class NotReady(ProblemError):
    pass


class Overloaded(ProblemError):
    pass


class InternalError(ProblemError):
    pass


class Unauthorized(ProblemError):
    pass


class ReloadRefused(ProblemError):
    pass


PROBLEM_EXCEPTIONS: dict[str, type[ProblemError]] = {
    "invalid-request": InvalidRequest,
    "invalid-parameter": InvalidParameter,
    "outside-grid": OutsideGrid,
    "unconverged-cell": UnconvergedCell,
    "infeasible": Infeasible,
    "solve-failed": SolveFailed,
    "body-too-large": BodyTooLarge,
    "unsupported-media-type": UnsupportedMediaType,
    "not-found": NotFound,
    "method-not-allowed": MethodNotAllowed,
    "not-ready": NotReady,
    "overloaded": Overloaded,
    "internal": InternalError,
    "unauthorized": Unauthorized,
    "reload-refused": ReloadRefused,
}
assert set(PROBLEM_EXCEPTIONS) == set(PROBLEMS), "every problem type needs its exception"


@dataclass(frozen=True)
class FlightAnswer:
    """A served flight plan: duration (s), touchdown angle (rad), samples and channels."""

    duration: float
    gamma_d: float
    touchdown: tl.TouchdownState
    dgamma_td: float
    t: np.ndarray
    channels: dict[str, np.ndarray]


# --- requests and answers, shared by the sync and async clients -------------------------


class _Codec:
    """Builds request bodies and turns answers into trajlib objects."""

    def __init__(self):
        self.info: dict | None = None
        self.params: tl.HopperParams | None = None
        self.axis_names: tuple[str, ...] = ()

    def set_info(self, info: dict) -> None:
        self.info = info
        self.params = tl.HopperParams(**{k: v["value"] for k, v in info["params"].items()})
        self.axis_names = tuple(a["name"] for a in info["axes"])

    def point(self, point) -> dict[str, float]:
        if isinstance(point, dict):
            return {k: float(v) for k, v in point.items()}
        row = np.asarray(point, dtype=float).ravel()
        if row.size != len(self.axis_names):
            raise tl.ParameterError(
                "point", row.shape, f"is expected to have {len(self.axis_names)} values"
            )
        return dict(zip(self.axis_names, row.tolist(), strict=True))

    def points(self, points) -> list[dict[str, float]]:
        if isinstance(points, dict):
            return [self.point(points)]
        if isinstance(points, list | tuple) and points and isinstance(points[0], dict):
            return [self.point(p) for p in points]
        arr = np.atleast_2d(np.asarray(points, dtype=float))
        return [self.point(r) for r in arr]

    def query_body(self, point, dpsi0, psi0, liftoff_shift, require_feasible, solve_online):
        """The body of a one-point query that asks for the plan's node data."""
        return {
            "point": self.point(point),
            "psi0": float(psi0),
            "liftoff_shift": float(liftoff_shift),
            **self.options(dpsi0=None if dpsi0 is None else float(dpsi0)),
            "channels": ["l"],
            "require_feasible": bool(require_feasible),
            "solve_online": bool(solve_online),
            "include_nodes": True,
        }

    @staticmethod
    def options(**kw) -> dict:
        return {k: v for k, v in kw.items() if v is not None}

    def answer(self, body: dict, batch: bool) -> tl.StanceAnswer:
        try:
            nodes = body["nodes"]
            take = (
                (lambda v: np.asarray(v, dtype=float))
                if batch
                else (lambda v: np.asarray(v, dtype=float)[None])
            )
            flat = take(nodes["flat"])  # (m, 2, 4, N)
            channels = {k: take(v) for k, v in body["channels"].items() if v is not None}
            margins = {k: _floats(v, batch) for k, v in body["margins"].items()}
            cell_margins = {k: _floats(v, batch) for k, v in body["cell_margins"].items()}
            est = body["error_estimate"]
            if batch:
                error = np.stack([_floats(est[c], True) for c in tl.ERROR_CHANNELS], axis=1)
            else:
                error = np.array([[_nan(est.get(c)) for c in tl.ERROR_CHANNELS]])
            cell = body["cell"]
            feasible = np.atleast_1d(np.asarray(body["feasible"], dtype=bool))
            return tl.StanceAnswer(
                duration=np.atleast_1d(np.asarray(body["duration"], dtype=float)),
                t=take(body["t"]),
                channels=channels,
                cell=None if cell is None else np.atleast_2d(np.asarray(cell, dtype=np.intp)),
                feasible=feasible,
                margins=margins,
                cell_margins=cell_margins,
                error=error,
                s_nodes=np.asarray(nodes["s"], dtype=float),
                flat_nodes=flat,
                psi_nodes=take(nodes["psi"]),
                psi0=np.atleast_1d(np.asarray(nodes["psi0"], dtype=float)),
                passed=feasible,
                source=body["source"],
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"unexpected stance answer ({type(exc).__name__}: {exc})") from exc

    def result(self, a: tl.StanceAnswer) -> tl.LookupResult:
        return tl.LookupResult(
            a.trajectory(0, self.params),
            None if a.cell is None else tuple(int(c) for c in a.cell[0]),
            a.error_estimate(0),
            feasible=bool(a.feasible[0]),
            margins={k: float(v[0]) for k, v in a.cell_margins.items()},
            sample_margins={k: float(v[0]) for k, v in a.margins.items()},
        )

    @staticmethod
    def flight(body: dict) -> FlightAnswer:
        try:
            td = body["touchdown"]
            return FlightAnswer(
                float(body["duration"]),
                float(body["gamma_d"]),
                tl.TouchdownState(td["gamma"], td["dx"], td["dy"]),
                float(body["dgamma_td"]),
                np.asarray(body["t"], dtype=float),
                {k: np.asarray(v, dtype=float) for k, v in body["channels"].items()},
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"unexpected flight answer ({type(exc).__name__}: {exc})") from exc


def _nan(v) -> float:
    return np.nan if v is None else float(v)


def _floats(v, batch: bool) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(v if batch else [v], dtype=object))
    return np.array([_nan(x) for x in arr], dtype=float)


def _decode(response: httpx.Response) -> Any:
    media = response.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    try:
        if media == ARRAYS:
            return unpack(response.content, _loads)
        return _loads(response.content)
    except ValueError as exc:  # LayoutError is a ValueError
        raise ProtocolError(
            f"answer is not {media or 'JSON'} ({exc}); status {response.status_code}"
        ) from exc


def _raise_for_problem(response: httpx.Response) -> None:
    if response.status_code < 400:
        return
    body = _decode(response)
    if not isinstance(body, dict) or "type" not in body:
        raise ProtocolError(f"status {response.status_code} without a problem document")
    cls = PROBLEM_EXCEPTIONS.get(slug_of(body["type"]), ProblemError)
    raise cls(body)


def _encode(body: dict | None, accept: dict) -> tuple[str | None, dict]:
    if body is None:
        return None, accept
    return json.dumps(body, allow_nan=False), {"content-type": JSON, **accept}


def _transport_failed(exc: httpx.TransportError, attempt: int, retries: int, url) -> None:
    """A connect error may be retried (returns None); anything else raises at once."""
    if isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout):
        if attempt < retries:
            return None
        raise ServiceUnreachable(
            f"cannot connect to {url} after {attempt + 1} attempts ({type(exc).__name__}: {exc})"
        ) from exc
    if isinstance(exc, httpx.TimeoutException):
        raise ServiceTimeout(f"no answer within the timeout ({exc})") from exc
    raise ServiceUnreachable(f"transport error ({type(exc).__name__}: {exc})") from exc


def _final(response: httpx.Response | None, attempt: int, retries: int) -> bool:
    """Whether ``response`` is the answer (not a connect error or a 503 left to retry)."""
    return response is not None and (response.status_code != 503 or attempt == retries)


def _answer(response: httpx.Response) -> Any:
    _raise_for_problem(response)
    return _decode(response)


def _retry_wait(attempt: int, backoff: float, response: httpx.Response | None) -> float:
    wait = backoff * 2**attempt
    if response is not None and "retry-after" in response.headers:
        try:
            wait = max(wait, min(float(response.headers["retry-after"]), MAX_RETRY_AFTER))
        except ValueError:
            pass
    return wait


# --- the clients --------------------------------------------------------------------------


class _Client:
    """What both clients hold: the retry policy, an httpx transport and the codec.

    Requests go straight to the transport (``handle_request``, httpx's public transport
    interface), past ``httpx.Client``'s cookie, auth, redirect and event-hook layers,
    which the service does not use: that is about 300 Python calls less per query. The
    transport keeps one kept-alive connection per thread of use; the sync client's
    default for ``http://`` is the lean :class:`~client.wire.KeepAliveTransport`.
    """

    _TRANSPORT: type = httpx.HTTPTransport  # for https; http gets the lean one below
    _LEAN: type | None = KeepAliveTransport

    def __init__(
        self,
        base_url: str,
        *,
        timeout: float = DEFAULT_TIMEOUT,
        retries: int = DEFAULT_RETRIES,
        backoff: float = DEFAULT_BACKOFF,
        transport=None,
        arrays: bool = True,
    ):
        self.retries, self.backoff = int(retries), float(backoff)
        # Stance answers in the binary layout where the service has it, else JSON.
        self._accept = {"accept": f"{ARRAYS}, {JSON};q=0.5" if arrays else JSON}
        self.base_url = httpx.URL(str(base_url).rstrip("/"))
        if self.base_url.scheme not in ("http", "https") or not self.base_url.host:
            raise tl.ParameterError("base_url", str(base_url), "must be an http(s) URL")
        self.timeout = timeout
        if transport is None:
            lean = self._LEAN is not None and self.base_url.scheme == "http"
            transport = self._LEAN() if lean else self._TRANSPORT()
        self._transport = transport
        self._urls: dict[str, httpx.URL] = {}
        self._codec = _Codec()

    @property
    def timeout(self) -> float:
        """Timeout of every request (connect, read, write and pool), s."""
        return self._timeout

    @timeout.setter
    def timeout(self, value: float) -> None:
        seconds = real("timeout", value)
        if not seconds > 0:
            raise tl.ParameterError("timeout", value, "must be > 0 s")
        self._timeout = seconds
        self._extensions = {"timeout": httpx.Timeout(seconds).as_dict()}

    def _build(self, method: str, path: str, content: str | None, headers) -> httpx.Request:
        url = self._urls.get(path)
        if url is None:
            url = self._urls[path] = httpx.URL(str(self.base_url) + path)
        return httpx.Request(
            method, url, content=content, headers=headers, extensions=self._extensions
        )


class ServiceLookup(_Client):
    """Synchronous client of a trajectory service (see the module docstring).

    Parameters
    ----------
    base_url : str
        E.g. ``"http://127.0.0.1:8000"``.
    timeout : float
        Per request, s.
    retries : int
        Extra attempts on connect errors and 503s.
    backoff : float
        First wait between attempts, s.
    transport : httpx.BaseTransport, optional
        A custom transport; default :class:`~client.wire.KeepAliveTransport` for
        ``http://`` and ``httpx.HTTPTransport`` for ``https://``. Requests are sent
        straight to it (see ``_Client``).
    arrays : bool
        Ask for stance answers in the binary layout of :mod:`client.arrays` (raw float64
        arrays, no JSON parsing); a service without it answers JSON, which is read too.

    Examples
    --------
    >>> with ServiceLookup("http://127.0.0.1:8000") as look:      # doctest: +SKIP
    ...     r = look.query({"gamma": 0.09, "dx": 0.4, "dl": -2.45})
    ...     r.trajectory.evaluate([0.0, 0.1], ("F",))
    """

    def __enter__(self) -> ServiceLookup:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._transport.close()

    def _send(self, method: str, path: str, content=None, headers=None) -> httpx.Response:
        response = self._transport.handle_request(self._build(method, path, content, headers))
        try:
            response.read()
        finally:
            response.close()
        return response

    def _request(self, method: str, path: str, body: dict | None = None) -> Any:
        content, headers = _encode(body, self._accept)
        for attempt in range(self.retries + 1):
            try:
                response = self._send(method, path, content, headers)
            except httpx.TransportError as exc:
                response = _transport_failed(exc, attempt, self.retries, self.base_url)
            if _final(response, attempt, self.retries):
                return _answer(response)
            time.sleep(_retry_wait(attempt, self.backoff, response))
        raise AssertionError("unreachable")  # pragma: no cover

    def _ensure_info(self) -> None:
        if self._codec.info is None:
            self._codec.set_info(self._request("GET", f"{API_PREFIX}/library"))

    def library_info(self) -> dict:
        """The served library's metadata (GET /v1/library)."""
        self._ensure_info()
        return self._codec.info

    def ready(self) -> bool:
        """Whether the service answers /readyz with 200 (no retries)."""
        try:
            return self._send("GET", "/readyz").status_code == 200
        except httpx.HTTPError:
            return False

    def answer(
        self,
        points,
        *,
        samples=None,
        times=None,
        channels=None,
        psi0=0.0,
        dpsi0=None,
        liftoff_shift=0.0,
        require_feasible: bool = False,
    ) -> tl.StanceAnswer:
        """Answers at m points in one batch request (see :meth:`trajlib.StanceLookup.answer`)."""
        self._ensure_info()
        pts = self._codec.points(points)
        m = len(pts)
        per = {
            "psi0": np.broadcast_to(np.asarray(psi0, dtype=float), (m,)),
            "liftoff_shift": np.broadcast_to(np.asarray(liftoff_shift, dtype=float), (m,)),
        }
        if dpsi0 is not None:
            per["dpsi0"] = np.broadcast_to(np.asarray(dpsi0, dtype=float), (m,))
        queries = [
            {"point": p, **{k: float(v[i]) for k, v in per.items()}} for i, p in enumerate(pts)
        ]
        body = {
            "queries": queries,
            **self._codec.options(
                samples=samples,
                times=None if times is None else np.asarray(times, dtype=float).tolist(),
                channels=None if channels is None else list(channels),
            ),
            "require_feasible": bool(require_feasible),
            "include_nodes": True,
        }
        return self._codec.answer(self._request("POST", f"{API_PREFIX}/stance/batch", body), True)

    def query(
        self,
        point,
        *,
        dpsi0: float | None = None,
        psi0: float = 0.0,
        liftoff_shift: float = 0.0,
        require_feasible: bool = False,
        solve_online: bool = False,
    ) -> tl.LookupResult:
        """One point, as :meth:`trajlib.StanceLookup.query` (``cell`` is None if solved)."""
        self._ensure_info()
        body = self._codec.query_body(
            point, dpsi0, psi0, liftoff_shift, require_feasible, solve_online
        )
        a = self._codec.answer(self._request("POST", f"{API_PREFIX}/stance", body), False)
        return self._codec.result(a)

    def trajectories(
        self, points, *, dpsi0=None, psi0=0.0, liftoff_shift=0.0
    ) -> list[tl.Trajectory]:
        """Stance trajectories at m points (one batch request)."""
        a = self.answer(
            points, channels=("l",), psi0=psi0, dpsi0=dpsi0, liftoff_shift=liftoff_shift
        )
        return [a.trajectory(i, self._codec.params) for i in range(a.duration.size)]

    def flight(
        self,
        liftoff: tl.LiftoffState,
        *,
        gait: tl.GaitTarget | None = None,
        gamma_d: float | None = None,
        psi0: float = 0.0,
        dpsi0: float = 0.0,
        samples: int | None = None,
        channels=None,
    ) -> FlightAnswer:
        """The closed-form flight plan from ``liftoff`` (POST /v1/flight)."""
        body = _flight_body(liftoff, gait, gamma_d, psi0, dpsi0, samples, channels)
        return _Codec.flight(self._request("POST", f"{API_PREFIX}/flight", body))


class AsyncServiceLookup(_Client):
    """The asynchronous variant of :class:`ServiceLookup` for one-point queries.

    Same parameters (``transport`` an ``httpx.AsyncBaseTransport``); :meth:`query` only
    (the batch, trajectory and flight calls are on the sync client).
    """

    _TRANSPORT = httpx.AsyncHTTPTransport
    _LEAN = None

    async def __aenter__(self) -> AsyncServiceLookup:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._transport.aclose()

    async def _send(self, method: str, path: str, content=None, headers=None) -> httpx.Response:
        request = self._build(method, path, content, headers)
        response = await self._transport.handle_async_request(request)
        try:
            await response.aread()
        finally:
            await response.aclose()
        return response

    async def _request(self, method: str, path: str, body: dict | None = None) -> Any:
        content, headers = _encode(body, self._accept)
        for attempt in range(self.retries + 1):
            try:
                response = await self._send(method, path, content, headers)
            except httpx.TransportError as exc:
                response = _transport_failed(exc, attempt, self.retries, self.base_url)
            if _final(response, attempt, self.retries):
                return _answer(response)
            await asyncio.sleep(_retry_wait(attempt, self.backoff, response))
        raise AssertionError("unreachable")  # pragma: no cover

    async def _ensure_info(self) -> None:
        if self._codec.info is None:
            self._codec.set_info(await self._request("GET", f"{API_PREFIX}/library"))

    async def query(
        self,
        point,
        *,
        dpsi0: float | None = None,
        psi0: float = 0.0,
        liftoff_shift: float = 0.0,
        require_feasible: bool = False,
        solve_online: bool = False,
    ) -> tl.LookupResult:
        """As :meth:`ServiceLookup.query`."""
        await self._ensure_info()
        body = self._codec.query_body(
            point, dpsi0, psi0, liftoff_shift, require_feasible, solve_online
        )
        a = self._codec.answer(await self._request("POST", f"{API_PREFIX}/stance", body), False)
        return self._codec.result(a)


def _flight_body(liftoff, gait, gamma_d, psi0, dpsi0, samples, channels) -> dict:
    lo = {
        "gamma": liftoff.gamma,
        "dgamma": liftoff.dgamma,
        "dx": liftoff.dx,
        "dy": liftoff.dy,
        "ddgamma": liftoff.ddgamma,
    }
    if liftoff.y is not None:
        lo["y"] = liftoff.y
    body: dict = {"liftoff": lo, "psi0": float(psi0), "dpsi0": float(dpsi0)}
    if gait is not None:
        body["gait"] = {"dx": gait.dx, "apex": gait.apex}
    if gamma_d is not None:
        body["gamma_d"] = float(gamma_d)
    if samples is not None:
        body["samples"] = int(samples)
    if channels is not None:
        body["channels"] = list(channels)
    return body
