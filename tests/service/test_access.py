"""Access to the real server on loopback (issue 13, item 4): loopback by default, the optional bearer token on
REST and gRPC (health open), TLS on both with the Python clients trusting a given root certificate, and the
switches for gRPC reflection and /docs."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from mp_rbfn.service.clients.grpc_client import GrpcClient, channel_options, open_channel
from mp_rbfn.service.clients.rest_client import RestClient, ServiceError
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc
from mp_rbfn.service.settings import ServeSettings

from .conftest import Server, start_server

TOKEN = "s3cret-token-for-the-tests-0123456789"
GOOD = [10.0, 0.0, 30.0, 2.0, 0.16]
SERVING = health_pb2.HealthCheckResponse.SERVING


def test_the_default_bind_is_loopback(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MPRBFN_HOST", raising=False)
    assert ServeSettings().host == "127.0.0.1"


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"tls_cert": __file__}, "tls_cert and tls_key go together"),
        ({"auth_token": "short"}, "at least 16 characters"),
        ({"auth_token_file": "/no/such/token"}, "is not a readable file"),
    ],
)
def test_bad_access_settings_stop_the_server_with_a_message(settings: dict[str, str], message: str) -> None:
    from mp_rbfn.kernel.errors import SettingsError

    with pytest.raises(SettingsError, match=message):
        ServeSettings.load(**settings)


# ---------------------------------------------------------------------------------------------- token
@pytest.fixture(scope="module")
def token_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("token") / "token"
    path.write_text(TOKEN + "\n")
    path.chmod(0o600)
    return path


@pytest.fixture(scope="module")
def guarded(models_dir: Path, token_file: Path) -> Iterator[Server]:
    srv = start_server(models_dir, "--auth-token-file", str(token_file))
    yield srv
    assert srv.stop() == 0


def test_rest_needs_the_token_except_for_health(guarded: Server) -> None:
    base = guarded.http_url
    for path in ("/v2/health/live", "/v2/health/ready"):
        assert httpx.get(base + path).status_code == 200, path
    for path in ("/v1/models", "/v1/models/mp-rbfn", "/v1/models/mp-rbfn/versions/1", "/metrics", "/docs",
                 "/openapi.json", "/v2", "/v2/models/mp-rbfn", "/no/such/route"):  # fmt: skip
        r = httpx.get(base + path)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", (path, r.text)
        assert "bearer token" in r.json()["error"]
        wrong = httpx.get(base + path, headers={"Authorization": "Bearer not-the-token"})
        assert wrong.status_code == 401 and "not the server's" in wrong.json()["error"]
    assert httpx.get(base + "/v1/models", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    # refused before the body is read: a large body without a token is answered 401, not 413
    big = httpx.post(base + "/v1/trajectories", content=b"\0" * (2 << 20), headers={"content-type": "application/json"})
    assert big.status_code == 401


def test_the_openapi_document_shows_the_bearer_auth(guarded: Server, server: Server) -> None:
    """With a token: an HTTP bearer scheme, required by every operation but health, each documenting its 401;
    without one (the shared test server): neither."""
    doc = httpx.get(guarded.http_url + "/openapi.json", headers={"Authorization": f"Bearer {TOKEN}"}).json()
    (name, scheme), *others = doc["components"]["securitySchemes"].items()
    assert (name, scheme["type"], scheme["scheme"], others) == ("bearerAuth", "http", "bearer", [])
    operations = [(path, method, op) for path, methods in doc["paths"].items() for method, op in methods.items()]
    open_ = {(path, method) for path, method, _ in operations if path.startswith("/v2/health/")}
    assert open_ == {("/v2/health/live", "get"), ("/v2/health/ready", "get")}
    for path, method, op in operations:
        if (path, method) in open_:
            assert "security" not in op and "401" not in op["responses"], (path, method)
        else:
            assert op["security"] == [{"bearerAuth": []}], (path, method)
            assert op["responses"]["401"]["content"]["application/json"]["schema"] == {
                "$ref": "#/components/schemas/ErrorResponse"
            }, (path, method)
            assert "WWW-Authenticate" in op["responses"]["401"]["headers"]
    assert len(operations) - len(open_) >= 10  # the v1 and v2 routes, /metrics
    plain = httpx.get(server.http_url + "/openapi.json").json()
    assert "securitySchemes" not in plain["components"]
    assert not any("security" in op or "401" in op["responses"] for methods in plain["paths"].values()
                   for op in methods.values())  # fmt: skip


def test_the_rest_client_sends_the_token(guarded: Server) -> None:
    with RestClient(guarded.http_url, token=TOKEN) as client:
        assert client.predict(GOOD).trajectories.shape == (1, 31, 5)
    with RestClient(guarded.http_url) as client, pytest.raises(ServiceError, match="401"):
        client.predict(GOOD)


def test_grpc_needs_the_token_except_for_health(guarded: Server) -> None:
    with grpc.insecure_channel(guarded.grpc_target, options=channel_options()) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        assert health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status == SERVING
        stub = mpgrpc.MotionPrimitivesStub(channel)
        request = mppb.PredictRequest(queries=np.array([GOOD], "<f4").tobytes(), n=1)
        for metadata in (None, (("authorization", "Bearer wrong"),)):
            with pytest.raises(grpc.RpcError) as info:
                stub.Predict(request, timeout=10, metadata=metadata)
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED, info.value
            with pytest.raises(grpc.RpcError) as info:
                list(stub.PredictStream(iter([mppb.StreamRequest(predict=request)]), timeout=10, metadata=metadata))
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        reflection = reflection_pb2_grpc.ServerReflectionStub(channel)
        with pytest.raises(grpc.RpcError) as info:
            list(reflection.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        answer = stub.Predict(request, timeout=10, metadata=(("authorization", f"Bearer {TOKEN}"),))
        assert answer.n == 1


def test_the_grpc_client_sends_the_token_on_calls_and_streams(guarded: Server) -> None:
    with GrpcClient(guarded.grpc_target, token=TOKEN) as client:
        assert client.predict(GOOD).trajectories.shape == (1, 31, 5)
        with client.stream() as stream:
            assert stream.predict(GOOD).trajectories.shape == (1, 31, 5)
            assert len(stream.grid(10.0, 0.0).trajectories) > 0
    with GrpcClient(guarded.grpc_target) as client, pytest.raises(ServiceError, match="UNAUTHENTICATED"):
        client.predict(GOOD)


# ---------------------------------------------------------------------------------------------- TLS
@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed: no certificate to test TLS with")
    root = tmp_path_factory.mktemp("tls")
    cert, key = root / "cert.pem", root / "key.pem"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=localhost",
         "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost", "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return cert, key


@pytest.fixture(scope="module")
def secured(models_dir: Path, token_file: Path, certificate: tuple[Path, Path]) -> Iterator[Server]:
    cert, key = certificate
    srv = start_server(
        models_dir, "--auth-token-file", str(token_file), "--tls-cert", str(cert), "--tls-key", str(key),
        "--no-grpc-reflection", "--no-docs",
    )  # fmt: skip
    yield srv
    assert srv.stop() == 0


def test_rest_over_tls_with_the_clients_root_certificate(secured: Server, certificate: tuple[Path, Path]) -> None:
    assert secured.http_url.startswith("https://127.0.0.1:")
    with RestClient(secured.http_url, token=TOKEN, root_cert=certificate[0]) as client:
        assert client.predict(GOOD).trajectories.shape == (1, 31, 5)
    with pytest.raises(httpx.ConnectError):  # not trusted without the root certificate
        httpx.get(secured.http_url + "/v2/health/live")
    plain = secured.http_url.replace("https://", "http://")
    with pytest.raises(httpx.TransportError):  # no plaintext on a TLS port
        httpx.get(plain + "/v2/health/live", timeout=5).raise_for_status()


def test_grpc_over_tls_with_the_clients_root_certificate(secured: Server, certificate: tuple[Path, Path]) -> None:
    with GrpcClient(secured.grpc_target, token=TOKEN, root_cert=certificate[0]) as client:
        assert client.predict(GOOD).trajectories.shape == (1, 31, 5)
        with client.stream() as stream:
            assert stream.predict(GOOD).trajectories.shape == (1, 31, 5)
    with grpc.insecure_channel(secured.grpc_target) as channel:  # plaintext: no answer
        with pytest.raises(grpc.RpcError) as info:
            health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=5)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE


def test_the_reflection_and_docs_switches(secured: Server, certificate: tuple[Path, Path]) -> None:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    import ssl

    context = ssl.create_default_context(cafile=str(certificate[0]))
    for path in ("/docs", "/redoc", "/openapi.json"):
        assert httpx.get(secured.http_url + path, headers=headers, verify=context).status_code == 404, path
    with open_channel(secured.grpc_target, channel_options(), root_cert=certificate[0]) as channel:
        reflection = reflection_pb2_grpc.ServerReflectionStub(channel)
        metadata = (("authorization", f"Bearer {TOKEN}"),)
        requests = iter([reflection_pb2.ServerReflectionRequest(list_services="")])
        with pytest.raises(grpc.RpcError) as info:
            list(reflection.ServerReflectionInfo(requests, timeout=10, metadata=metadata))
        assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED
        health = health_pb2_grpc.HealthStub(channel)
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=10).status == SERVING
    assert "access: TLS on, bearer token required (health open), gRPC reflection off, /docs off" in secured.log_text()


def test_mp_rbfn_predict_sends_the_token(guarded: Server, token_file: Path) -> None:
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "predict", *map(str, GOOD), "--url", guarded.http_url, "--json"]
    env = {k: v for k, v in os.environ.items() if k != "MPRBFN_AUTH_TOKEN"}
    refused = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
    assert refused.returncode == 2 and "401" in refused.stderr and "bearer token" in refused.stderr, refused.stderr
    answered = subprocess.run([*cmd, "--token-file", str(token_file)], capture_output=True, text=True, timeout=60)
    assert answered.returncode == 0, answered.stderr
    assert len(json.loads(answered.stdout)["trajectory"]) == 31
    from_env = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env={**env, "MPRBFN_AUTH_TOKEN": TOKEN})
    assert from_env.returncode == 0, from_env.stderr
