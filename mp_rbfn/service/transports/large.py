"""Large REST requests and answers without holding the event loop or the memory of a whole encoding.

The event loop also answers every other client and the health checks, so work proportional to a batch runs
on the core's codec threads (``InferenceCore.off_loop``), split into pieces of a few milliseconds: a C call
such as one ``orjson.dumps`` or one pydantic validation holds the GIL from start to end, so one call over a
100 000-query batch would stall the loop for its whole length even on another thread.

- ``count_queries``: while the body arrives, a cheap upper estimate of its queries, so an oversize batch is
  refused (413) before it is parsed;
- ``parse_queries_json``: the JSON body's envelope with pydantic, its queries in pieces;
- ``stream_json`` / ``stream_raw``: the answer written piece by piece as the client reads it (a 100 000-query
  JSON answer is ~170 MB; whole, it and its copies took ~1 GB).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from typing import Any, TypeVar, cast

import numpy as np
import orjson
from pydantic import BaseModel, TypeAdapter, ValidationError

from mp_rbfn.kernel.errors import BatchTooLargeError, MalformedRequestError
from mp_rbfn.service.core.jsonbody import load_json

PIECE_QUERIES = 4096  # queries validated per step: ~2-5 ms of one C call each
_JSON_PIECE = 1024  # trajectories encoded per step: ~1.7 MB of JSON, a few ms of one orjson call
_RAW_PIECE_BYTES = 4 << 20  # raw answers go out 4 MiB at a time (views of the arrays, no copies)

ModelT = TypeVar("ModelT", bound=BaseModel)
Message = Callable[[Any, Any], str]  # pydantic's errors and the sent rows -> the error's text
Rows = np.ndarray | list[list[float]]  # queries as float64 [N, W], or rows of different widths


def count_queries(chunk: bytes) -> int:
    """Opening brackets and braces in a piece of a JSON body. A valid body of N queries holds at most N + 3 of them
    (the object, the list, one per query, the origin) and no string may hold one (names are [a-z0-9._-]), so
    a total above ``max_queries + 3`` is more queries than the limit, whatever the rest of the body says."""
    return chunk.count(b"[") + chunk.count(b"{")


def refuse_if_too_many(openers: int, max_queries: int) -> None:
    if openers - 3 > max_queries:
        raise BatchTooLargeError(
            f"the body holds about {openers - 3} queries (counted before parsing); the limit is {max_queries}"
        )


def parse_queries_json(model: type[ModelT], body: bytes, max_queries: int, message: Message) -> tuple[ModelT, Rows]:
    """A body of ``model`` (whose ``queries`` field is a list of rows or objects with ``row()``) and its queries as
    float64 [N, W] (rows of different widths: as a list of rows, for the core to name the one that does not fit the
    answering model's fields); the envelope is validated by pydantic as usual, the queries piece by piece.
    ``message`` turns pydantic's errors into the error text (locations as if the body had been validated whole; with
    the sent rows by query index). Blocking.

    The queries array is cut into pieces of ~_JSON_PIECE_BYTES at item ends and each piece parsed, validated and
    converted alone: one ``orjson.loads`` of a 100 000-query body holds the GIL ~250 ms here, most of it in the
    garbage collections its 600 000 new objects trigger. A body this cutting does not understand is parsed whole
    (the same answer, only slower for the other clients)."""
    cut = _cut_queries(body)
    if cut is None:
        return _parse_whole(model, body, max_queries, message)
    head, pieces = cut
    try:
        raw = orjson.loads(head)
    except orjson.JSONDecodeError:
        return _parse_whole(model, body, max_queries, message)
    if not isinstance(raw, dict) or raw.get("queries") != []:
        return _parse_whole(model, body, max_queries, message)
    envelope = _validate(model, raw, message)
    adapter = _queries_adapter(model)
    parts: list[Rows] = []
    done = 0
    for piece in pieces:
        try:
            items = orjson.loads(b"[" + piece + b"]")
        except orjson.JSONDecodeError:
            return _parse_whole(model, body, max_queries, message)
        done += len(items)
        if done > max_queries:  # count the rest (parsed, not validated) to name the batch's size
            rest = sum(len(orjson.loads(b"[" + p + b"]")) for p in pieces[len(parts) + 1 :])
            raise BatchTooLargeError(f"{done + rest} queries in one request; the limit is {max_queries}")
        parts.append(_validated_rows(adapter, items, done - len(items), message))
    return envelope, _joined(parts)


def _joined(parts: list[Rows]) -> Rows:
    if not parts:
        return np.empty((0, 5))
    if all(isinstance(p, np.ndarray) for p in parts) and len({p.shape[1] for p in parts}) == 1:  # type: ignore[union-attr]
        return np.concatenate(parts)
    return [list(row) for part in parts for row in part]


_JSON_PIECE_BYTES = 128 * 1024  # ~3 000 queries of JSON: a few ms to parse, validate and convert
_SPACE = b" \t\r\n"


def _cut_queries(body: bytes) -> tuple[bytes, list[bytes]] | None:
    """(the body with ``"queries": []``, the array's item text in pieces that end at item ends), or None.

    A query is a flat row ``[...]`` or a flat object ``{...}``, so inside the array the first ``]`` or ``}`` after
    any point ends an item; the array ends at the body's last ``]`` (no other value of a valid body holds one).
    A body that breaks these assumptions is invalid anyway, and a piece that does not parse sends it whole to
    orjson, whose error is the answer."""
    key = body.find(b'"queries"')
    if key < 0:
        return None
    colon = _skip(body, key + len(b'"queries"'))
    start = _skip(body, colon + 1) if colon < len(body) and body[colon : colon + 1] == b":" else -1
    end = body.rfind(b"]")
    if start < 0 or start >= len(body) or body[start : start + 1] != b"[" or end <= start:
        return None
    pieces: list[bytes] = []
    pos = _skip(body, start + 1)
    while pos < end:
        target = pos + _JSON_PIECE_BYTES
        if target >= end:
            pieces.append(body[pos:end])
            break
        ends = [i for i in (body.find(b"]", target, end), body.find(b"}", target, end)) if i >= 0]
        if not ends:
            pieces.append(body[pos:end])
            break
        stop = min(ends) + 1
        pieces.append(body[pos:stop])
        after = _skip(body, stop)
        if after >= end:
            break
        if body[after : after + 1] != b",":
            return None
        pos = _skip(body, after + 1)
    return body[:start] + b"[]" + body[end + 1 :], pieces


def _skip(body: bytes, pos: int) -> int:
    while pos < len(body) and body[pos] in _SPACE:
        pos += 1
    return pos


def _validated_rows(adapter: TypeAdapter[list[Any]], items: list[Any], offset: int, message: Message) -> Rows:
    rows: list[list[float]] = []
    for start in range(0, len(items), PIECE_QUERIES):
        try:
            piece = adapter.validate_python(items[start : start + PIECE_QUERIES])
        except ValidationError as exc:
            at = offset + start
            errors = [{**e, "loc": ("queries", at + int(e["loc"][0]), *e["loc"][1:])} for e in exc.errors()]
            sent = {at + i: row for i, row in enumerate(items[start : start + PIECE_QUERIES])}
            raise MalformedRequestError(message(errors, sent)) from None
        rows.extend(q if isinstance(q, list) else q.row() for q in piece)
    widths = {len(row) for row in rows}
    if len(widths) > 1:
        return rows
    return np.asarray(rows, dtype=np.float64).reshape(len(rows), widths.pop() if widths else 5)


def _parse_whole(model: type[ModelT], body: bytes, max_queries: int, message: Message) -> tuple[ModelT, Rows]:
    raw = load_json(body)
    rows = raw.get("queries") if isinstance(raw, dict) else None
    if not isinstance(rows, list):  # not the fast shape: pydantic reports what is wrong
        _validate(model, raw, message)
        raise MalformedRequestError("queries: a list of queries is required")
    if len(rows) > max_queries:  # exact, before any validation
        raise BatchTooLargeError(f"{len(rows)} queries in one request; the limit is {max_queries}")
    envelope = _validate(model, {**raw, "queries": []}, message)
    return envelope, _validated_rows(_queries_adapter(model), rows, 0, message)


@functools.cache
def _queries_adapter(model: type[BaseModel]) -> TypeAdapter[list[Any]]:
    """The validator of a body's ``queries`` field alone (built once: building it takes milliseconds)."""
    return TypeAdapter(cast(Any, model.model_fields["queries"].annotation))


def _validate(model: type[ModelT], raw: Any, message: Message) -> ModelT:
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise MalformedRequestError(
            message(exc.errors(), raw.get("queries") if isinstance(raw, dict) else None)
        ) from None


def stream_json(head: dict[str, Any], arrays: dict[str, np.ndarray], tail: dict[str, Any]) -> Iterator[bytes]:
    """``{**head, **arrays, **tail}`` as JSON, in pieces: the big arrays (first axis = query) _JSON_PIECE rows at a
    time. Non-finite floats are written as null, as orjson writes them. Starlette runs each step on a worker thread."""
    yield orjson.dumps(head)[:-1]  # without its closing brace
    for name, array in arrays.items():
        yield b"," + orjson.dumps(name) + b":["
        for start in range(0, len(array), _JSON_PIECE):
            piece = orjson.dumps(np.ascontiguousarray(array[start : start + _JSON_PIECE]),
                                 option=orjson.OPT_SERIALIZE_NUMPY)  # fmt: skip
            yield (b"," if start else b"") + piece[1:-1]
        yield b"]"
    yield b"," + orjson.dumps(tail, option=orjson.OPT_SERIALIZE_NUMPY)[1:]


def raw_length(arrays: list[np.ndarray]) -> int:
    return sum(a.nbytes for a in arrays)


def stream_raw(arrays: list[np.ndarray]) -> Iterator[memoryview]:
    """The arrays' little-endian bytes back to back, as views of the arrays (no copy on little-endian hosts)."""
    for a in arrays:
        data = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).data.cast("B")
        for start in range(0, len(data), _RAW_PIECE_BYTES):
            yield data[start : start + _RAW_PIECE_BYTES]
