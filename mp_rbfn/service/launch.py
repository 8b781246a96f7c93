"""Start the real server (``mp-rbfn serve``) as a subprocess on free loopback ports.

Used by the service tests and by ``mp-rbfn demo`` when no running server is given::

    server = start_server(Path("models"))
    try:
        ... server.http_url, server.grpc_target ...
    finally:
        server.stop()

Both ports are 0 (the OS picks free ones); the addresses are parsed from the server's log line
``serving REST on http[s]://H:P and gRPC on H:P``. The server's log (stderr) is kept in ``log``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

_READY = re.compile(r"serving REST on (https?)://([\d.]+):(\d+) and gRPC on ([\d.]+):(\d+)")

# Loopback, free ports, one onnxruntime thread, a fast registry poll; later flags override these.
DEFAULT_FLAGS: tuple[str, ...] = (
    "--host", "127.0.0.1", "--http-port", "0", "--grpc-port", "0", "--threads", "1", "--poll-interval-s", "0.2",
)  # fmt: skip


@dataclass
class ServerProcess:
    """A running server subprocess: its addresses and its log (stderr lines, appended as they come)."""

    proc: subprocess.Popen[str]
    http_url: str
    grpc_target: str
    log: list[str] = field(default_factory=list)

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM (the server drains and exits 0) and wait; returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout)

    def log_text(self) -> str:
        return "".join(self.log)

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


MP_RBFN = ("-m", "mp_rbfn.cli")  # how the interpreter runs the ``mp-rbfn`` command


def start_server(
    models_dir: Path, *flags: str, start_timeout_s: float = 60.0, launcher: Sequence[str] = MP_RBFN
) -> ServerProcess:
    """``mp-rbfn serve --models-dir MODELS_DIR`` with ``DEFAULT_FLAGS`` and then ``flags``; returns once it listens.

    ``launcher``: the interpreter arguments that run ``mp-rbfn`` (a benchmark passes ``-c`` with a patched entry).
    Raises RuntimeError with the server's log if it exits or does not listen within ``start_timeout_s``.
    """
    cmd = [sys.executable, *launcher, "serve", "--models-dir", str(models_dir), *DEFAULT_FLAGS, *flags]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    lines: list[str] = []
    found: list[re.Match[str]] = []

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if not found and (m := _READY.search(line)):
                found.append(m)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + start_timeout_s
    while not found:
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise RuntimeError("server did not start:\n" + "".join(lines))
        time.sleep(0.05)
    m = found[0]
    return ServerProcess(proc, f"{m[1]}://{m[2]}:{m[3]}", f"{m[4]}:{m[5]}", lines)
