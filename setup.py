"""Build hooks (the metadata is in pyproject.toml): generate the gRPC modules from protos/ before packaging.

build_py runs mp_rbfn/service/grpc_gen/codegen.py into the source tree (so editable installs get the modules too) and,
for wheels, copies the generated modules, which package discovery may not have seen, plus the .proto
sources (as mp_rbfn/service/grpc_gen/protos/) into the build. sdist ships protos/ so a wheel can be built from it.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path
from types import ModuleType

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

ROOT = Path(__file__).resolve().parent


def _codegen() -> ModuleType:
    # Loaded by path: importing the package could pull in dependencies the build lacks.
    spec = importlib.util.spec_from_file_location(
        "_mprbfn_codegen", ROOT / "mp_rbfn" / "service" / "grpc_gen" / "codegen.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


class BuildPyWithCodegen(build_py):
    def run(self) -> None:
        codegen = _codegen()
        codegen.generate()
        super().run()
        if getattr(self, "editable_mode", False):
            return
        build_lib = Path(self.build_lib)
        extra = [(p, p.relative_to(ROOT)) for p in codegen.generated_files()]
        protos_in_wheel = Path("mp_rbfn/service/grpc_gen/protos")
        extra += [(codegen.PROTO_ROOT / rel, protos_in_wheel / rel) for rel in codegen.proto_sources()]
        for src, rel in extra:
            dest = build_lib / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dest)
            self._codegen_outputs.append(str(dest))

    def initialize_options(self) -> None:
        super().initialize_options()
        self._codegen_outputs: list[str] = []

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return sorted({*super().get_outputs(include_bytecode), *self._codegen_outputs})


class SdistWithProtos(sdist):
    def make_release_tree(self, base_dir: str, files: list[str]) -> None:
        protos = [p.relative_to(ROOT).as_posix() for p in sorted((ROOT / "protos").rglob("*.proto"))]
        super().make_release_tree(base_dir, sorted({*files, *protos}))


setup(cmdclass={"build_py": BuildPyWithCodegen, "sdist": SdistWithProtos})
