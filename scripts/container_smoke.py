"""The checks of scripts/container-smoke.sh that need Python: the compose file adapted to host networking,
predictions compared with the bare ONNX model, readiness, SIGTERM draining, nginx's balancing.

Run with the project's virtual environment (onnxruntime, httpx, grpc, pyyaml, the clients)::

    .venv/bin/python scripts/container_smoke.py predict --rest http://127.0.0.1:18000 --grpc 127.0.0.1:18051 \
        --onnx models/mp-rbfn/1/model.onnx --version 1

Every wait is bounded; every failed check exits non-zero with a line saying what was expected.
"""

from __future__ import annotations

import argparse
import copy
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

README_QUERY = [10.0, 0.0, 30.0, 2.0, 0.16]  # the README's curl example
TOLERANCE = 1e-5  # onnxruntime here and in the image, different thread counts: reductions may round differently


class CheckFailed(Exception):
    pass


def log(message: str) -> None:
    print(f"[smoke.py] {message}", flush=True)


# ----------------------------------------------------------------------------------------------
# compose: docker/docker-compose.yml for host networking (no bridge, no DNS; traffic on loopback only)
# ----------------------------------------------------------------------------------------------
def ports(text: str) -> tuple[int, int]:
    http, grpc = (int(p) for p in text.split(","))
    return http, grpc


def server_env(service: dict[str, Any], http: int, grpc: int) -> None:
    env = dict(service.get("environment") or {})
    env.update({"MPRBFN_HOST": "127.0.0.1", "MPRBFN_HTTP_PORT": str(http), "MPRBFN_GRPC_PORT": str(grpc)})
    service["environment"] = env


def host_network(service: dict[str, Any]) -> None:
    service.pop("ports", None)
    service.pop("build", None)  # the images are built (and checked) before compose runs
    service["network_mode"] = "host"


def derive_compose(args: argparse.Namespace) -> int:
    """The same services, volumes, health checks, limits and grace periods; what changes is only what host
    networking forces: each server listens on 127.0.0.1 on its own ports (MPRBFN_HTTP_PORT/GRPC_PORT, which the
    health check follows), the replicas are listed one by one (no Docker DNS to round-robin a service name), and
    nginx gets docker/nginx.conf with those upstreams and listen addresses substituted."""
    import yaml

    compose = yaml.safe_load(Path(args.compose).read_text())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    services: dict[str, Any] = compose["services"]
    compose["name"] = args.project
    for name, service in services.items():
        host_network(service)
        if service.get("image", "").startswith("mp-rbfn-server"):
            service["image"] = args.server_image
        elif service.get("image", "").startswith("mp-rbfn-trainer") and args.trainer_image:
            service["image"] = args.trainer_image
        if name == "server":
            server_env(service, *ports(args.server_ports))

    replica = services.pop("server-replica")
    replica_count = int((replica.get("deploy") or {}).get("replicas", 1))
    if replica_count != len(args.replica_ports):
        raise CheckFailed(f"the compose file runs {replica_count} replicas; {len(args.replica_ports)} port pairs given")
    replica_names = []
    for n, pair in enumerate(args.replica_ports, start=1):
        one = copy.deepcopy(replica)
        one["deploy"].pop("replicas", None)
        server_env(one, *ports(pair))
        services[f"server-replica-{n}"] = one
        replica_names.append(f"server-replica-{n}")

    nginx = services["nginx"]
    nginx["image"] = args.nginx_image
    condition = nginx["depends_on"]["server-replica"]
    nginx["depends_on"] = {name: dict(condition) for name in replica_names}
    nginx_http, nginx_grpc = ports(args.nginx_ports)
    conf = out / "nginx.conf"
    conf.write_text(derive_nginx_conf(Path(args.nginx_conf).read_text(), args.replica_ports, nginx_http, nginx_grpc))
    nginx["volumes"] = [f"{conf}:/etc/nginx/nginx.conf:ro"]
    nginx["healthcheck"]["test"] = [
        "CMD",
        "wget",
        "-q",
        "-O",
        "/dev/null",
        f"http://127.0.0.1:{nginx_http}/v2/health/ready",
    ]
    (out / "compose.yml").write_text(yaml.safe_dump(compose, sort_keys=False))
    log(f"wrote {out / 'compose.yml'} and {conf}")
    return 0


def derive_nginx_conf(text: str, replica_ports: list[str], http: int, grpc: int) -> str:
    def substitute(pattern: str, replacement: str, text: str) -> str:
        new, count = re.subn(pattern, replacement, text, flags=re.MULTILINE)
        if count != 1:
            raise CheckFailed(f"docker/nginx.conf: expected one match of {pattern!r}, found {count}")
        return new

    pairs = [ports(p) for p in replica_ports]
    text = substitute(r"^\s*resolver .*\n", "", text)
    http_servers = "".join(f"        server 127.0.0.1:{h};\n" for h, _ in pairs)
    grpc_servers = "".join(f"        server 127.0.0.1:{g};\n" for _, g in pairs)
    text = substitute(r"^\s*server server-replica:8000 resolve;\n", http_servers, text)
    text = substitute(r"^\s*server server-replica:50051 resolve;\n", grpc_servers, text)
    text = substitute(r"listen 8000;", f"listen 127.0.0.1:{http};", text)
    text = substitute(r"listen 50051;", f"listen 127.0.0.1:{grpc};", text)
    return "# derived from docker/nginx.conf by scripts/container_smoke.py (host networking)\n" + text


# ----------------------------------------------------------------------------------------------
# predictions
# ----------------------------------------------------------------------------------------------
def smoke_queries(count: int) -> np.ndarray:
    """The README's query and in-domain queries around it (moderate speeds, end poses ahead)."""
    rng = np.random.default_rng(7)
    q = np.column_stack(
        [
            rng.uniform(5.0, 15.0, count),
            rng.uniform(-0.05, 0.05, count),
            rng.uniform(20.0, 40.0, count),
            rng.uniform(-4.0, 4.0, count),
            rng.uniform(-0.3, 0.3, count),
        ]
    )
    q[0] = README_QUERY
    return q.astype(np.float32)


def bare_model(onnx_path: str, queries: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    from mp_rbfn.kernel.contract import INPUT_NAME, OUTPUT_NAME

    session = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    (out,) = session.run([OUTPUT_NAME], {INPUT_NAME: queries})
    return np.asarray(out)


def compare(what: str, got: Any, want: np.ndarray, version: int | None) -> None:
    trajectories = np.asarray(got.trajectories)
    if trajectories.shape != want.shape:
        raise CheckFailed(f"{what}: shape {trajectories.shape}, the bare model's is {want.shape}")
    diff = float(np.max(np.abs(trajectories - want)))
    if not diff <= TOLERANCE:
        raise CheckFailed(f"{what}: max |difference| to the bare model {diff:.3g} > {TOLERANCE}")
    if version is not None and got.version != version:
        raise CheckFailed(f"{what}: answered by version {got.version}, expected {version}")
    log(f"ok: {what}: {len(want)} trajectories of version {got.version} equal the bare model (max diff {diff:.2g})")


def predict(args: argparse.Namespace) -> int:
    from mp_rbfn.service.clients.grpc_client import GrpcClient
    from mp_rbfn.service.clients.rest_client import RestClient

    queries = smoke_queries(args.count)
    want = bare_model(args.onnx, queries)
    pin = args.version if args.pin else None  # else the unpinned default must be args.version
    for rest in args.rest or []:
        with RestClient(rest, timeout_s=30) as client:
            compare(f"REST {rest} (JSON, 1 query)", client_json(rest, queries[:1], pin), want[:1], args.version)
            compare(f"REST {rest} (binary)", client.predict(queries, version=pin), want, args.version)
    for target in args.grpc or []:
        with GrpcClient(target, timeout_s=30) as client:
            compare(f"gRPC {target} Predict", client.predict(queries, version=pin), want, args.version)
            with client.stream(timeout_s=30) as stream:
                answer = stream.predict(queries[:8], version=pin)
                compare(f"gRPC {target} PredictStream", answer, want[:8], args.version)
    return 0


class _Json:
    def __init__(self, body: dict[str, Any]) -> None:
        self.trajectories = np.asarray(body["trajectories"], dtype=np.float32)
        self.version = int(body["version"])


def client_json(rest: str, queries: np.ndarray, version: int | None = None) -> _Json:
    import httpx

    body: dict[str, Any] = {"queries": queries.tolist()}
    if version is not None:
        body["version"] = version
    r = httpx.post(f"{rest}/v1/trajectories", json=body, timeout=30)
    if r.status_code != 200:
        raise CheckFailed(f"REST {rest}: HTTP {r.status_code}: {r.text[:300]}")
    return _Json(r.json())


# ----------------------------------------------------------------------------------------------
# waits
# ----------------------------------------------------------------------------------------------
def wait_ready(args: argparse.Namespace) -> int:
    """Until /v2/health/ready answers 200 and, with --version, that version answers (--pin: when asked for)."""
    import httpx

    deadline = time.monotonic() + args.timeout
    last = "no answer"
    while time.monotonic() < deadline:
        try:
            r = httpx.get(f"{args.rest}/v2/health/ready", timeout=3)
            last = f"HTTP {r.status_code}"
            if r.status_code == 200:
                if args.version is None:
                    log(f"ok: {args.rest} ready")
                    return 0
                answer = client_json(args.rest, smoke_queries(1), args.version if args.pin else None)
                last = f"ready, answered by version {answer.version}"
                if answer.version == args.version:
                    log(f"ok: {args.rest} ready, answering with version {args.version}")
                    return 0
        except (httpx.HTTPError, CheckFailed) as exc:
            last = f"{type(exc).__name__}: {exc}"
        time.sleep(0.5)
    want = "ready" if args.version is None else f"ready with version {args.version}"
    raise CheckFailed(f"{args.rest} not {want} within {args.timeout} s (last: {last})")


def podman(*argv: str, timeout: float = 60) -> str:
    out = subprocess.run(["podman", *argv], capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        raise CheckFailed(f"podman {' '.join(argv)}: exit {out.returncode}: {out.stderr.strip()[:500]}")
    return out.stdout.strip()


def drain(args: argparse.Namespace) -> int:
    """SIGTERM while a large request is in flight: the request completes, the container exits 0 in the grace."""
    import httpx

    queries = smoke_queries(args.queries)
    result: dict[str, Any] = {}

    def in_flight() -> None:
        try:
            r = httpx.post(
                f"{args.rest}/v1/trajectories",
                content=queries.tobytes(),
                headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"},
                timeout=args.grace + 10,
            )
            result.update(status=r.status_code, bytes=len(r.content), shape=r.headers.get("x-shape"))
            result["done"] = time.monotonic()
        except httpx.HTTPError as exc:
            result["error"] = f"{type(exc).__name__}: {exc}"

    worker = threading.Thread(target=in_flight, daemon=True)
    started = time.monotonic()
    worker.start()
    time.sleep(args.delay)
    podman("kill", "--signal", "TERM", args.container)
    signalled = time.monotonic()
    code = podman("wait", args.container, timeout=args.grace + 15)
    exited = time.monotonic() - signalled
    worker.join(timeout=args.grace + 15)
    if "error" in result or result.get("status") != 200:
        raise CheckFailed(f"the request in flight at SIGTERM did not complete: {result}")
    shape = f"{len(queries)},31,5"
    if result["shape"] != shape or result["bytes"] < len(queries) * 31 * 5 * 4:  # float32 trajectories first
        raise CheckFailed(f"the request in flight at SIGTERM got X-Shape {result['shape']}, {result['bytes']} bytes")
    if result["done"] <= signalled:
        raise CheckFailed("the request finished before SIGTERM was sent: nothing was in flight (raise --queries)")
    if code.strip() != "0":
        raise CheckFailed(f"the container exited {code} after SIGTERM, expected 0")
    if exited > args.grace:
        raise CheckFailed(f"the container took {exited:.1f} s after SIGTERM, more than the grace of {args.grace} s")
    log(
        f"ok: SIGTERM {signalled - started:.2f} s into a {len(queries)}-query request: it completed (HTTP 200), "
        f"the container exited 0 {exited:.1f} s after the signal (grace {args.grace} s)"
    )
    return 0


# ----------------------------------------------------------------------------------------------
# nginx balancing
# ----------------------------------------------------------------------------------------------
def trajectories_served(rest: str) -> float:
    import httpx

    text = httpx.get(f"{rest}/metrics", timeout=10).text
    return sum(float(m.group(1)) for m in re.finditer(r"^mprbfn_trajectories_total\{[^}]*\} (\S+)$", text, re.M))


def balance(args: argparse.Namespace) -> int:
    """Requests through nginx (REST and gRPC) equal the bare model and reach every replica."""
    before = [trajectories_served(r) for r in args.replica]
    predict(args)
    import httpx

    for _ in range(args.rounds):  # more requests, so round-robin has to spread them
        with httpx.Client(base_url=args.rest[0], timeout=30) as client:
            r = client.post("/v1/trajectories", json={"queries": [README_QUERY]})
            if r.status_code != 200:
                raise CheckFailed(f"through nginx: HTTP {r.status_code}")
    after = [trajectories_served(r) for r in args.replica]
    served = [a - b for a, b in zip(after, before, strict=True)]
    if not all(s > 0 for s in served):
        raise CheckFailed(f"nginx did not spread the requests over the replicas: trajectories served {served}")
    log(f"ok: nginx spread the requests over {len(served)} replicas (trajectories served: {served})")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("compose", help="docker/docker-compose.yml and nginx.conf for host networking")
    p.add_argument("--compose", default="docker/docker-compose.yml")
    p.add_argument("--nginx-conf", default="docker/nginx.conf")
    p.add_argument("--out", required=True)
    p.add_argument("--project", required=True)
    p.add_argument("--server-image", required=True)
    p.add_argument("--trainer-image", default="")
    p.add_argument("--nginx-image", required=True)
    p.add_argument("--server-ports", required=True, help="HTTP,GRPC")
    p.add_argument("--replica-ports", nargs="+", required=True, help="HTTP,GRPC for each replica")
    p.add_argument("--nginx-ports", required=True, help="HTTP,GRPC")
    p.set_defaults(run=derive_compose)

    for name, run in (("predict", predict), ("balance", balance)):
        p = sub.add_parser(name)
        p.add_argument("--rest", action="append", help="base URL (repeatable)")
        p.add_argument("--grpc", action="append", help="host:port (repeatable)")
        p.add_argument("--onnx", required=True, help="the bare model to compare with")
        p.add_argument("--version", type=int, help="the version expected to answer")
        p.add_argument("--pin", action="store_true", help="ask for --version (else: the unpinned default)")
        p.add_argument("--count", type=int, default=300)
        if name == "balance":
            p.add_argument("--replica", action="append", required=True, help="a replica's base URL (its /metrics)")
            p.add_argument("--rounds", type=int, default=10)
        p.set_defaults(run=run)

    p = sub.add_parser("wait-ready")
    p.add_argument("--rest", required=True)
    p.add_argument("--timeout", type=float, default=60)
    p.add_argument("--version", type=int)
    p.add_argument("--pin", action="store_true", help="ask for --version (else: the unpinned default)")
    p.set_defaults(run=wait_ready)

    p = sub.add_parser("drain")
    p.add_argument("--rest", required=True)
    p.add_argument("--container", required=True)
    p.add_argument("--grace", type=float, default=30)
    p.add_argument("--queries", type=int, default=50_000)
    p.add_argument("--delay", type=float, default=0.3, help="seconds between sending the request and SIGTERM")
    p.set_defaults(run=drain)

    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except CheckFailed as exc:
        print(f"[smoke.py] FAIL: {exc}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
