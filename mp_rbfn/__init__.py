"""mp-rbfn: learned vehicle motion primitives (MP-RBFN), from OCP data to a served model."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("mp-rbfn")  # from the installed package's metadata (pyproject.toml)
except PackageNotFoundError:  # a checkout used without installing
    __version__ = "0.0.0+unknown"
