"""The server image's HEALTHCHECK command (mp_rbfn/service/healthcheck.py), run as docker runs it, against real
servers on loopback: plain, and with TLS and a bearer token set by flags or by the environment (health stays open;
the certificate names a public host, not 127.0.0.1, as a real one does)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mp_rbfn.service.healthcheck import server_flags
from tests.docker.helpers import SERVER_DOCKERFILE, healthcheck_cmd

from .conftest import start_server

TOKEN = "healthcheck-token-0123456789abcdef"


def _free_port() -> int:
    # The check reads the server's port from its settings: it must be a fixed one, not 0.
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def run_healthcheck(pid: int, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """The image's HEALTHCHECK command (its ``python`` is the image's venv: here this interpreter), told the
    server's process (in the container it finds it: the entrypoint), with only ``env`` of the MPRBFN_* variables."""
    cmd = healthcheck_cmd(SERVER_DOCKERFILE)
    assert cmd[0] == "python"
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MPRBFN_")}
    return subprocess.run(
        [sys.executable, *cmd[1:], "--pid", str(pid)], env={**clean, **env}, capture_output=True, text=True,
        timeout=30,
    )  # fmt: skip


@pytest.fixture(scope="module")
def public_certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A certificate for mp-rbfn.example.com only, its key, and a bearer token file."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed: no certificate to test TLS with")
    root = tmp_path_factory.mktemp("healthcheck")
    cert, key, token = root / "cert.pem", root / "key.pem", root / "token"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=mp-rbfn.example.com",
         "-addext", "subjectAltName=DNS:mp-rbfn.example.com", "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    token.write_text(TOKEN + "\n")
    return cert, key, token


@pytest.fixture(scope="module")
def issued_certificate(public_certificate: tuple[Path, Path, Path]) -> tuple[Path, Path]:
    """A certificate for mp-rbfn.example.com issued by a CA the check has no copy of, and its key (the server's
    --tls-cert holds the leaf alone, as a CA-issued certificate without its root)."""
    openssl = shutil.which("openssl") or "openssl"
    root = public_certificate[0].parent
    ca_cert, ca_key, csr = root / "ca.pem", root / "ca.key", root / "leaf.csr"
    cert, key, ext = root / "leaf.pem", root / "leaf.key", root / "leaf.ext"
    ext.write_text("subjectAltName=DNS:mp-rbfn.example.com\n")
    for cmd in (
        ["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=test CA", "-keyout", str(ca_key),
         "-out", str(ca_cert)],
        ["req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=mp-rbfn.example.com", "-keyout", str(key), "-out",
         str(csr)],
        ["x509", "-req", "-in", str(csr), "-CA", str(ca_cert), "-CAkey", str(ca_key), "-CAcreateserial", "-days", "1",
         "-extfile", str(ext), "-out", str(cert)],
    ):  # fmt: skip
        subprocess.run([openssl, *cmd], check=True, capture_output=True, timeout=60)
    return cert, key


@pytest.mark.parametrize("given_by", ["plain", "flags", "environment", "ca-issued"])
def test_the_healthcheck_passes_with_tls_and_a_token(
    models_dir: Path,
    public_certificate: tuple[Path, Path, Path],
    issued_certificate: tuple[Path, Path],
    given_by: str,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    cert, key, token = public_certificate
    if given_by == "ca-issued":
        cert, key = issued_certificate
    port = _free_port()
    flags = ["--http-port", str(port)]  # a flag in every case: start_server's own --http-port 0 must be overridden
    env: dict[str, str] = {}
    access = {"tls_cert": str(cert), "tls_key": str(key), "auth_token_file": str(token)}
    if given_by in ("flags", "ca-issued"):
        flags += [f"--{name.replace('_', '-')}={value}" for name, value in access.items()]
    elif given_by == "environment":
        env = {f"MPRBFN_{name.upper()}": value for name, value in access.items()}
    for name, value in env.items():
        monkeypatch.setenv(name, value)  # the server's environment (start_server passes this process's on)
    with start_server(models_dir, *flags) as srv:
        assert srv.http_url == f"{'http' if given_by == 'plain' else 'https'}://127.0.0.1:{port}"
        done = run_healthcheck(srv.proc.pid, env)
        assert done.returncode == 0, done.stderr
        srv.proc.send_signal(15)  # draining: not ready, or gone
        srv.proc.wait(timeout=30)
    done = run_healthcheck(srv.proc.pid, env)
    assert done.returncode == 1 and "healthcheck: " in done.stderr, done.stderr


def test_the_healthcheck_fails_while_the_server_is_not_ready(tmp_path: Path) -> None:
    port = _free_port()
    with start_server(tmp_path / "no-models-yet", "--wait-for-models", "--http-port", str(port)) as srv:
        done = run_healthcheck(srv.proc.pid, {})
    assert done.returncode == 1, done.stderr
    assert f"http://127.0.0.1:{port}/v2/health/ready: 503" in done.stderr


def test_the_healthcheck_fails_on_a_certificate_other_than_the_servers(
    models_dir: Path, public_certificate: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    """The check verifies: told another certificate (a file replaced since the start), it refuses the server's."""
    cert, key, _ = public_certificate
    other = tmp_path / "other.pem"
    shutil.copy(cert, other)
    port = _free_port()
    with start_server(models_dir, "--http-port", str(port), "--tls-cert", str(other), "--tls-key", str(key)) as srv:
        assert run_healthcheck(srv.proc.pid, {}).returncode == 0
        subprocess.run(
            [shutil.which("openssl") or "openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
             "-subj", "/CN=someone-else", "-keyout", str(tmp_path / "other.key"), "-out", str(other)],
            check=True, capture_output=True, timeout=60,
        )  # fmt: skip
        done = run_healthcheck(srv.proc.pid, {})
    assert done.returncode == 1 and "CERTIFICATE_VERIFY_FAILED" in done.stderr, done.stderr


@pytest.mark.parametrize(
    ("cmdline", "flags"),
    [
        (["/opt/venv/bin/python", "/opt/venv/bin/mp-rbfn", "serve", "--threads", "2"], ["--threads", "2"]),
        (["docker-init", "--", "mp-rbfn", "serve", "--tls-cert=/c.pem"], ["--tls-cert=/c.pem"]),
        ([sys.executable, "-m", "mp_rbfn.cli", "serve"], []),
        (["python", "-m", "mp_rbfn.service.healthcheck"], None),
        (["/opt/venv/bin/mp-rbfn", "predict", "serve"], None),
    ],
)
def test_the_server_flags_are_read_from_its_command_line(cmdline: list[str], flags: list[str] | None) -> None:
    assert server_flags(cmdline) == flags
