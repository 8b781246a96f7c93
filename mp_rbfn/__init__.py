"""mp-rbfn: learned vehicle motion primitives (MP-RBFN), from OCP data to a served model."""

__version__ = "0.1.0"
