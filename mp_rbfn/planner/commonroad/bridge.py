"""The project's side of the CommonRoad worker (``worker.py``): start it in the CommonRoad environment and
talk to it, one JSON object per line over its stdin / stdout.

The environment is the one ``scripts/setup-commonroad.sh`` creates (``.venv/commonroad`` in the checkout);
``MPRBFN_COMMONROAD_PYTHON`` or ``--commonroad-python`` names another interpreter that has commonroad-io and
commonroad-drivability-checker.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import threading
from pathlib import Path
from typing import Any

from mp_rbfn.kernel.errors import MpRbfnError

WORKER = Path(__file__).with_name("worker.py")
REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_PYTHON = REPO_ROOT / ".venv" / "commonroad" / "bin" / "python"
ENV_VAR = "MPRBFN_COMMONROAD_PYTHON"
ENV_DIR_VAR = "MPRBFN_COMMONROAD_ENV"  # the environment's directory, as scripts/setup-commonroad.sh takes it


class CommonRoadError(MpRbfnError):
    """The CommonRoad side failed: no CommonRoad environment, an unreadable scenario, a worker that died."""


def commonroad_python(explicit: str | Path | None = None) -> Path:
    """The interpreter of the CommonRoad environment: ``explicit``, else $MPRBFN_COMMONROAD_PYTHON, else
    $MPRBFN_COMMONROAD_ENV/bin/python, else ``.venv/commonroad/bin/python`` of this checkout. Raises
    CommonRoadError if it does not exist."""
    env_dir = os.environ.get(ENV_DIR_VAR)
    path = Path(
        explicit or os.environ.get(ENV_VAR) or (Path(env_dir) / "bin" / "python" if env_dir else DEFAULT_PYTHON)
    )
    if not path.exists():
        raise CommonRoadError(
            f"no CommonRoad environment at {path}: run scripts/setup-commonroad.sh "
            f"(or point {ENV_VAR} / --commonroad-python at a Python with commonroad-io and the drivability checker)"
        )
    return path


class CommonRoadWorker:
    """``with CommonRoadWorker() as w: data = w.call("load", path=...)``: one worker process, requests in turn."""

    def __init__(self, python: str | Path | None = None, timeout_s: float = 300.0) -> None:
        self.python = commonroad_python(python)
        self.timeout_s = timeout_s
        self._stderr: list[str] = []
        self._proc = subprocess.Popen(
            [str(self.python), "-I", str(WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, bufsize=1,
        )  # fmt: skip
        self._drain = threading.Thread(target=self._read_stderr, daemon=True)
        self._drain.start()

    def _read_stderr(self) -> None:
        assert self._proc.stderr is not None
        for line in self._proc.stderr:
            self._stderr.append(line)
            del self._stderr[:-50]

    def call(self, op: str, **args: Any) -> Any:
        """Send one request and return its result; raises CommonRoadError with the worker's one-line error."""
        assert self._proc.stdin is not None and self._proc.stdout is not None
        try:
            self._proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
            self._proc.stdin.flush()
            line = self._proc.stdout.readline()
        except BrokenPipeError:
            line = ""
        if not line:
            tail = "".join(self._stderr[-5:]).strip().splitlines()
            raise CommonRoadError(f"the CommonRoad worker ({self.python}) exited" + (f": {tail[-1]}" if tail else ""))
        reply = json.loads(line)
        if not reply.get("ok"):
            raise CommonRoadError(str(reply.get("error", "unknown error")))
        return reply.get("result")

    def close(self) -> None:
        if self._proc.poll() is None:
            with contextlib.suppress(CommonRoadError):
                self.call("quit")
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                stream.close()

    def __enter__(self) -> CommonRoadWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
