"""Lifecycle against the real server: hot reload under load, failed loads, pinned versions, SIGTERM draining;
and the dynamic batcher on its own."""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from mp_rbfn.service.core.sessions import DynamicBatcher
from mp_rbfn.service.registry import publish

from .conftest import MODEL, publish_small, sample_queries, start_server

MANIFEST = {
    "architecture": {}, "time_grid_s": [], "state_order": [], "vehicle": {}, "ocp_weights": {}, "input_domain": {},
    "training_data": {}, "metrics": {}, "training_time_s": 0.0, "library_versions": {},
}  # fmt: skip


# One load thread's record: (outcome, version) per request in the order it sent them; outcome is the HTTP status
# (200 for a gRPC answer) or the repr of the exception a request raised (a reset, a timeout, a gRPC error), so a
# failing request is recorded and never kills its thread silently.
Record = list[tuple[object, int | None]]


def _hammer_rest(url: str, stop: threading.Event, out: Record, version: int | None) -> None:
    q = sample_queries(20).tolist()
    with httpx.Client(base_url=url, timeout=30) as client:
        while not stop.is_set():
            body: dict[str, object] = {"queries": q}
            if version is not None:
                body["version"] = version
            try:
                r = client.post("/v1/trajectories", json=body)
                out.append((r.status_code, r.json().get("version")))
            except Exception as exc:  # recorded: the test fails on it
                out.append((repr(exc), None))


def _hammer_grpc(target: str, stop: threading.Event, out: Record, version: int | None) -> None:
    from mp_rbfn.service.clients.grpc_client import GrpcClient

    q = sample_queries(20)
    with GrpcClient(target, timeout_s=30) as client:
        while not stop.is_set():
            try:
                out.append((200, client.predict(q, version=version).version))
            except Exception as exc:
                out.append((repr(exc), None))


def _wait_for(predicate: object, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@pytest.mark.parametrize("flags", [(), ("--batching",)], ids=["plain", "batching"])
def test_a_new_version_is_picked_up_under_load_without_a_failed_request(tmp_path: Path, flags: tuple[str]) -> None:
    publish_small(tmp_path, seed=1)
    server = start_server(tmp_path, *flags)
    try:
        stop = threading.Event()
        loads: dict[str, Record] = {f"{kind}-{i}": [] for kind in ("rest", "grpc") for i in range(2)}
        pinned: dict[str, Record] = {"rest-pinned": [], "grpc-pinned": []}
        threads = []
        for name, record in {**loads, **pinned}.items():
            hammer = _hammer_rest if name.startswith("rest") else _hammer_grpc
            target = server.http_url if name.startswith("rest") else server.grpc_target
            version = 1 if name.endswith("pinned") else None
            threads.append(threading.Thread(target=hammer, args=(target, stop, record, version), name=name))
        for t in threads:
            t.start()
        _wait_for(lambda: all(len(r) > 10 for r in loads.values()))
        publish_small(tmp_path, seed=2)
        # every unpinned load thread sees the new version, then keeps getting it
        _wait_for(lambda: all(r and r[-1][1] == 2 for r in loads.values()))
        counts = {name: len(r) for name, r in loads.items()}
        _wait_for(lambda: all(len(r) >= counts[name] + 10 for name, r in loads.items()))
        stop.set()
        for t in threads:
            t.join(timeout=60)
            assert not t.is_alive(), t.name
        for name, record in {**loads, **pinned}.items():
            outcomes = {outcome for outcome, _ in record}
            assert outcomes == {200}, (name, outcomes - {200})
        for name, record in loads.items():
            versions = [v for _, v in record]
            switch = versions.index(2)
            # before the switch only version 1; after it, never version 1 again
            assert set(versions[:switch]) == {1} and set(versions[switch:]) == {2}, name
            assert len(versions) - switch >= 10, name
        for name, record in pinned.items():
            assert {v for _, v in record} == {1} and len(record) > 10, name  # a pinned version keeps answering
        assert "loaded model mp-rbfn version 2" in server.log_text()
    finally:
        assert server.stop() == 0


def test_a_version_that_fails_to_load_leaves_the_current_one_serving(tmp_path: Path) -> None:
    publish_small(tmp_path, seed=1)
    server = start_server(tmp_path)
    try:
        publish(tmp_path, MODEL, b"these bytes are not an ONNX graph", MANIFEST)  # checksum fine, graph not
        _wait_for(lambda: "version 2 failed to load" in server.log_text())
        r = httpx.post(f"{server.http_url}/v1/trajectories", json={"queries": [[10, 0, 30, 0, 0]]})
        assert r.status_code == 200 and r.json()["version"] == 1
        metrics = httpx.get(f"{server.http_url}/metrics").text
        assert 'mprbfn_model_loads_total{model="mp-rbfn",outcome="failed",version="2"} 1.0' in metrics
        v3 = publish_small(tmp_path, seed=3)
        (tmp_path / MODEL / str(v3) / "model.onnx").write_bytes(b"corrupted after publishing")
        _wait_for(lambda: "version 3 failed to load" in server.log_text())
        assert "does not match the manifest" in server.log_text()
        r = httpx.post(f"{server.http_url}/v1/trajectories", json={"queries": [[10, 0, 30, 0, 0]], "version": 3})
        assert r.status_code == 404 and "no version 3" in r.json()["error"]
        assert httpx.get(f"{server.http_url}/v2/health/ready").status_code == 200
    finally:
        assert server.stop() == 0


def test_sigterm_finishes_in_flight_requests_refuses_new_ones_and_exits_zero(tmp_path: Path) -> None:
    publish_small(tmp_path, seed=1)
    server = start_server(tmp_path)
    q = sample_queries(20_000).tobytes()
    half_sent, release = threading.Event(), threading.Event()
    outcome: list[tuple[int, int]] = []  # (status, body length), asserted in the test's own thread
    errors: list[str] = []

    def body() -> Iterator[bytes]:
        # Half the body, then wait until the test has checked the draining server: the request is certainly in
        # flight when the signal arrives and still in flight while new requests are tried.
        yield q[: len(q) // 2]
        half_sent.set()
        release.wait(timeout=60)
        yield q[len(q) // 2 :]

    def in_flight_request() -> None:
        binary = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream",
                  "Content-Length": str(len(q))}  # fmt: skip
        try:
            r = httpx.post(f"{server.http_url}/v1/trajectories", content=body(), timeout=60, headers=binary)
            outcome.append((r.status_code, len(r.content)))
        except Exception as exc:
            errors.append(repr(exc))

    worker = threading.Thread(target=in_flight_request)
    worker.start()
    try:
        assert half_sent.wait(timeout=30)
        server.proc.send_signal(signal.SIGTERM)
        _wait_for(lambda: "shutting down" in server.log_text())
        # while the request above is still in flight (and the process alive), nothing new is accepted: the
        # listeners close within a poll of the server loop after the log line, so retry for up to 5 s
        from mp_rbfn.service.clients.grpc_client import GrpcClient
        from mp_rbfn.service.clients.rest_client import ServiceError

        def rest_refused() -> bool:
            try:
                httpx.post(f"{server.http_url}/v1/trajectories", json={"queries": [[10, 0, 30, 0, 0]]}, timeout=2)
            except httpx.TransportError:
                return True
            return False

        def grpc_refused() -> bool:
            with GrpcClient(server.grpc_target, timeout_s=2) as client:
                try:
                    client.predict([[10, 0, 30, 0, 0]])
                except ServiceError as exc:
                    return exc.status in ("UNAVAILABLE", "DEADLINE_EXCEEDED", "CANCELLED")
            return False

        _wait_for(rest_refused, timeout=5)
        _wait_for(grpc_refused, timeout=5)
        assert not outcome and worker.is_alive()  # the first request is still waiting for the rest of its body
        assert server.proc.poll() is None  # still draining the request in flight
    finally:
        release.set()
        worker.join(timeout=60)
    assert errors == []
    assert outcome == [(200, 20_000 * (31 * 5 * 4 + 1 + 4 + 4))]  # trajectories + in_domain, p_feasible, violation
    assert server.proc.wait(timeout=60) == 0
    assert "stopped" in server.log_text()


# ----------------------------------------------------------------------------------------------
def test_the_batcher_coalesces_concurrent_requests_and_splits_the_answers() -> None:
    calls: list[int] = []

    def run(batch: np.ndarray) -> np.ndarray:
        calls.append(len(batch))
        time.sleep(0.01)
        return np.repeat(batch[:, None, :], 31, axis=1) * 2.0

    async def scenario() -> list[np.ndarray]:
        with cf.ThreadPoolExecutor(2) as pool:
            batcher = DynamicBatcher(run, pool, runners=1, max_batch=1000, max_delay_s=0.0)
            requests = [np.full((i + 1, 5), float(i), np.float32) for i in range(30)]
            answers = await asyncio.gather(*(batcher.submit(r) for r in requests))
            for r, a in zip(requests, answers, strict=True):
                np.testing.assert_array_equal(a, np.repeat(r[:, None, :], 31, axis=1) * 2.0)
            return answers

    answers = asyncio.run(scenario())
    assert len(answers) == 30 and sum(calls) == sum(range(1, 31))
    assert len(calls) < 10  # 30 requests, one runner: the first goes alone, the rest wait and ride together


def test_the_batcher_respects_its_batch_limit_and_survives_a_failing_run() -> None:
    calls: list[int] = []

    def run(batch: np.ndarray) -> np.ndarray:
        calls.append(len(batch))
        if (batch < 0).any():
            raise RuntimeError("boom")
        time.sleep(0.005)
        return np.zeros((len(batch), 31, 5), np.float32)

    async def scenario() -> list[object]:
        with cf.ThreadPoolExecutor(2) as pool:
            batcher = DynamicBatcher(run, pool, runners=1, max_batch=10, max_delay_s=0.0)
            good = [batcher.submit(np.zeros((4, 5), np.float32)) for _ in range(9)]
            bad = batcher.submit(np.full((1, 5), -1.0, np.float32))
            return await asyncio.gather(*good, bad, return_exceptions=True)

    results = asyncio.run(scenario())
    assert max(calls) <= 10
    assert isinstance(results[-1], RuntimeError)
    assert sum(isinstance(r, np.ndarray) for r in results) >= 6  # only the batch holding the bad rows fails
