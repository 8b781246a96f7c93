"""The one set of domain exceptions, each carrying its HTTP status and gRPC status code.

Transports map an error once: REST reads ``http_status``, gRPC reads ``grpc_code`` (a ``grpc.StatusCode``
member name, kept as a string so this module imports nothing heavy).
"""

from __future__ import annotations


class MpRbfnError(Exception):
    """Base class: a problem the caller can act on (never an internal bug)."""

    http_status = 400
    grpc_code = "INVALID_ARGUMENT"


class InvalidQueryError(MpRbfnError, ValueError):
    """Queries of the wrong shape, non-finite, or physically impossible (e.g. negative speed)."""


class MalformedRequestError(MpRbfnError, ValueError):
    """A body that does not parse: bad JSON, bad protobuf, a tensor whose bytes do not match its shape."""


class ModelNotFoundError(MpRbfnError, LookupError):
    """No such model, or no such version of it."""

    http_status = 404
    grpc_code = "NOT_FOUND"


class ModelNotReadyError(MpRbfnError):
    """The model exists but no version of it is loaded (yet)."""

    http_status = 503
    grpc_code = "UNAVAILABLE"


class CorruptModelError(MpRbfnError):
    """A version whose files are missing, unreadable, or do not match their checksum."""

    http_status = 500
    grpc_code = "INTERNAL"


class BatchTooLargeError(MpRbfnError):
    """More queries in one request than the server's limit."""

    http_status = 413
    grpc_code = "RESOURCE_EXHAUSTED"


class PayloadTooLargeError(MpRbfnError):
    """A request body over the size limit."""

    http_status = 413
    grpc_code = "RESOURCE_EXHAUSTED"


class NotAcceptableError(MpRbfnError):
    """An Accept header (or Content-Type) naming an encoding the server does not speak."""

    http_status = 406
    grpc_code = "INVALID_ARGUMENT"


class UnsupportedMediaTypeError(MpRbfnError):
    """A request body in an encoding the server does not read."""

    http_status = 415
    grpc_code = "INVALID_ARGUMENT"


class UnauthenticatedError(MpRbfnError):
    """A request without the bearer token the server requires (or with another one)."""

    http_status = 401
    grpc_code = "UNAUTHENTICATED"


class ServerShuttingDownError(MpRbfnError):
    """The server is draining and accepts no new work."""

    http_status = 503
    grpc_code = "UNAVAILABLE"


class SettingsError(MpRbfnError, ValueError):
    """Invalid server configuration (flags or environment), found at start."""


class RequestTimeoutError(MpRbfnError):
    """A client that did not send its request (headers or body) within the server's timeout."""

    http_status = 408
    grpc_code = "DEADLINE_EXCEEDED"


class ServerBusyError(MpRbfnError):
    """More requests at once than the server's concurrency limit: retry shortly."""

    http_status = 503
    grpc_code = "RESOURCE_EXHAUSTED"


class QueryWidthError(InvalidQueryError):
    """A query of another width than the answering model's query fields (SPEC "Initial acceleration": a model's
    manifest declares its fields; the a0 variant takes six). The one message of server and clients alike."""

    def __init__(self, model: str, fields: tuple[str, ...] | list[str], got: int, row: int | None = None) -> None:
        where = f"query {row}: " if row is not None else ""
        super().__init__(f"{where}model {model} takes {len(fields)} fields ({', '.join(fields)}), got {got}")
        self.model, self.fields, self.got = model, tuple(fields), got


class OutputNotAvailableError(MpRbfnError):
    """An output asked of a model that does not have it (e.g. ``accelerations`` of a model published before them)."""
