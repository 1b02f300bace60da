"""The compact binary answer: a JSON header and raw little-endian float64 arrays.

A client that sends ``Accept: application/x-hopper-arrays`` (:data:`ARRAYS`) gets a
stance answer (``/v1/stance``, ``/v1/stance/batch``) in this layout instead of JSON:

====================  ========================================================
bytes                 content
====================  ========================================================
0–3                   the magic ``b"HOPA"``
4–5                   layout version, uint16 little-endian (1)
6–7                   reserved, 0
8–11                  header length H in bytes, uint32 little-endian
12 … 12 + H           the header: the JSON answer, UTF-8, with every float array
                      replaced by ``{"$array": [offset, [shape…]]}``
then                  zero padding to a multiple of 8 bytes from the start
then                  the data: each array's values as float64 little-endian, C order,
                      at ``offset`` bytes from the data's start
====================  ========================================================

The header holds the same fields, with the same units, as the JSON answer
(docs/service.md); only float arrays move to the data block. NaN stays NaN there, where
JSON writes null. Integer and boolean arrays (a batch's ``cell`` and ``feasible``) stay in
the header as lists. One module owns the layout: the service packs with :func:`pack`, the
client unpacks with :func:`unpack`.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

__all__ = ["ARRAYS", "MAGIC", "VERSION", "pack", "unpack", "LayoutError"]

ARRAYS = "application/x-hopper-arrays"
MAGIC = b"HOPA"
VERSION = 1
_PREFIX = struct.Struct("<4sHHI")  # magic, version, reserved, header length
_ALIGN = 8
_F8 = np.dtype("<f8")


class LayoutError(ValueError):
    """Bytes that are not a binary answer of a known version."""


def pack(body: dict, dumps=None) -> bytes:
    """The binary answer of ``body`` (a JSON-ready dict whose float arrays are ndarrays).

    Parameters
    ----------
    body : dict
        As for JSON, with NumPy arrays where the answer has arrays.
    dumps : callable, optional
        ``dict -> bytes`` for the header (default :func:`json.dumps`, UTF-8 encoded).
    """
    chunks: list[bytes] = []
    size = 0

    def walk(v: Any) -> Any:
        nonlocal size
        if isinstance(v, dict):
            return {k: walk(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [walk(x) for x in v]
        if isinstance(v, np.ndarray):
            if v.dtype.kind != "f":
                return v.tolist()
            data = np.ascontiguousarray(v, dtype=_F8).tobytes()
            chunks.append(data)
            offset, size = size, size + len(data)
            return {"$array": [offset, list(v.shape)]}
        if isinstance(v, np.generic):
            return v.item()
        return v

    header = walk(body)
    text = dumps(header) if dumps is not None else json.dumps(header).encode()
    head = _PREFIX.pack(MAGIC, VERSION, 0, len(text)) + text
    return head + bytes(-len(head) % _ALIGN) + b"".join(chunks)


def unpack(data: bytes, loads=json.loads) -> dict:
    """The answer of a binary body, with its arrays as read-only float64 views of ``data``.

    Raises
    ------
    LayoutError
        For a wrong magic, an unknown version, or an array outside the data.
    """
    if len(data) < _PREFIX.size:
        raise LayoutError(f"{len(data)} bytes: too short for a binary answer")
    magic, version, _, n = _PREFIX.unpack_from(data)
    if magic != MAGIC or version != VERSION:
        raise LayoutError(f"not a binary answer of version {VERSION} ({magic!r}, {version})")
    end = _PREFIX.size + n
    start = end + (-end % _ALIGN)
    if start > len(data):
        raise LayoutError("the header runs past the end of the answer")
    try:
        header = loads(data[_PREFIX.size : end])
    except ValueError as exc:
        raise LayoutError(f"the header is not JSON ({exc})") from exc
    block = memoryview(data)[start:]

    def walk(v: Any) -> Any:
        if isinstance(v, dict):
            if set(v) == {"$array"}:
                return _array(block, v["$array"])
            return {k: walk(x) for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x) for x in v]
        return v

    return walk(header)


def _array(block: memoryview, ref) -> np.ndarray:
    try:
        offset, shape = int(ref[0]), tuple(int(s) for s in ref[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise LayoutError(f"a malformed array reference {ref!r}") from exc
    count = int(np.prod(shape, dtype=np.int64))
    if offset < 0 or min(shape, default=0) < 0 or offset + 8 * count > len(block):
        raise LayoutError(f"the array {ref!r} lies outside the data")
    return np.frombuffer(block, dtype=_F8, count=count, offset=offset).reshape(shape)
