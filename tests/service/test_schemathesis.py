"""Property-based fuzzing of the whole REST API with schemathesis against the real server on loopback.

Every operation of the server's own OpenAPI document (``/openapi.json``) gets a bounded number of generated
requests, valid (positive) and invalid (negative) ones. The run fails on any 5xx, on a status the document
does not list for the route, on a content type it does not declare, and on a body that breaks the
response schema (an error must be ``{"error": str}``, an answer its model). Bounded: ``EXAMPLES`` cases per
operation and mode, no shrinking, derandomised (the same cases every run), well under a minute on 2 busy
cores (``DEADLINE_S``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from .conftest import Server, start_server

EXAMPLES = 16  # per operation and generation mode
DEADLINE_S = 50.0
CHECKS = [
    schemathesis.checks.not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]


def _run_operation(operation: Any, mode: GenerationMode, session: requests.Session, failures: list[str]) -> int:
    calls = 0

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(
        max_examples=EXAMPLES, deadline=None, derandomize=True, database=None, phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )  # fmt: skip
    def run(case: Any) -> None:
        nonlocal calls
        calls += 1
        try:
            case.call_and_validate(session=session, checks=CHECKS, timeout=30)
        except Exception as exc:  # collected, not raised: one report names every operation that failed
            report = f"{operation.label} ({mode.value}): {type(exc).__name__}: {str(exc)[:1500]}"
            if len(failures) < 20:
                failures.append(report)

    try:
        run()
    except Unsatisfiable:  # nothing to negate (an operation without parameters or body): no negative cases
        assert mode is GenerationMode.NEGATIVE, operation.label
    return calls


@pytest.fixture(scope="module")
def server(models_dir: Path) -> Iterator[Server]:
    """Its own server: a small query limit keeps generated grids (default ranges at 28 m/s: ~10^5 points) fast."""
    srv = start_server(models_dir, "--max-queries", "2000", "--max-body-mb", "1")
    yield srv
    assert srv.stop() == 0


@pytest.mark.timeout(180)
def test_every_operation_survives_generated_requests(server: Server) -> None:
    schema = schemathesis.openapi.from_url(f"{server.http_url}/openapi.json")
    schema.config.update(base_url=server.http_url)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15, [op.label for op in operations]
    failures: list[str] = []
    start, calls = time.monotonic(), 0
    with requests.Session() as session:
        for operation in operations:
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
                calls += _run_operation(operation, mode, session, failures)
    elapsed = time.monotonic() - start
    assert not failures, "\n\n".join(failures)
    assert calls >= len(operations) * EXAMPLES, calls
    print(f"schemathesis: {calls} cases over {len(operations)} operations in {elapsed:.1f} s")
    assert elapsed < DEADLINE_S, f"{calls} cases took {elapsed:.1f} s"
    text = server.log_text()
    assert "internal error" not in text, text[-3000:]
