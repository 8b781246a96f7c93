"""The server's one typed settings object: defaults < environment (``MPRBFN_*``) < command-line flags.

Validated once at start; a bad value stops the server with a message naming the setting.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pydantic import Field, PrivateAttr, SecretStr, ValidationError, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.kernel.errors import SettingsError

GRPC_MAX_ANSWER_QUERIES = 8192  # the default of --grpc-max-answer-queries (why: see the field)


class ServeSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MPRBFN_", extra="forbid")
    _token: str | None = PrivateAttr(None)

    models_dir: Path = Field(REPO_MODELS_DIR, description="the model registry: <dir>/<name>/<version>/")
    default_model: str = Field("mp-rbfn", description="the model of requests that name none")
    feasibility_model: str = Field(
        "mp-rbfn-feasibility",
        description="the feasibility classifier (p_feasible) of trajectory versions whose manifest pins none; "
        "'' for none",
    )
    host: str = Field(
        "127.0.0.1", description="interface to listen on (both servers); loopback unless told (containers: 0.0.0.0)"
    )
    http_port: int = Field(8000, ge=0, le=65535, description="REST port (0: pick a free one)")
    grpc_port: int = Field(50051, ge=0, le=65535, description="gRPC port (0: pick a free one)")
    # Access: with a token every REST request and gRPC call but health needs "Authorization: Bearer <token>".
    auth_token: SecretStr | None = Field(
        None, description="bearer token required on every route but health (a flag shows in ps: prefer the "
        "environment or --auth-token-file)",
    )  # fmt: skip
    auth_token_file: Path | None = Field(None, description="file holding the bearer token (its first line)")
    tls_cert: Path | None = Field(None, description="PEM certificate (chain): TLS on REST and gRPC, with --tls-key")
    tls_key: Path | None = Field(None, description="PEM private key of --tls-cert")
    grpc_reflection: bool = Field(True, description="serve gRPC server reflection")
    docs: bool = Field(True, description="serve /docs, /redoc and /openapi.json")
    threads: int = Field(
        max(1, os.cpu_count() or 1), ge=1, le=256,
        description="threads one batch is split across, at least 64 queries each (each thread runs cache-sized "
        "slices on a one-thread onnxruntime session)",
    )  # fmt: skip
    runners: int = Field(1, ge=1, le=64, description="concurrent onnxruntime calls per model version")
    # Off by default: on 2 cores it gave no consistent gain for 50-query requests (docs/benchmarks.md, "Service").
    batching: bool = Field(False, description="coalesce concurrent small requests into one onnxruntime call")
    max_batch_queries: int = Field(4096, ge=1, description="most queries per coalesced call")
    max_queue_delay_ms: float = Field(0.0, ge=0.0, le=1000.0, description="hold an idle runner this long for more")
    max_queries: int = Field(100_000, ge=1, description="most queries in one request")
    # grpcio 1.86 copies each answer whole into its C core on the event-loop thread with the GIL held (~1.35 ms
    # per MB here, ~85 ms for the 62.9 MB answer of 100 000 queries): health waits meanwhile. 8 192 queries are
    # ~5.2 MB, a ~7 ms copy; gRPC health p99 during answers of the cap was >= the 50 ms target in 8 of 18 rounds
    # with 16 384 (~14 ms), in 2 of 17 with 8 192, on the shared 2 cores (docs/benchmarks.md, "Load and memory").
    # The same as --chunk-queries' default.
    grpc_max_answer_queries: int = Field(
        GRPC_MAX_ANSWER_QUERIES, ge=1,
        description="most queries (trajectories) one gRPC answer message carries: Predict, PredictGrid (the grid's "
        "points), ModelInfer and each stream answer (~650 bytes a query: 8 192 ~ 5.3 MB); at most --max-queries "
        "(the default is lowered to it). Larger batches: several calls or PredictStream messages, or REST (its "
        "answers are streamed)",
    )  # fmt: skip
    max_body_mb: float = Field(64.0, gt=0.0, description="largest request body [MiB] (REST and gRPC)")
    strict: bool = Field(False, description="reject queries outside the model's input domain by default")
    poll_interval_s: float = Field(2.0, gt=0.0, le=3600.0, description="registry scan period for new versions")
    shutdown_grace_s: float = Field(30.0, ge=0.0, description="time in-flight requests get after SIGTERM")
    # Memory and load: the limits a hostile or unlucky client would otherwise exhaust (docs/benchmarks.md, "Memory").
    chunk_queries: int = Field(
        8192, ge=1, description="most queries per onnxruntime call (at most 256 in any case: batches run in "
        "cache-sized slices, which bounds memory)",
    )  # fmt: skip
    max_loaded_versions: int = Field(
        2, ge=0, description="versions of a model kept loaded besides its default (the most recently used); "
        "others load when pinned, evicting the least recently used; 0: pinning another version is refused",
    )  # fmt: skip
    max_connections: int = Field(
        1000, ge=1, description="open connections, REST and gRPC each; more are closed (REST: after a 503 answer; "
        "gRPC: at accept, the client sees UNAVAILABLE)",
    )  # fmt: skip
    max_concurrent_requests: int = Field(
        256, ge=1, description="REST requests and gRPC calls handled at once (each; an open gRPC stream is a call); "
        "more get 503 / RESOURCE_EXHAUSTED; health is never counted",
    )  # fmt: skip
    header_timeout_s: float = Field(10.0, gt=0.0, description="time a REST client has for a request's headers [s]")
    body_timeout_s: float = Field(30.0, gt=0.0, description="time a REST client has for a request's body [s]")
    idle_timeout_s: float = Field(30.0, gt=0.0, description="an idle REST keep-alive connection is closed after [s]")
    grpc_keepalive_s: float = Field(60.0, gt=0.0, description="gRPC keepalive ping period of a connection [s]")
    grpc_keepalive_timeout_s: float = Field(20.0, gt=0.0, description="a gRPC ping unanswered this long closes [s]")
    grpc_max_idle_s: float = Field(300.0, gt=0.0, description="a gRPC connection without calls is closed after [s]")
    wait_for_models: bool = Field(
        False, description="start even if the models directory is missing (not ready until a model appears)"
    )
    log_level: str = Field("info", pattern="^(debug|info|warning|error)$", description="log level")
    # uvloop and httptools (both C) against asyncio and h11, side by side: 50-trajectory JSON requests 0.91-0.95x
    # the p50, 0.89x the server's CPU (docs/benchmarks.md, "REST JSON, 50 trajectories: third pass"); the
    # pure-Python pair stays selectable (the connection limits work with both).
    event_loop: str = Field("uvloop", pattern="^(uvloop|asyncio)$", description="the event loop: uvloop or asyncio")
    http_parser: str = Field("httptools", pattern="^(httptools|h11)$", description="REST's HTTP/1.1 parser")

    @model_validator(mode="after")
    def _distinct_ports(self) -> ServeSettings:
        if self.http_port and self.http_port == self.grpc_port:
            raise ValueError(f"http_port and grpc_port are both {self.http_port}")
        return self

    @model_validator(mode="after")
    def _grpc_answer_cap(self) -> ServeSettings:
        if self.grpc_max_answer_queries > self.max_queries:
            if "grpc_max_answer_queries" in self.model_fields_set:
                raise ValueError(
                    f"grpc_max_answer_queries (--grpc-max-answer-queries) {self.grpc_max_answer_queries} exceeds "
                    f"max_queries (--max-queries) {self.max_queries}: no request may hold that many queries; lower "
                    "it or raise max_queries"
                )
            self.grpc_max_answer_queries = self.max_queries  # the default, under a lowered --max-queries
        return self

    @model_validator(mode="after")
    def _access(self) -> ServeSettings:
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together (TLS needs both)")
        for path in (self.tls_cert, self.tls_key, self.auth_token_file):
            if path is not None and not path.is_file():
                raise ValueError(f"{path} is not a readable file")
        if self.auth_token is not None and self.auth_token_file is not None:
            raise ValueError("give auth_token or auth_token_file, not both")
        if self.auth_token_file is not None:
            lines = self.auth_token_file.read_text().splitlines()
            self._token = lines[0].strip() if lines else ""
        elif self.auth_token is not None:
            self._token = self.auth_token.get_secret_value().strip()
        if self._token is not None and len(self._token) < 16:
            raise ValueError("the bearer token must be at least 16 characters")
        return self

    @property
    def token(self) -> str | None:
        """The bearer token clients must send (from auth_token or auth_token_file), None: no authentication."""
        return self._token

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    @property
    def max_body_bytes(self) -> int:
        return int(self.max_body_mb * 1024 * 1024)

    @staticmethod
    def load(**overrides: Any) -> ServeSettings:
        """Environment plus the given overrides (flags); ``None`` overrides are ignored."""
        given = {k: v for k, v in overrides.items() if v is not None}
        try:
            return ServeSettings(**given)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors()
            )
            raise SettingsError(f"invalid server settings: {problems}") from None
