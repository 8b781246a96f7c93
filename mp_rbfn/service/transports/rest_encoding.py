"""REST answer and binary request encodings, negotiated with Accept / Content-Type: JSON, raw float32 (every array
back to back, header ``X-Layout``) and .npz; binary requests as raw float32 or .npy."""

from __future__ import annotations

import io
import time
from typing import Any

import numpy as np
import orjson
from fastapi import Request, Response
from fastapi.responses import StreamingResponse

from mp_rbfn.kernel.atomic import npz_bytes
from mp_rbfn.kernel.contract import QUERY_FIELDS
from mp_rbfn.kernel.errors import (
    MalformedRequestError,
    NotAcceptableError,
)
from mp_rbfn.service.core.dataplane import OFF_LOOP_ROWS, InferenceCore, Prediction
from mp_rbfn.service.transports import large
from mp_rbfn.service.transports.schemas import (
    JSON,
    NPY,
    NPZ,
    RAW,
)

_RESPONSE_TYPES = (JSON, RAW, NPZ)  # not .npy: one array cannot carry the trust fields (negotiate)
_LAYOUT = "trajectories,in_domain,p_feasible,kinematic_violation"


# ----------------------------------------------------------------------------------------------
# Encodings
# ----------------------------------------------------------------------------------------------
def negotiate(accept: str | None) -> str:
    """The response type for an Accept header: the first supported type listed, JSON for */* or none."""
    if not accept:
        return JSON
    for part in accept.split(","):
        media = part.split(";")[0].strip().lower()
        if media in _RESPONSE_TYPES:
            return media
        if media in ("*/*", "application/*"):
            return JSON
    if any(part.split(";")[0].strip().lower() == NPY for part in accept.split(",")):
        raise NotAcceptableError(
            f"an answer is not sent as {NPY}: one .npy array would hold the trajectories without in_domain, "
            f"p_feasible and kinematic_violation; ask for {NPZ} (the same arrays by name, np.load) or {RAW} "
            "(back to back, header X-Layout)"
        )
    raise NotAcceptableError(f"cannot answer in {accept!r}; use one of {', '.join(_RESPONSE_TYPES)}")


def decode_queries(
    body: bytes, content_type: str, fields: tuple[str, ...] = QUERY_FIELDS, model: str | None = None
) -> np.ndarray:
    """A binary request body: raw little-endian float32 [N, F] or a .npy array of shape [N, F], F = len(fields), the
    answering ``model``'s query fields (a raw body has no shape: only its length can tell that it does not fit)."""
    if content_type == RAW:
        row = 4 * len(fields)
        if len(body) == 0 or len(body) % row:
            whose = f"model {model} takes {len(fields)} fields ({', '.join(fields)}): " if model else ""
            raise MalformedRequestError(
                f"{whose}a raw body holds float32 rows of {len(fields)} values ({row} bytes each); "
                f"got {len(body)} bytes"
            )
        return np.frombuffer(body, dtype="<f4").reshape(-1, len(fields))
    return _load_npy(body)


def _load_npy(body: bytes) -> np.ndarray:
    """A .npy body, its header checked against the bytes that follow before anything is allocated (a header
    declaring [10**12, 5] over 20 bytes is a 400, not a MemoryError)."""
    buf = io.BytesIO(body)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(buf)
        else:
            raise ValueError(f"format version {version} (send version 1.0 or 2.0)")
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        raise MalformedRequestError(f"the body is not a .npy array: {exc}") from None
    if dtype.hasobject or dtype.kind not in "fiub":
        raise MalformedRequestError(f"a .npy body holds numbers; got dtype {dtype}")
    count = int(np.prod(shape, dtype=object)) if shape else 1
    data = len(body) - buf.tell()
    if count * dtype.itemsize != data:
        raise MalformedRequestError(
            f"the .npy header declares shape {list(shape)} {dtype} ({count * dtype.itemsize} bytes), "
            f"but {data} bytes follow it"
        )
    arr = np.frombuffer(body, dtype=dtype, count=count, offset=buf.tell())
    return arr.reshape(shape, order="F" if fortran else "C")


def _headers(result: Prediction, with_queries: bool) -> dict[str, str]:
    headers = {
        "X-Model": result.model,
        "X-Model-Version": str(result.version),
        "X-Shape": ",".join(str(d) for d in result.trajectories.shape),
        "X-In-Domain-Count": str(int(result.in_domain.sum())),
        "X-Query-Fields": ",".join(result.fields),
    }
    if result.feasibility is not None:
        info = result.feasibility
        headers["X-Feasibility"] = f"{info.model}/{info.version};threshold={info.threshold!r}"
    if with_queries:
        headers["X-Dropped"] = ",".join(f"{k}={v}" for k, v in result.dropped.items())
        if result.empty_reason:
            headers["X-Empty-Reason"] = result.empty_reason
    return headers


def encode_prediction(result: Prediction, media: str, with_queries: bool) -> Response:
    headers = _headers(result, with_queries)
    if media == JSON:
        payload: dict[str, Any] = {"model": result.model, "version": result.version, **InferenceCore.contract()}
        del payload["query_fields"]
        if with_queries:
            payload["queries"] = result.queries
            payload["dropped"] = result.dropped
            payload["empty_reason"] = result.empty_reason
        payload["trajectories"] = result.trajectories
        payload["in_domain"] = result.in_domain
        payload["p_feasible"] = result.p_feasible  # NaN (no classifier) is written as null
        payload["kinematic_violation"] = result.kinematic_violation
        if result.accelerations is not None:
            payload["accelerations"] = result.accelerations
        f = result.feasibility
        payload["feasibility"] = (
            None if f is None else {"model": f.model, "version": f.version, "threshold": f.threshold}
        )
        body = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
        return Response(body, media_type=JSON, headers=headers)
    if media == RAW:
        parts, headers["X-Layout"] = raw_parts(result, with_queries)
        return Response(_concat_bytes(parts), media_type=RAW, headers=headers)
    arrays = {"trajectories": result.trajectories, "in_domain": result.in_domain, "queries": result.queries,
              "p_feasible": result.p_feasible, "kinematic_violation": result.kinematic_violation}  # fmt: skip
    if result.accelerations is not None:
        arrays["accelerations"] = result.accelerations
    return Response(npz_bytes(arrays), media_type=media, headers=headers)


def raw_parts(result: Prediction, with_queries: bool) -> tuple[list[np.ndarray], str]:
    """The arrays of a raw answer and its X-Layout: [queries f32 N x F (grid only)] [trajectories f32 N x 31 x 5]
    [in_domain u8 N] [p_feasible f32 N] [kinematic_violation f32 N] [accelerations f32 N x 31 (asked only)]: the
    arrays added later come last, so older readers of the prefix still work."""
    parts = [result.trajectories, result.in_domain.view(np.uint8), result.p_feasible, result.kinematic_violation]
    layout = _LAYOUT
    if with_queries:
        parts.insert(0, result.queries)
        layout = "queries," + layout
    if result.accelerations is not None:
        parts.append(result.accelerations)
        layout += ",accelerations"
    return parts, layout


async def respond(core: InferenceCore, result: Prediction, media: str, with_queries: bool) -> Response:
    """``encode_prediction``, or for a large answer its encoding off the event loop: JSON and raw streamed piece by
    piece (``transports.large``), .npy and .npz built on a codec thread."""
    if len(result.trajectories) < OFF_LOOP_ROWS:
        return encode_prediction(result, media, with_queries)
    if media not in (JSON, RAW):
        return await core.off_loop(encode_prediction, result, media, with_queries)
    headers = _headers(result, with_queries)
    if media == RAW:
        parts, headers["X-Layout"] = raw_parts(result, with_queries)
        headers["Content-Length"] = str(large.raw_length(parts))
        return StreamingResponse(large.stream_raw(parts), media_type=RAW, headers=headers)
    head: dict[str, Any] = {"model": result.model, "version": result.version, **InferenceCore.contract()}
    del head["query_fields"]
    if with_queries:
        head["dropped"] = result.dropped
        head["empty_reason"] = result.empty_reason
    arrays = {"queries": result.queries} if with_queries else {}
    arrays["trajectories"] = result.trajectories
    if result.accelerations is not None:
        arrays["accelerations"] = result.accelerations
    f = result.feasibility
    feasibility = None if f is None else {"model": f.model, "version": f.version, "threshold": f.threshold}
    tail = {"in_domain": result.in_domain, "p_feasible": result.p_feasible,
            "kinematic_violation": result.kinematic_violation, "feasibility": feasibility}  # fmt: skip
    return StreamingResponse(large.stream_json(head, arrays, tail), media_type=JSON, headers=headers)


def timed(response: Response, started: float) -> Response:
    """``response`` with a ``Server-Timing: app;dur=<ms>`` header (W3C Server Timing): the route's own time since
    ``started`` (a ``time.perf_counter()`` value), body read and parsed, answer computed and encoded (a streamed
    answer: until its first piece), so that a client can tell the server's time from its round trip."""
    response.headers["Server-Timing"] = f"app;dur={(time.perf_counter() - started) * 1e3:.3f}"
    return response


async def read_json_body(request: Request, max_queries: int) -> bytes:
    """The body, its queries estimated as it arrives (``large.count_queries``): an oversize batch is a 413 before
    anything parses it. The whole body is read first, so the client gets the answer rather than a reset."""
    chunks: list[bytes] = []
    openers = 0
    async for chunk in request.stream():
        openers += large.count_queries(chunk)
        chunks.append(chunk)
    large.refuse_if_too_many(openers, max_queries)
    return b"".join(chunks)


def _concat_bytes(arrays: list[np.ndarray]) -> memoryview:
    """Little-endian bytes of the arrays back to back, with one copy of each (no tobytes + join)."""
    out = bytearray(sum(a.nbytes for a in arrays))
    offset = 0
    for a in arrays:
        view = np.frombuffer(out, dtype=a.dtype.newbyteorder("<"), count=a.size, offset=offset)
        view[:] = a.reshape(-1)
        offset += a.nbytes
    return memoryview(out)  # Starlette sends a memoryview as it is
