"""The v1 model metadata routes (``GET /v1/models``, ``/v1/models/{name}``, ``/v1/models/{name}/versions/{v}``) and
``GET /metrics``."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Response
from fastapi.responses import JSONResponse

from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.transports.schemas import (
    JSON,
    ModelDescription,
    ModelsResponse,
)


def register_model_routes(app: FastAPI, core: InferenceCore) -> None:
    """Add the model metadata routes and /metrics to ``app``."""

    @app.get("/v1/models", summary="Served models, their versions and defaults", response_model=ModelsResponse)
    async def models() -> dict[str, Any]:
        return {"models": core.describe_models(), "default_model": core.settings.default_model}

    @app.get(
        "/v1/models/{name}",
        summary="A model: its versions, its default and why (promoted or newest), the default's manifest",
        response_model=ModelDescription,
    )
    async def model(name: str) -> dict[str, Any]:
        return core.describe_model(name)

    @app.get(
        "/v1/models/{name}/versions/{version}",
        summary="One version's manifest",
        responses={200: {"description": "the manifest (SPEC 'Model artifacts')",
                         "content": {JSON: {"schema": {"type": "object"}}}}},
    )  # fmt: skip
    async def model_version(name: str, version: int) -> Response:
        return JSONResponse(core.manifest(name, version))

    @app.get("/metrics", summary="Prometheus metrics", responses={200: {"content": {"text/plain": {}}}})
    async def metrics() -> Response:
        return Response(core.metrics.exposition(), media_type=core.metrics.content_type)
