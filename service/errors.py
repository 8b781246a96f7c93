"""The one set of domain exceptions. Transports map them to HTTP and gRPC status codes in one place each."""

from __future__ import annotations


class MpRbfnError(Exception):
    """Base class: a problem the caller can act on (never an internal bug)."""


class InvalidQueryError(MpRbfnError, ValueError):
    """Queries of the wrong shape, non-finite, or physically impossible (e.g. negative speed)."""
