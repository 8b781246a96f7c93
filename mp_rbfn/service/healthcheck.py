"""The server image's HEALTHCHECK: ``python -m mp_rbfn.service.healthcheck`` exits 0 when the server on this
machine answers ``/v2/health/ready`` with 200, else 1 with the reason on stderr (docker keeps it in the health log).

It asks the server as the server is configured, not as the image's defaults would have it: the settings are the
environment (``MPRBFN_*``, as the server reads them) plus the flags the server process was started with (read from
``/proc/<pid>/cmdline``: ``docker run IMAGE --tls-cert ...`` passes them to ``mp-rbfn serve``, not to the check).
So the port is the server's, and with TLS it asks over https. The certificate is checked against the server's own
``--tls-cert`` (its leaf is the trust anchor), without the host name: the check connects to loopback, and the
certificate names the service's public name. Health is open with a bearer token, so none is sent.
"""

from __future__ import annotations

import argparse
import logging
import ssl
import sys
import urllib.error
import urllib.request
from pathlib import Path

from mp_rbfn.kernel.errors import MpRbfnError
from mp_rbfn.service.settings import ServeSettings

log = logging.getLogger("mp_rbfn.healthcheck")

READY_PATH = "/v2/health/ready"
TIMEOUT_S = 3.0  # the image's HEALTHCHECK --timeout is 5 s; the interpreter's start takes ~0.5 s of it


def server_flags(cmdline: list[str]) -> list[str] | None:
    """The ``mp-rbfn serve`` flags of a process's command line, None if it is no ``mp-rbfn serve``."""
    for i, word in enumerate(cmdline[:-1]):
        if cmdline[i + 1] == "serve" and (Path(word).name == "mp-rbfn" or word == "mp_rbfn.cli"):
            return cmdline[i + 2 :]
    return None


def _cmdline(pid: int) -> list[str]:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [part.decode(errors="replace") for part in raw.split(b"\0") if part]


def find_server_flags(pid: int | None) -> list[str]:
    """The flags of the server: process ``pid``, or else the container's entrypoint (1), or else the first
    ``mp-rbfn serve`` process (``docker run --init`` puts an init process first)."""
    candidates = [pid] if pid is not None else [1, *sorted(int(p.name) for p in Path("/proc").glob("[0-9]*"))]
    for candidate in candidates:
        flags = server_flags(_cmdline(candidate))
        if flags is not None:
            return flags
    if pid is not None:
        raise MpRbfnError(f"process {pid} is no 'mp-rbfn serve'")
    return []  # no server process found: the environment alone says where it should listen


def settings_of(flags: list[str]) -> ServeSettings:
    """The server's settings: the environment plus ``flags``, parsed as ``mp-rbfn serve`` parses them."""
    from mp_rbfn.service.cli import register

    parser = argparse.ArgumentParser(add_help=False)
    register(parser.add_subparsers(dest="command"))
    given, _ = parser.parse_known_args(["serve", *flags])
    overrides = {k: v for k, v in vars(given).items() if k in ServeSettings.model_fields}
    return ServeSettings.load(**overrides)


def ready_url(settings: ServeSettings) -> str:
    if not settings.http_port:
        raise MpRbfnError("the server's http_port is 0 (picked by the system): the check cannot know it")
    host = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(settings.host, settings.host)
    host = f"[{host}]" if ":" in host else host
    return f"{'https' if settings.tls else 'http'}://{host}:{settings.http_port}{READY_PATH}"


def tls_context(settings: ServeSettings) -> ssl.SSLContext | None:
    """Trust exactly the server's certificate (chain) file; no host name check (see the module's docstring)."""
    if settings.tls_cert is None:
        return None
    context = ssl.create_default_context(cafile=str(settings.tls_cert))
    context.check_hostname = False
    # The leaf itself is a trust anchor: a CA-issued certificate is checked without the CA's root at hand.
    context.verify_flags |= ssl.VERIFY_X509_PARTIAL_CHAIN
    return context


def check(settings: ServeSettings, timeout_s: float = TIMEOUT_S) -> None:
    """Return if the server answers ready; raise MpRbfnError saying why not."""
    url = ready_url(settings)
    try:
        with urllib.request.urlopen(url, timeout=timeout_s, context=tls_context(settings)) as answer:
            status = answer.status
    except urllib.error.HTTPError as exc:  # 503: no model loaded yet, or draining
        raise MpRbfnError(f"{url}: {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, OSError) as exc:
        reason = exc.reason if isinstance(exc, urllib.error.URLError) else exc
        raise MpRbfnError(f"{url}: {reason}") from None
    if status != 200:
        raise MpRbfnError(f"{url}: {status}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mp_rbfn.service.healthcheck", description=__doc__.split("\n")[0])
    parser.add_argument("--pid", type=int, default=None, help="the server process (default: found in /proc)")
    parser.add_argument("--timeout-s", type=float, default=TIMEOUT_S, help="seconds to wait for the answer")
    args = parser.parse_args(argv)
    logging.basicConfig(format="healthcheck: %(message)s", stream=sys.stderr)
    try:
        settings = settings_of(find_server_flags(args.pid))
        check(settings, args.timeout_s)
    except MpRbfnError as exc:
        log.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
