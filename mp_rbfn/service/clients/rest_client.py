"""Python clients of the service that return numpy arrays: REST (httpx) here, gRPC in ``clients.grpc_client``.

The REST client sends JSON for small batches and raw float32 above ``binary_threshold`` queries, and
always asks for raw float32 back (no JSON number formatting on either side for large batches).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import N_NODES, STATE_ORDER
from mp_rbfn.kernel.errors import MpRbfnError

_TRAJ_BYTES = N_NODES * len(STATE_ORDER) * 4


class ServiceError(MpRbfnError):
    """The server answered with an error; ``status`` is the HTTP status or gRPC code name."""

    def __init__(self, status: int | str, message: str) -> None:
        super().__init__(f"{status}: {message}")
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Trajectories:
    model: str
    version: int
    trajectories: np.ndarray  # float32 [N, 31, 5]
    in_domain: np.ndarray  # bool [N]
    queries: np.ndarray | None = None  # float32 [N, 5] (grid requests)


def origin_dict(origin: tuple[float, float, float] | None) -> dict[str, float] | None:
    return None if origin is None else {"x": origin[0], "y": origin[1], "theta": origin[2]}


class RestClient:
    """``with RestClient("http://localhost:8000") as c: c.predict(q).trajectories``"""

    def __init__(self, url: str = "http://localhost:8000", timeout_s: float = 30.0, binary_threshold: int = 256):
        import httpx

        self._http = httpx.Client(base_url=url, timeout=timeout_s)
        self.binary_threshold = binary_threshold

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
    ) -> Trajectories:
        q = np.ascontiguousarray(queries, dtype="<f4")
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
            headers["Content-Type"] = "application/octet-stream"
            response = self._http.post("/v1/trajectories", content=q.tobytes(), params=params, headers=headers)
        else:
            body = {"queries": q.tolist(), "model": model, "version": version, "origin": origin_dict(origin),
                    "strict": strict}  # fmt: skip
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
    ) -> Trajectories:
        def rng(r: tuple[float, float, float] | None) -> dict[str, float] | None:
            return None if r is None else {"min": r[0], "max": r[1], "step": r[2]}

        body = {
            "v0": v0, "delta0": delta0, "xf": rng(xf), "yf": rng(yf), "thetaf": rng(thetaf),
            "in_domain_only": in_domain_only, "model": model, "version": version, "origin": origin_dict(origin),
        }  # fmt: skip
        response = self._http.post(
            "/v1/trajectories/grid", json={k: v for k, v in body.items() if v is not None},
            headers={"Accept": "application/octet-stream"},
        )  # fmt: skip
        return _decode_raw(response, with_queries=True)

    def models(self) -> list[dict[str, Any]]:
        models: list[dict[str, Any]] = _json(self._http.get("/v1/models"))["models"]
        return models

    def manifest(self, name: str, version: int | None = None) -> dict[str, Any]:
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


def _decode_raw(response: Any, with_queries: bool) -> Trajectories:
    """[queries N x 5 f32 (grid)] [trajectories N x 31 x 5 f32] [in_domain N u8]."""
    _raise_for_error(response)
    body = response.content
    n = int(response.headers["X-Shape"].split(",")[0])
    offset = 0
    queries = None
    if with_queries:
        queries = np.frombuffer(body, dtype="<f4", count=n * 5).reshape(n, 5)
        offset = n * 20
    trajectories = np.frombuffer(body, dtype="<f4", count=n * N_NODES * 5, offset=offset).reshape(n, N_NODES, 5)
    in_domain = np.frombuffer(body, dtype=np.uint8, count=n, offset=offset + n * _TRAJ_BYTES).astype(bool)
    return Trajectories(
        response.headers["X-Model"], int(response.headers["X-Model-Version"]), trajectories, in_domain, queries
    )
