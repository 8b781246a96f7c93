"""Noise and stale state (issue 13, item 6), against the real server on loopback: a client that goes away
mid-body is one log line, not an error with tracebacks; a model directory removed from the registry is logged
and leaves no stale gauges; a port in use stops ``mp-rbfn serve`` with the address and nothing else."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from .conftest import MODEL, Server, publish_small, start_server


def _disconnect_mid_body(http_url: str, path: str) -> None:
    host, port = http_url.split("//")[1].split(":")
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        head = f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n"
        sock.sendall(head.encode() + b'{"queries": [[10, 0, 30')


def _wait_for(predicate: object, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():  # type: ignore[operator]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_a_client_gone_mid_body_is_one_line(server: Server) -> None:
    paths = ["/v1/trajectories", "/v1/trajectories/grid", f"/v2/models/{MODEL}/infer"] * 10
    start = len(server.log)

    def since() -> str:
        return "".join(server.log[start:])

    for path in paths:
        _disconnect_mid_body(server.http_url, path)
    _wait_for(lambda: since().count("went away during") >= len(paths))
    time.sleep(0.3)  # anything else it would log comes now
    text = since()
    assert text.count("went away during") == len(paths) == len(text.splitlines()), text
    assert "Traceback" not in text and "Exception in ASGI application" not in text and " ERROR " not in text
    metrics = httpx.get(f"{server.http_url}/metrics").text
    assert re.search(r'mprbfn_request_failures_total\{error="disconnected",transport="rest"\} ([\d.]+)', metrics)


@pytest.fixture()
def two_models(tmp_path: Path, models_dir: Path) -> Iterator[tuple[Server, Path]]:
    root = tmp_path / "models"
    shutil.copytree(models_dir / MODEL, root / MODEL)
    publish_small(root, seed=3, name="other")
    publish_small(root, seed=4, name="other")
    srv = start_server(root)
    yield srv, root
    assert srv.stop() == 0


def _gauges(http_url: str, model: str) -> dict[str, float]:
    text = httpx.get(f"{http_url}/metrics").text
    pattern = rf'^(mprbfn_model_\w+)\{{model="{re.escape(model)}"\}} ([\d.e+-]+)$'
    return {m[1]: float(m[2]) for m in re.finditer(pattern, text, re.MULTILINE)}


def test_a_removed_model_directory_is_logged_and_leaves_no_stale_gauges(two_models: tuple[Server, Path]) -> None:
    server, root = two_models
    before = _gauges(server.http_url, "other")
    assert before["mprbfn_model_versions_loaded"] >= 1  # how many stay loaded is the version policy's business
    assert before["mprbfn_model_newest_version"] == before["mprbfn_model_default_version"] == 2.0
    shutil.rmtree(root / "other")
    _wait_for(lambda: "model other is gone from the registry" in server.log_text())
    assert _gauges(server.http_url, "other") == {"mprbfn_model_versions_loaded": 0.0}
    assert _gauges(server.http_url, MODEL)["mprbfn_model_versions_loaded"] == 1.0  # the other model untouched
    assert httpx.get(f"{server.http_url}/v1/models/other").status_code == 404


@pytest.fixture()
def busy_port() -> Iterator[int]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


@pytest.mark.parametrize(("flag", "other", "transport"), [
    ("--http-port", "--grpc-port", "REST"),
    ("--grpc-port", "--http-port", "gRPC"),
])  # fmt: skip
def test_a_port_in_use_stops_serve_with_the_address(
    models_dir: Path, busy_port: int, flag: str, other: str, transport: str
) -> None:
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "serve", "--models-dir", str(models_dir), "--host", "127.0.0.1",
           flag, str(busy_port), other, "0", "--threads", "1"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert f"cannot listen for {transport} on 127.0.0.1:{busy_port}" in done.stderr, done.stderr
    assert "excepthook" not in done.stderr and "Traceback" not in done.stderr, done.stderr
