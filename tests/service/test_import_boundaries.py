"""SPEC "Boundaries": the service imports neither torch nor casadi nor the project's training or planner code,
checked over every module of ``mp_rbfn.service`` in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import importlib, pkgutil, sys
import mp_rbfn.service as service
names = [m.name for m in pkgutil.walk_packages(service.__path__, "mp_rbfn.service.") if not m.name.endswith("__main__")]
for name in names:
    importlib.import_module(name)
print(len(names))
print(sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "casadi", "onnx", "matplotlib", "dask")
             or m.startswith(("mp_rbfn.training", "mp_rbfn.planner"))))
"""


def test_no_service_module_imports_training_planner_torch_or_casadi() -> None:
    done = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120, check=True)
    count, leaked = done.stdout.strip().splitlines()
    assert int(count) >= 20  # every module was imported, not an empty walk
    assert leaked == "[]"
