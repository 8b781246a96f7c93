"""in_domain over the wire, REST JSON and gRPC, on a batch whose flags are known without the server's own rule:
queries inside the annulus, and ones beyond each edge of the domain (annulus, g-g at t = 0, final yaw)."""

from __future__ import annotations

import httpx

from mp_rbfn.service.clients.grpc_client import GrpcClient

from .conftest import Server

CASES = [
    ([10.0, 0.0, 30.0, 2.0, 0.16], True),
    ([10.0, 0.0, 120.0, 0.0, 0.0], False),  # beyond r_max(10 m/s) ~ 70 m
    ([20.0, 0.0, 10.0, 0.0, 0.0], False),  # inside r_min(20 m/s) ~ 17 m (stopping distance)
    ([20.0, 0.2, 50.0, 0.0, 0.0], False),  # 20^2 tan(0.2) / 2.6 = 31 m/s^2 lateral at t = 0
    ([10.0, 0.0, 30.0, 2.0, 1.7], False),  # final yaw beyond 1.6 rad
    ([0.0, -0.9, 5.0, -2.0, -1.0], True),
]
QUERIES = [q for q, _ in CASES]
WANT = [w for _, w in CASES]


def test_rest_json_flags(server: Server) -> None:
    r = httpx.post(f"{server.http_url}/v1/trajectories", json={"queries": QUERIES}, timeout=30)
    assert r.status_code == 200 and r.json()["in_domain"] == WANT


def test_grpc_flags(server: Server) -> None:
    with GrpcClient(server.grpc_target) as client:
        assert client.predict(QUERIES).in_domain.tolist() == WANT
