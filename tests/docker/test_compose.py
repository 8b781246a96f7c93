"""docker/docker-compose.yml and nginx.conf against the real CLI parsers and the server settings."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from mp_rbfn.service.settings import ServeSettings
from tests.docker.helpers import (
    COMPOSE_FILE,
    DOCKER,
    DOCKERFILES,
    GRPC_PORT,
    HTTP_PORT,
    OUR_SERVICES,
    PROFILES,
    ROOT,
    SERVER_DOCKERFILE,
    SERVERS,
    TRAINER_DOCKERFILE,
    TRAINERS,
    argv_of,
    default,
    dockerfile_of,
    duration_s,
    env_of,
    final_stage,
    healthcheck_cmd,
    mounts,
    mp_rbfn_steps,
    parse_dask,
    parse_mp_rbfn,
    service,
)


def test_the_services_and_their_profiles_are_as_specified(compose: dict[str, Any]) -> None:
    assert "version" not in compose  # the compose specification: no version key
    assert {name: svc.get("profiles", []) for name, svc in compose["services"].items()} == PROFILES
    assert set(compose["volumes"]) == {"models", "data"}


def test_every_build_context_dockerfile_and_bind_mount_exists(compose: dict[str, Any]) -> None:
    for name, svc in compose["services"].items():
        if "build" in svc:
            assert (COMPOSE_FILE.parent / svc["build"]["context"]).resolve() == ROOT, name
            assert dockerfile_of(svc).is_file(), f"{name}: {dockerfile_of(svc)} is missing"
        for target, (source, _) in mounts(svc).items():
            if source.startswith((".", "/")):
                assert (COMPOSE_FILE.parent / source).exists(), f"{name}: {source} (for {target}) is missing"
            else:
                assert source in compose["volumes"], f"{name}: volume {source} is not declared"
    assert {dockerfile_of(service(compose, n)) for n in OUR_SERVICES} == {p.resolve() for p in DOCKERFILES}


@pytest.mark.parametrize("name", OUR_SERVICES)
def test_every_command_is_accepted_by_the_real_cli(compose: dict[str, Any], name: str) -> None:
    argv = argv_of(service(compose, name))
    if argv[0] == "dask":
        parse_dask(argv[1:])
    else:
        for args in mp_rbfn_steps(argv):
            parse_mp_rbfn(args)


@pytest.mark.parametrize("name", TRAINERS)
def test_the_trainer_pipelines_generate_train_and_publish_into_the_models_volume(
    compose: dict[str, Any], name: str
) -> None:
    svc = service(compose, name)
    gen, train, publish = (parse_mp_rbfn(args) for args in mp_rbfn_steps(argv_of(svc)))
    assert (gen.command, train.command, publish.command) == ("generate", "train", "publish")
    assert train.data == gen.out and publish.run == train.out
    volumes = mounts(svc)
    assert volumes[str(publish.models_dir)] == ("models", False)  # read-write: the servers see the new version
    data_dir = next(Path(target) for target, (source, _) in volumes.items() if source == "data")
    assert gen.out.is_relative_to(data_dir) and train.out.is_relative_to(data_dir)
    assert str(publish.models_dir) == env_of(final_stage(TRAINER_DOCKERFILE))["MPRBFN_MODELS_DIR"]
    if name == "trainer-distributed":
        assert gen.scheduler is not None
        scheduler_params = parse_dask(argv_of(service(compose, "dask-scheduler"))[1:])
        worker_params = parse_dask(argv_of(service(compose, "dask-worker"))[1:])
        assert gen.scheduler == worker_params["scheduler"] == f"tcp://dask-scheduler:{scheduler_params['port']}"
        assert set(svc["depends_on"]) == {"dask-scheduler", "dask-worker"}
    else:
        assert gen.scheduler is None


def test_the_dask_workers_scale_and_run_single_threaded(compose: dict[str, Any]) -> None:
    worker = service(compose, "dask-worker")
    assert not {"ports", "container_name"} & set(worker)  # so --scale dask-worker=N works
    params = parse_dask(argv_of(worker)[1:])
    assert params["nthreads"] == 1 and params["n_workers"] != "auto"  # "auto" would override --nthreads
    assert service(compose, "dask-scheduler")["healthcheck"]["test"][0] == "CMD"


@pytest.mark.parametrize("name", SERVERS)
def test_the_servers_follow_the_settings_defaults(
    compose: dict[str, Any], name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc = service(compose, name)
    assert "entrypoint" not in svc and "command" not in svc  # the image's `mp-rbfn serve`
    env = {k: str(v) for k, v in svc.get("environment", {}).items()}
    assert all(k.startswith("MPRBFN_") and k[7:].lower() in ServeSettings.model_fields for k in env), env
    for key in [k for k in os.environ if k.startswith("MPRBFN_")]:
        monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    settings = ServeSettings.load()  # the server's own validation of the compose environment
    assert (settings.http_port, settings.grpc_port) == (HTTP_PORT, GRPC_PORT)
    image_env = env_of(final_stage(SERVER_DOCKERFILE))
    assert str(settings.models_dir) == image_env["MPRBFN_MODELS_DIR"]
    assert mounts(svc)[str(settings.models_dir)] == ("models", True)  # read-only
    assert svc["healthcheck"]["test"] == ["CMD", *healthcheck_cmd(SERVER_DOCKERFILE)]
    assert duration_s(svc["stop_grace_period"]) > settings.shutdown_grace_s
    assert svc.get("stop_signal", "SIGTERM") == "SIGTERM"
    assert svc["restart"] == "unless-stopped"
    limits = svc["deploy"]["resources"]["limits"]
    assert float(limits["cpus"]) > 0 and re.fullmatch(r"\d+[kKmMgG]?[bB]?", str(limits["memory"]))
    assert settings.host == "0.0.0.0"  # the container's interfaces; what reaches them is the ports' choice
    if name == "server":
        published = {_published(p) for p in svc["ports"]}
        assert published == {("127.0.0.1", HTTP_PORT, HTTP_PORT), ("127.0.0.1", GRPC_PORT, GRPC_PORT)}
    else:
        assert "ports" not in svc and "container_name" not in svc and svc["deploy"]["replicas"] >= 2


def _published(port: str) -> tuple[str, int, int]:
    """A compose port mapping "[HOST_IP:]HOST:CONTAINER" as (host ip, "" for all interfaces, host, container)."""
    *ip, host, container = port.split(":")
    return (ip[0] if ip else "", int(host), int(container))


def test_nginx_balances_http_and_grpc_over_the_replicas(compose: dict[str, Any]) -> None:
    nginx = service(compose, "nginx")
    tag = nginx["image"].split(":")[1]
    assert tuple(int(n) for n in tag.split("-")[0].split(".")[:2]) >= (1, 28), "upstream `resolve` needs 1.27.3+"
    assert mounts(nginx)["/etc/nginx/nginx.conf"] == ("./nginx.conf", True)
    conf = (DOCKER / "nginx.conf").read_text()
    conf = re.sub(r"#.*", "", conf)
    listens = set(map(int, re.findall(r"\blisten\s+(\d+)", conf)))
    assert listens == {HTTP_PORT, GRPC_PORT}
    assert {_published(p)[2] for p in nginx["ports"]} == listens
    assert {_published(p)[0] for p in nginx["ports"]} == {"127.0.0.1"}  # the host's loopback only
    assert set(re.findall(r"\bserver\s+server-replica:(\d+)", conf)) == {str(HTTP_PORT), str(GRPC_PORT)}
    assert re.search(r"grpc_pass\s+grpc://", conf) and re.search(r"\bhttp2\s+on;", conf)
    body_mb = int(re.search(r"client_max_body_size\s+(\d+)m;", conf).group(1))  # type: ignore[union-attr]
    assert body_mb >= default("max_body_mb")
    assert nginx["depends_on"]["server-replica"]["condition"] == "service_healthy"


def test_the_compose_file_validates_with_docker_compose_when_available() -> None:
    candidates = [[str(p)] for p in (shutil.which("docker-compose"), Path(sys.executable).parent / "docker-compose")]
    if shutil.which("docker"):
        candidates.append(["docker", "compose"])
    for cmd in candidates:
        if Path(cmd[0]).is_file() or cmd[0] == "docker":
            probe = subprocess.run([*cmd, "version"], capture_output=True, text=True, timeout=60)
            if probe.returncode == 0:
                break
    else:
        pytest.skip("no docker compose here (the parsing tests above still ran)")
    profiles = [arg for p in sorted({p for ps in PROFILES.values() for p in ps}) for arg in ("--profile", p)]
    out = subprocess.run([*cmd, "-f", str(COMPOSE_FILE), *profiles, "config", "--quiet"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
