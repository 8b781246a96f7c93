"""The REST API's bodies as a planner reads them: pydantic models of every request and response (units,
ranges, examples), the error statuses of each route, and the OpenAPI document built from them.

Request bodies are parsed with these models (``rest.parse_body``); responses are written with orjson (the
models only document them). ``openapi_document`` puts every schema under ``components/schemas`` so each
``$ref`` resolves, and documents the statuses the server really answers (400, never FastAPI's 422).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel, ConfigDict, Field, StrictFloat

from mp_rbfn.kernel.contract import QUERY_FIELDS, QUERY_FIELDS_A0
from mp_rbfn.kernel.vehicle import DOMAIN_V_MAX_M_S
from mp_rbfn.service.core.geometry import GridSpec, Pose, Range
from mp_rbfn.service.core.kinematics import KINEMATIC_TOLERANCE
from mp_rbfn.service.transports.auth import OPEN_PATHS

JSON = "application/json"
RAW = "application/octet-stream"
NPY = "application/x-npy"
NPZ = "application/x-npz"

# Strict: a number is a JSON number (an integer is fine); true or "10" where a number belongs is a 400 naming the field
# (pydantic's lax mode served [true, 0, 30, 2, 0.16] as v0 = 1 m/s). Every model below is strict for the same reason.
# The width is the answering model's (its query_fields, GET /v1/models/{name}): 5, or 6 in the a0 variant; the core
# checks it and names the model's fields, so the schema documents both and refuses neither.
QueryRow = Annotated[
    list[StrictFloat],
    Field(
        description="[v0 m/s, delta0 rad, xf m, yf m, thetaf rad] in the vehicle frame at the rear axle at t = 0; "
        "a model of the a0 variant (query_fields v0, delta0, a0, xf, yf, thetaf) takes [v0, delta0, a0 m/s^2, xf, yf, "
        "thetaf]",
        examples=[[10.0, 0.0, 30.0, 2.0, 0.16], [10.0, 0.0, 0.5, 30.0, 2.0, 0.16]],
        json_schema_extra={"minItems": 5, "maxItems": 6},
    ),
]  # fmt: skip


# Ranges shown in the schema: the widest any vehicle profile allows. The values themselves are checked by the core
# against the answering model's own profile (kernel validate_queries), whose messages name the query and the field.
_SPEED: dict[str, Any] = {"minimum": 0.0, "maximum": DOMAIN_V_MAX_M_S}
_STEER: dict[str, Any] = {"exclusiveMinimum": -1.5707963, "exclusiveMaximum": 1.5707963}


class QueryObject(BaseModel):
    """One query with named fields (the same as the row, in any order; a0 for, and only for, an a0-variant model)."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [
        {"v0": 10.0, "delta0": 0.0, "xf": 30.0, "yf": 2.0, "thetaf": 0.16}]})  # fmt: skip
    v0: float = Field(description="initial speed [m/s], 0 .. the model's vehicle's v_max (paper: 28)",
                      json_schema_extra=_SPEED)  # fmt: skip
    delta0: float = Field(
        description="initial steering angle [rad], |delta0| <= the model's vehicle's delta_max (paper: 1); in the "
        "domain when v0^2 tan|delta0| / wheelbase <= a_max_lat (paper: 2.6 m, 4.9 m/s^2; GET /v1/models/{name})",
        json_schema_extra=_STEER,
    )
    xf: float = Field(description="final x [m], forward; in the domain inside the annulus r_min(v0) .. r_max(v0)")
    yf: float = Field(description="final y [m], left")
    thetaf: float = Field(description="final heading [rad], counter-clockwise; the domain covers -1.6 .. 1.6")
    a0: float | None = Field(
        None,
        description="initial acceleration [m/s^2]: models of the a0 variant only (inside the g-g ellipse at t = 0)",
    )

    def row(self) -> list[float]:
        """The query's numbers in field order (with a0: the a0 variant's order, a0 third)."""
        fields = QUERY_FIELDS if self.a0 is None else QUERY_FIELDS_A0
        return [getattr(self, name) for name in fields]


class OriginBody(BaseModel):
    """A global pose of the vehicle at t = 0: trajectories come back in the frame in which it stands here."""

    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [{"x": 100.0, "y": -3.5, "theta": 0.1}]}
    )
    x: float = Field(description="[m]")
    y: float = Field(description="[m]")
    theta: float = Field(description="heading [rad], counter-clockwise from the global x axis")

    def pose(self) -> Pose:
        return Pose(self.x, self.y, self.theta)


_MODEL = Field(None, description="model name (default: the server's default model, mp-rbfn)")
_ACCELERATIONS = Field(
    False,
    description="also answer accelerations [N][31] (m/s^2 at each sample; a(T) = 0) where the model has them "
    "(outputs in GET /v1/models/{name}); asked of a model without them: 400 naming its outputs",
)
_VERSION = Field(None, description="pin a version (default: the model's default: promoted, else newest)")


class TrajectoriesBody(BaseModel):
    """A batch of queries. Binary alternative: Content-Type application/octet-stream (little-endian float32
    [N, F], F the model's query fields) or application/x-npy, with model, version, origin=x,y,theta, strict and
    accelerations in the query string."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [
        {"queries": [[10.0, 0.0, 30.0, 2.0, 0.16]]},
        {"queries": [{"v0": 10.0, "delta0": 0.0, "xf": 30.0, "yf": 2.0, "thetaf": 0.16}], "version": 1,
         "origin": {"x": 100.0, "y": -3.5, "theta": 0.1}},
    ]})  # fmt: skip
    queries: list[QueryRow | QueryObject] = Field(
        description="N >= 1 queries, each a row of the model's query fields (5 numbers; 6 for the a0 variant) or an "
        "object with named fields",
        json_schema_extra={"minItems": 1},
    )
    model: str | None = _MODEL
    version: Annotated[int, Field(ge=1)] | None = _VERSION
    origin: OriginBody | None = Field(None, description="return trajectories in the global frame of this pose")
    strict: bool | None = Field(
        None, description="reject (400) a batch with any query outside the model's domain (default: --strict, off)"
    )
    accelerations: bool = _ACCELERATIONS

    def rows(self) -> list[list[float]]:
        return [q.row() if isinstance(q, QueryObject) else q for q in self.queries]


class RangeBody(BaseModel):
    """min, min + step, ..., up to max (inclusive)."""

    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [{"min": 15.0, "max": 60.0, "step": 3.0}]}
    )
    min: float
    max: float
    step: Annotated[float, Field(gt=0)]


class GridBody(BaseModel):
    """The planner's candidate set: every end pose of a grid (in the vehicle frame) for one start state."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [
        {"v0": 15.0, "delta0": 0.02, "feasible_only": True},
        {"v0": 20.0, "delta0": 0.0, "xf": {"min": 30, "max": 66, "step": 3}, "yf": {"min": -4, "max": 4, "step": 0.5},
         "thetaf": {"min": -0.2, "max": 0.2, "step": 0.05}, "origin": {"x": 0, "y": 0, "theta": 0},
         "feasible_only": True},
    ]})  # fmt: skip
    v0: float = Field(description="initial speed [m/s], 0 .. the model's vehicle's v_max (paper: 28)",
                      json_schema_extra=_SPEED)  # fmt: skip
    delta0: float = Field(0.0, description="initial steering angle [rad], |delta0| <= the model's vehicle's "
                          "delta_max (paper: 1)", json_schema_extra=_STEER)  # fmt: skip
    a0: float | None = Field(
        None, description="initial acceleration [m/s^2]: required by models of the a0 variant (no default: send the "
        "vehicle's own), refused by the others",
    )  # fmt: skip
    xf: RangeBody | None = Field(None, description="final x [m] (default: 0 .. r_max(v0), step 3 m)")
    yf: RangeBody | None = Field(None, description="final y [m] (default: -r_max(v0) .. r_max(v0), step 1 m)")
    thetaf: RangeBody | None = Field(None, description="final heading [rad] (default: -1.6 .. 1.6, step 0.16)")
    in_domain_only: bool = Field(True, description="only the grid points in the model's input domain")
    feasible_only: bool = Field(
        False,
        description="only the points whose p_feasible reaches the served threshold and whose trajectory's "
        f"kinematic_violation is at most {KINEMATIC_TOLERANCE}; the answer's dropped says how many went",
    )
    model: str | None = _MODEL
    version: Annotated[int, Field(ge=1)] | None = _VERSION
    origin: OriginBody | None = Field(None, description="return trajectories in the global frame of this pose")
    accelerations: bool = _ACCELERATIONS

    def spec(self) -> GridSpec:
        def rng(r: RangeBody | None) -> Range | None:
            return Range(r.min, r.max, r.step) if r else None

        return GridSpec(
            self.v0, self.delta0, rng(self.xf), rng(self.yf), rng(self.thetaf), self.in_domain_only, self.a0
        )


# ----------------------------------------------------------------------------------------------
# Responses (documentation only: the server writes them with orjson)
# ----------------------------------------------------------------------------------------------
class FeasibilityInfo(BaseModel):
    model: str = Field(description="the classifier that gave p_feasible")
    version: int
    threshold: float = Field(description="p_feasible >= threshold counts as feasible (the classifier's manifest)")


class TrajectoriesResponse(BaseModel):
    """Raw (Accept: application/octet-stream): little-endian float32 trajectories [N, 31, 5], N uint8 in_domain,
    float32 p_feasible [N], float32 kinematic_violation [N] back to back (header X-Layout names them, X-Shape
    the trajectories' shape); application/x-npz holds the same arrays by name. application/x-npy is not an answer
    encoding (406): one array would drop in_domain, p_feasible and kinematic_violation."""

    model: str = Field(examples=["mp-rbfn"])
    version: int = Field(description="the version that answered", examples=[1])
    time: list[float] = Field(description="the 31 sample times [s]: 0.0, 0.1, ..., 3.0")
    states: list[str] = Field(
        description="the order of a sample's 5 values", examples=[["x", "y", "v", "delta", "theta"]]
    )
    trajectories: list[list[list[float]]] = Field(
        description="[N][31][5]: x [m], y [m], v [m/s], delta [rad], theta [rad]; vehicle frame unless origin given"
    )
    in_domain: list[bool] = Field(description="[N] the query lies inside the support of the model's training data")
    p_feasible: list[float | None] = Field(
        description="[N] probability that the OCP has a solution; null when no classifier serves the model"
    )
    kinematic_violation: list[float] = Field(
        description="[N] largest violation of the OCP's constraints by the predicted trajectory, each normalised "
        "by its bound (|delta|, v range, |v_delta|, |j_long|, braking, g-g ellipse); 0: none"
    )
    feasibility: FeasibilityInfo | None = None
    accelerations: list[list[float]] | None = Field(
        None,
        description="[N][31] a(t) [m/s^2] at each sample, only when the request asked (accelerations: true); raw "
        "answers append float32 accelerations [N, 31] last (X-Layout names it), npz answers hold it by name",
    )


class GridResponse(TrajectoriesResponse):
    """Raw: float32 queries [N, F] first, then as /v1/trajectories."""

    queries: list[QueryRow] = Field(description="[N][F] the grid points answered (after the filters)")
    dropped: dict[str, int] = Field(
        description="feasible_only: grid points dropped, by reason (p_feasible, kinematic_violation)"
    )
    empty_reason: str | None = Field(
        None,
        description="set only when the grid answer holds no point (N = 0, still a 200): why, e.g. the start state "
        "breaks the lateral-acceleration limit at t = 0, no end pose lies in the domain, or feasible_only dropped "
        "every point; raw and npz answers carry it in the X-Empty-Reason header",
    )


class ErrorResponse(BaseModel):
    error: str = Field(
        description="what is wrong, naming the field or setting", examples=["query 0: v0 = -1.0 m/s is negative"]
    )


class DefaultInfo(BaseModel):
    version: int = Field(description="the version unpinned requests get")
    why: str = Field(description="promoted (mp-rbfn promote) or newest (nothing was ever promoted)")
    promoted_at: str | None = None
    forced: bool = Field(False, description="promoted with --force over worse held-out metrics")
    note: str = ""
    previous: int | None = Field(None, description="the default before this promotion (roll back to it)")


class VehicleInfo(BaseModel):
    """The vehicle profile a model answers for (SPEC "Vehicle profiles"): its queries are validated, and their
    trust fields computed, with these numbers (SI units)."""

    name: str = Field(description="paper (the paper's BMW 320i), ford-escort, bmw-320i, vw-vanagon or a user's own")
    wheelbase_m: float
    delta_max_rad: float = Field(description="steering bound: |delta0| above it is refused")
    v_delta_max_rad_s: float
    v_max_m_s: float = Field(description="speed bound: v0 above it is refused")
    a_max_long_m_s2: float
    a_min_m_s2: float
    v_switch_m_s: float
    a_max_lat_m_s2: float
    j_long_max_m_s3: float
    length_m: float = Field(description="the ego's rectangle, for collision checks")
    width_m: float


class ModelInterface(BaseModel):
    """What a client needs to call a model right: its vehicle, query fields and outputs (its default version's)."""

    vehicle: VehicleInfo = Field(description="the default version's vehicle profile")
    query_fields: list[str] = Field(
        description="the default version's query fields, in order: v0, delta0, xf, yf, thetaf (the a0 variant: v0, "
        "delta0, a0, xf, yf, thetaf); a query of another width is a 400 naming them"
    )
    ocp_variant: str = Field(description="free-a0 (the paper's OCP: a(0) free) or a0 (a(0) = a0, the third field)")
    outputs: list[str] = Field(
        description="the model's outputs: trajectories, and accelerations where it has them (ask with accelerations)"
    )


class ModelSummary(ModelInterface):
    name: str
    kind: str | None = Field(description="trajectories or feasibility")
    versions: list[int]
    newest: int
    default: int


class ModelsResponse(BaseModel):
    models: list[ModelSummary]
    default_model: str = Field(description="the model a request that names none gets (--default-model)")


class ModelDescription(ModelInterface):
    name: str
    kind: str
    versions: list[int] = Field(description="the loaded versions")
    newest: int
    default: DefaultInfo
    manifest: dict[str, Any] = Field(description="the default version's manifest (SPEC 'Model artifacts')")
    feasibility: dict[str, Any] | None = Field(
        None, description="trajectory models: the classifier serving p_feasible (model, version, threshold, metrics)"
    )


SCHEMAS: tuple[type[BaseModel], ...] = (
    TrajectoriesBody, GridBody, TrajectoriesResponse, GridResponse, ErrorResponse, ModelsResponse, ModelDescription,
)  # fmt: skip

_ERRORS = {
    400: "bad input: wrong shape, a non-finite or impossible value, malformed JSON, an out-of-domain query with "
    "strict (the message names the query and the field)",
    404: "unknown model or version",
    406: "an Accept header naming no supported answer encoding (application/x-npy included: use application/x-npz)",
    413: "more queries than --max-queries, or a body over --max-body-mb",
    415: "a Content-Type the route does not read",
    500: "a published version whose files fail their checksum, or a bug (logged)",
    408: "the request's headers or body did not arrive within --header-timeout-s / --body-timeout-s",
    503: "no version of the model is loaded yet, the server is draining (retry elsewhere), or more requests are in "
    "flight than --max-concurrent-requests (Retry-After: 1)",
}
ROUTE_ERRORS: dict[str, tuple[int, ...]] = {
    "/v1/trajectories": (400, 404, 406, 408, 413, 415, 500, 503),
    "/v1/trajectories/grid": (400, 404, 406, 408, 413, 500, 503),
    "/v1/models": (),
    "/v1/models/{name}": (404, 503),
    "/v1/models/{name}/versions/{version}": (400, 404, 503),
    "/v2/models/{name}/infer": (400, 404, 408, 413, 500, 503),
    "/v2/models/{name}/versions/{version}/infer": (400, 404, 408, 413, 500, 503),
    "/v2/models/{name}": (404, 503),
    "/v2/models/{name}/versions/{version}": (404, 503),
    "/v2/models/{name}/ready": (404, 503),
    "/v2/models/{name}/versions/{version}/ready": (404, 503),
}


def ref(model: type[BaseModel] | str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{model if isinstance(model, str) else model.__name__}"}


def json_body(model: type[BaseModel], binary: bool = False) -> dict[str, Any]:
    """``openapi_extra`` of a route that parses its body itself: a required body of ``model``."""
    content: dict[str, Any] = {JSON: {"schema": ref(model)}}
    if binary:
        content[RAW] = {"schema": {"type": "string", "format": "binary",
                                   "description": "little-endian float32 queries [N, 5]"}}  # fmt: skip
        content[NPY] = {"schema": {"type": "string", "format": "binary", "description": "a .npy array [N, 5]"}}
    return {"requestBody": {"required": True, "content": content}}


def prediction_responses(model: type[BaseModel]) -> dict[int | str, dict[str, Any]]:
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {200: {"description": "the answer", "content": {JSON: {"schema": ref(model)}, RAW: binary, NPZ: binary}}}


def _components() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for model in SCHEMAS:
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        out.update(schema.pop("$defs", {}))
        out[model.__name__] = schema
    return out


def openapi_document(app: FastAPI, bearer_auth: bool = False) -> dict[str, Any]:
    """The app's OpenAPI document with every schema in components and the real error statuses per route;
    ``bearer_auth`` (the server has a token): an HTTP bearer scheme on every operation but health, with its 401."""
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    schemas.update(_components())
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    error = {JSON: {"schema": ref(ErrorResponse)}}
    for path, methods in doc.get("paths", {}).items():
        for operation in methods.values():
            responses = operation.setdefault("responses", {})
            responses.pop("422", None)
            for status in ROUTE_ERRORS.get(path, ()):
                responses[str(status)] = {"description": _ERRORS[status], "content": error}
    if bearer_auth:
        _document_bearer_auth(doc, error)
    return doc


BEARER_SCHEME = "bearerAuth"


def _document_bearer_auth(doc: dict[str, Any], error: dict[str, Any]) -> None:
    """The rule of ``transports.auth`` in the document: the health paths stay open (no ``security``, no 401)."""
    doc["components"].setdefault("securitySchemes", {})[BEARER_SCHEME] = {
        "type": "http", "scheme": "bearer",
        "description": "the server's token (--auth-token, --auth-token-file): 'Authorization: Bearer <token>'",
    }  # fmt: skip
    unauthorized = {
        "description": "no bearer token, or not the server's",
        "headers": {"WWW-Authenticate": {"description": "Bearer", "schema": {"type": "string"}}},
        "content": error,
    }
    for path, methods in doc.get("paths", {}).items():
        if path in OPEN_PATHS:
            continue
        for operation in methods.values():
            operation["security"] = [{BEARER_SCHEME: []}]
            operation.setdefault("responses", {})["401"] = unauthorized
