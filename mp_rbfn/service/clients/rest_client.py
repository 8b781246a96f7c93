"""Python clients of the service that return numpy arrays: REST (httpx) here, gRPC in ``clients.grpc_client``.

The REST client sends JSON for small batches and raw float32 above ``binary_threshold`` queries, and
always asks for raw float32 back (no JSON number formatting on either side for large batches).

Queries, for both clients: an array-like ``[N, F]`` of the model's query fields (v0 [m/s], delta0 [rad], xf [m],
yf [m], thetaf [rad], vehicle frame; a model of the a0 variant takes (v0, delta0, a0 [m/s^2], xf, yf, thetaf)), one
flat query ``[F]``, a mapping with those named fields, or a list of such mappings. The clients read a model's
fields from the server once (``query_fields``) and refuse a query of another width with the server's message.
Which transport for which batch size: ``docs/planner-guide.md``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import N_NODES, QUERY_FIELDS, QUERY_FIELDS_A0, STATE_ORDER
from mp_rbfn.kernel.errors import InvalidQueryError, MpRbfnError, QueryWidthError
from mp_rbfn.kernel.vehicle import VehicleProfile, from_dict


class ServiceError(MpRbfnError):
    """The server answered with an error; ``status`` is the HTTP status or gRPC code name."""

    def __init__(self, status: int | str, message: str) -> None:
        super().__init__(f"{status}: {message}")
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Trajectories:
    """One answer. Per query: ``trajectories`` float32 [N, 31, 5] (x [m], y [m], v [m/s], delta [rad],
    theta [rad] at t = 0, 0.1, ..., 3 s; the global frame when an origin was sent), ``in_domain`` bool [N]
    (inside the training data's support), ``p_feasible`` float32 [N] (probability that the OCP has a
    solution; NaN when no classifier serves the model) and ``kinematic_violation`` float32 [N] (largest
    normalised constraint violation of the trajectory; 0: none). ``feasibility``: (classifier name, version,
    threshold) or None; p_feasible >= threshold counts as feasible. Grid answers add ``queries`` [N, 5],
    ``dropped`` (feasible_only: grid points left out, by reason) and, when no point is left (N = 0),
    ``empty_reason`` (why: none lies in the model's domain, or feasible_only dropped them all). ``server_s``: the
    server's own time for the answer [s] where it says (REST ``Server-Timing``, gRPC stream ``server_time_s``),
    else None. ``accelerations`` float32 [N, 31] (a(t) [m/s^2] at each sample) when asked for, else None."""

    model: str
    version: int
    trajectories: np.ndarray
    in_domain: np.ndarray
    queries: np.ndarray | None = None
    p_feasible: np.ndarray | None = None
    kinematic_violation: np.ndarray | None = None
    feasibility: tuple[str, int, float] | None = None
    dropped: dict[str, int] | None = None
    empty_reason: str | None = None
    server_s: float | None = None
    accelerations: np.ndarray | None = None

    @property
    def feasible(self) -> np.ndarray:
        """bool [N]: p_feasible reaches the served threshold (all True when no classifier served)."""
        if self.feasibility is None or self.p_feasible is None:
            return np.ones(len(self.trajectories), dtype=bool)
        return np.asarray(self.p_feasible >= self.feasibility[2])


def as_queries(queries: Any, fields: tuple[str, ...] | None = None, model: str | None = None) -> np.ndarray:
    """Any accepted query form (module docstring) as contiguous little-endian float32 [N, F] (a flat query -> [1, F]).

    Checked before anything is sent, with the messages of ``mp-rbfn predict`` and the server: the width (``fields``,
    the answering ``model``'s query fields; None: not known yet, 5 or 6 numbers), numbers only (no bools, no
    strings), finite values within float32 (NaN is not JSON, and a raw body would carry it to the server's 400
    anyway). The ranges of the values (speed, steering) are the server's to check: they depend on the model's vehicle.
    """
    if isinstance(queries, Mapping):
        queries = [queries]
    if isinstance(queries, list | tuple) and queries and isinstance(queries[0], Mapping):
        rows = []
        for q in queries:
            names = fields or (QUERY_FIELDS_A0 if "a0" in q else QUERY_FIELDS)
            try:
                rows.append([q[name] for name in names])
            except KeyError as exc:
                raise InvalidQueryError(
                    f"a query object needs the fields {', '.join(names)}; {exc} is missing"
                ) from None
        queries = rows
    return checked_queries(queries, fields, model)


def checked_queries(queries: Any, fields: tuple[str, ...] | None = None, model: str | None = None) -> np.ndarray:
    """Rows of numbers [N, F] (or one flat query [F]) as contiguous little-endian float32 [N, F]; InvalidQueryError
    naming the query and the field otherwise (the part of the server's checks that needs no model but its fields:
    ``fields``, ``model``'s, or None when not known: 5 numbers, or 6 of the a0 variant)."""
    q = _rows_of_numbers(queries)
    width = q.shape[-1] if q.ndim == 2 else q.size
    names = fields or (QUERY_FIELDS_A0 if width == len(QUERY_FIELDS_A0) else QUERY_FIELDS)
    _check_width(q, fields, model)
    if q.ndim == 1:
        q = q[None, :]
    if q.ndim != 2:
        raise InvalidQueryError(f"queries must have shape [N, {len(names)}] ({', '.join(names)}), got {list(q.shape)}")
    numeric = q.dtype.kind in "fiu"
    if not numeric and not set(map(type, q.ravel())) <= _NUMBER_TYPES:
        for (row, col), value in np.ndenumerate(q):
            if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
                raise InvalidQueryError(f"query {row}: {names[col]} = {value!r} is not a number")
    wide = q.astype(np.float64)
    bad = ~np.isfinite(wide) | (np.abs(wide) > _F32_MAX)
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        value = wide[row, col]
        why = "must be finite" if not np.isfinite(value) else "exceeds the float32 range of a query"
        raise InvalidQueryError(f"query {row}: {names[col]} is {value} ({why})")
    return np.ascontiguousarray(wide, dtype="<f4")


def _rows_of_numbers(queries: Any) -> np.ndarray:
    """The queries as an array: numeric arrays as they are, anything else as objects, so that a bool or a string is
    still itself when checked (np.asarray([True, 0.5]) would make it 1.0) and rows of different lengths do not fail
    the conversion."""
    numeric = isinstance(queries, np.ndarray) and queries.dtype.kind in "fiu"
    q = queries if numeric else np.asarray(queries, dtype=object)
    if q.size == 0:
        raise InvalidQueryError("no queries: the batch is empty")
    return q


def _check_width(q: np.ndarray, fields: tuple[str, ...] | None, model: str | None) -> None:
    """Every query of ``fields``' width (QueryWidthError naming the model's fields, the server's message) or, with
    no fields known, 5 or 6 numbers."""
    widths = (len(fields),) if fields else (len(QUERY_FIELDS), len(QUERY_FIELDS_A0))

    def refuse(got: int, row: int | None) -> InvalidQueryError:
        if fields and model:
            return QueryWidthError(model, fields, got, row)
        where = f"query {row}: " if row is not None else ""
        want = f"{len(fields)} numbers ({', '.join(fields)})" if fields else _FIVE_OR_SIX
        return InvalidQueryError(f"{where}a query is {want}, got {got}")

    if q.ndim == 1 and isinstance(q[0], list | tuple | np.ndarray):  # rows of different lengths
        for row, values in enumerate(q):
            width = len(values) if isinstance(values, list | tuple | np.ndarray) else 1
            if width not in widths or (not fields and width != len(q[0])):
                raise refuse(width, row)
    elif q.ndim == 1 and q.size not in widths:
        raise refuse(q.size, None)
    elif q.ndim == 2 and q.shape[1] not in widths:
        raise refuse(q.shape[1], None)


def check_model_width(queries: np.ndarray, known: tuple[str, tuple[str, ...]] | None) -> None:
    """Checked queries [N, W] against the model's (name, query fields) where known: QueryWidthError, the server's
    message, naming the model's fields."""
    if known is not None and queries.shape[1] != len(known[1]):
        raise QueryWidthError(known[0], known[1], queries.shape[1])


_FIVE_OR_SIX = (
    f"5 numbers ({', '.join(QUERY_FIELDS)}), or 6 for a model of the a0 variant ({', '.join(QUERY_FIELDS_A0)})"
)


_NUMBER_TYPES = {int, float, np.float32, np.float64, np.int32, np.int64}


def check_finite(**values: float | tuple[float, ...] | None) -> None:
    """The other numbers of a request (``v0``, ``delta0``, a range (min, max, step), an origin (x, y, theta)) are
    finite numbers; InvalidQueryError naming the argument otherwise (before, NaN there raised the JSON encoder's
    bare ValueError on REST and reached the server on gRPC)."""
    for name, value in values.items():
        if value is None:
            continue
        for i, v in enumerate(value if isinstance(value, tuple | list) else (value,)):
            where = name if not isinstance(value, tuple | list) else f"{name}[{i}]"
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                raise InvalidQueryError(f"{where} = {v!r} is not a number")
            if not np.isfinite(v):
                raise InvalidQueryError(f"{where} is {v} (must be finite)")


_F32_MAX = float(np.finfo(np.float32).max)


def origin_dict(origin: tuple[float, float, float] | None) -> dict[str, float] | None:
    return None if origin is None else {"x": origin[0], "y": origin[1], "theta": origin[2]}


def vehicle_of_description(described: Mapping[str, Any], name: str) -> VehicleProfile:
    """The vehicle profile in a model's description (``RestClient.describe``, ``GET /v1/models/{name}``)."""
    return from_dict(described["vehicle"], f"GET /v1/models/{name}")


class RestClient:
    """The REST API (``/v1``) with numpy in and out.

    ``url``: the server's base URL (``https://`` for a server with TLS); ``timeout_s``: per request;
    ``binary_threshold``: batches of at least this many queries travel as raw float32 instead of JSON;
    ``token``: the bearer token of a server started with one; ``root_cert``: a PEM file of the CA (or the
    self-signed certificate) to trust for ``https://`` (default: the system's CAs). Answers always come back as
    raw float32. A server error raises ``ServiceError(status, message)`` (401: no or a wrong token); a server that
    is not there raises ``httpx.ConnectError``.

    >>> with RestClient("http://localhost:8000") as c:
    ...     r = c.predict([10, 0, 30, 2, 0.16])              # one flat query, or [N, 5], or dicts
    ...     r.trajectories.shape, r.in_domain, r.p_feasible, r.kinematic_violation
    ...     fan = c.grid(v0=15, delta0=0.02, feasible_only=True, origin=(100.0, -3.5, 0.1))
    """

    def __init__(
        self,
        url: str = "http://localhost:8000",
        timeout_s: float = 30.0,
        binary_threshold: int = 256,
        token: str | None = None,
        root_cert: str | Path | None = None,
    ) -> None:
        import ssl

        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else None
        verify: ssl.SSLContext | bool = True
        if root_cert is not None:
            verify = ssl.create_default_context(cafile=str(root_cert))
        self._http = httpx.Client(base_url=url, timeout=timeout_s, headers=headers, verify=verify)
        self.binary_threshold = binary_threshold
        self._fields: dict[str | None, tuple[str, tuple[str, ...]] | None] = {}  # model -> (name, query fields)

    def __enter__(self) -> RestClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def predict(
        self,
        queries: Any,
        model: str | None = None,
        version: int | None = None,
        origin: tuple[float, float, float] | None = None,
        strict: bool | None = None,
        accelerations: bool = False,
    ) -> Trajectories:
        """Trajectories for ``queries`` (any form of the module docstring, of the model's query fields).

        ``model`` / ``version``: default the server's default model and that model's default version (promoted,
        else newest); ``origin`` (x [m], y [m], theta [rad]): return the trajectories in the global frame in
        which the vehicle is there; ``strict``: reject the batch (400) if any query is outside the domain;
        ``accelerations``: also the model's accelerations (``Trajectories.accelerations``; a model without them
        raises ServiceError 400 naming its outputs).
        """
        q = as_queries(queries)  # what needs no model first: nothing is asked of the server for a bad query
        check_finite(origin=origin)
        check_model_width(q, self._model_fields(model))
        headers = {"Accept": "application/octet-stream"}
        if q.ndim == 2 and len(q) >= self.binary_threshold:
            params: dict[str, str] = {}
            if model:
                params["model"] = model
            if version:
                params["version"] = str(version)
            if origin is not None:
                params["origin"] = ",".join(str(v) for v in origin)
            if strict is not None:
                params["strict"] = str(strict).lower()
            if accelerations:
                params["accelerations"] = "true"
            headers["Content-Type"] = "application/octet-stream"
            response = self._http.post("/v1/trajectories", content=q.tobytes(), params=params, headers=headers)
        else:
            body = {"queries": q.tolist(), "model": model, "version": version, "origin": origin_dict(origin),
                    "strict": strict, "accelerations": accelerations or None}  # fmt: skip
            response = self._http.post(
                "/v1/trajectories", json={k: v for k, v in body.items() if v is not None}, headers=headers
            )
        return _decode_raw(response, with_queries=False)

    def grid(
        self,
        v0: float,
        delta0: float = 0.0,
        xf: tuple[float, float, float] | None = None,
        yf: tuple[float, float, float] | None = None,
        thetaf: tuple[float, float, float] | None = None,
        in_domain_only: bool = True,
        model: str | None = None,
        version: int | None = None,
        origin: tuple[float, float, float] | None = None,
        feasible_only: bool = False,
        a0: float | None = None,
        accelerations: bool = False,
    ) -> Trajectories:
        """The candidate grid at one start state (v0 [m/s], delta0 [rad]; ``a0`` [m/s^2] for, and only for, a model
        of the a0 variant, which needs it).

        ``xf``, ``yf``, ``thetaf``: (min, max, step) in the vehicle frame (defaults: the paper's grid);
        ``in_domain_only``: only points in the model's domain; ``feasible_only``: only points the classifier
        accepts whose trajectory keeps the OCP's constraints (``result.dropped`` counts the rest);
        ``accelerations``: as ``predict``'s.
        """

        def rng(r: tuple[float, float, float] | None) -> dict[str, float] | None:
            return None if r is None else {"min": r[0], "max": r[1], "step": r[2]}

        check_finite(v0=v0, delta0=delta0, a0=a0, xf=xf, yf=yf, thetaf=thetaf, origin=origin)
        body = {
            "v0": v0, "delta0": delta0, "a0": a0, "xf": rng(xf), "yf": rng(yf), "thetaf": rng(thetaf),
            "in_domain_only": in_domain_only, "model": model, "version": version, "origin": origin_dict(origin),
            "feasible_only": feasible_only or None, "accelerations": accelerations or None,
        }  # fmt: skip
        response = self._http.post(
            "/v1/trajectories/grid", json={k: v for k, v in body.items() if v is not None},
            headers={"Accept": "application/octet-stream"},
        )  # fmt: skip
        return _decode_raw(response, with_queries=True)

    def models(self) -> list[dict[str, Any]]:
        """Every served model: name, kind, versions, newest, default, query_fields, ocp_variant, outputs."""
        models: list[dict[str, Any]] = _json(self._http.get("/v1/models"))["models"]
        return models

    def query_fields(self, model: str | None = None) -> tuple[str, ...] | None:
        """The query fields of ``model`` (None: the server's default model), read from the server once; None from
        a server that does not say (before query_fields: then the server alone checks the width)."""
        known = self._model_fields(model)
        return known[1] if known else None

    def _model_fields(self, model: str | None) -> tuple[str, tuple[str, ...]] | None:
        if model not in self._fields:
            try:
                listing = _json(self._http.get("/v1/models"))
            except ServiceError:  # a server without the listing: it checks the width itself
                return None
            name = model or listing.get("default_model")
            entry = next((m for m in listing["models"] if m["name"] == name), None)
            if entry is None or "query_fields" not in entry:  # unknown model (the server says so) or an old server
                return None
            self._fields[model] = (str(name), tuple(entry["query_fields"]))
        return self._fields[model]

    def describe(self, name: str = "mp-rbfn") -> dict[str, Any]:
        """One model: versions, ``default`` (version and why: promoted or newest), manifest, feasibility."""
        return _json(self._http.get(f"/v1/models/{name}"))

    def vehicle(self, name: str = "mp-rbfn") -> VehicleProfile:
        """The vehicle profile a model answers for (SPEC "Vehicle profiles"): its limits and its rectangle."""
        return vehicle_of_description(self.describe(name), name)

    def manifest(self, name: str, version: int | None = None) -> dict[str, Any]:
        """A version's manifest (the default version's when ``version`` is None)."""
        if version is None:
            manifest: dict[str, Any] = _json(self._http.get(f"/v1/models/{name}"))["manifest"]
            return manifest
        return _json(self._http.get(f"/v1/models/{name}/versions/{version}"))


def _json(response: Any) -> dict[str, Any]:
    _raise_for_error(response)
    data: dict[str, Any] = response.json()
    return data


def _raise_for_error(response: Any) -> None:
    if response.status_code >= 400:
        try:
            message = response.json().get("error", response.text)
        except ValueError:
            message = response.text
        raise ServiceError(response.status_code, message)


_ARRAYS = {  # name -> (dtype, values per query) of the raw layout's arrays (header X-Layout); queries: X-Query-Fields
    "queries": ("<f4", 5), "trajectories": ("<f4", N_NODES * len(STATE_ORDER)), "in_domain": ("u1", 1),
    "p_feasible": ("<f4", 1), "kinematic_violation": ("<f4", 1), "accelerations": ("<f4", N_NODES),
}  # fmt: skip


def parse_feasibility(header: str | None) -> tuple[str, int, float] | None:
    """``X-Feasibility: name/version;threshold=t`` -> (name, version, t)."""
    if not header:
        return None
    ident, _, threshold = header.partition(";threshold=")
    name, _, version = ident.rpartition("/")
    return name, int(version), float(threshold)


def _decode_raw(response: Any, with_queries: bool) -> Trajectories:
    """The arrays of the raw layout back to back, in the order the X-Layout header names them."""
    _raise_for_error(response)
    body = response.content
    n = int(response.headers["X-Shape"].split(",")[0])
    layout = response.headers.get("X-Layout", ("queries," if with_queries else "") + "trajectories,in_domain")
    width = len(response.headers.get("X-Query-Fields", ",".join(QUERY_FIELDS)).split(","))
    arrays: dict[str, np.ndarray] = {}
    offset = 0
    for name in layout.split(","):
        dtype, per = _ARRAYS[name] if name != "queries" else ("<f4", width)
        arrays[name] = np.frombuffer(body, dtype=dtype, count=n * per, offset=offset)
        offset += arrays[name].nbytes
    dropped = None
    if with_queries:
        pairs = (item.split("=") for item in response.headers.get("X-Dropped", "").split(",") if "=" in item)
        dropped = {k: int(v) for k, v in pairs}
    return Trajectories(
        response.headers["X-Model"], int(response.headers["X-Model-Version"]),
        arrays["trajectories"].reshape(n, N_NODES, len(STATE_ORDER)), arrays["in_domain"].astype(bool),
        arrays["queries"].reshape(n, width) if "queries" in arrays else None, arrays.get("p_feasible"),
        arrays.get("kinematic_violation"), parse_feasibility(response.headers.get("X-Feasibility")), dropped,
        response.headers.get("X-Empty-Reason") if with_queries else None,
        server_timing_s(response.headers.get("Server-Timing")),
        arrays["accelerations"].reshape(n, N_NODES) if "accelerations" in arrays else None,
    )  # fmt: skip


def server_timing_s(header: str | None) -> float | None:
    """The ``app`` duration of a ``Server-Timing`` header (``app;dur=1.234``, milliseconds) in seconds, else None."""
    for metric in (header or "").split(","):
        name, *params = (part.strip() for part in metric.split(";"))
        if name != "app":
            continue
        for param in params:
            key, _, value = param.partition("=")
            if key == "dur":
                try:
                    return float(value) / 1e3
                except ValueError:
                    return None
    return None
