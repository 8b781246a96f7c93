"""Command-line flags generated from a command's typed settings, so defaults and help live in one place.

A settings class is a (frozen) dataclass; each field that is a flag carries ``metadata=flag("--name",
"help text")``. ``add_flags`` adds one argparse option per such field (nested settings dataclasses are
walked, so ``TrainConfig.model.latent`` is ``--latent``); ``from_args`` builds the settings back from the
parsed namespace. The dataclass's default is the flag's default and is printed in ``--help``; validation
stays in the class (``validate()``), so a bad flag and a bad file are refused by the same code.

``mp-rbfn serve`` does the same from its pydantic ``ServeSettings`` (environment variables too).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any, Literal, get_args, get_origin

_FLAG_KEY = "mp_rbfn_flag"


def flag(name: str, help: str, *, invert: bool = False, metavar: str | tuple[str, ...] | None = None) -> dict[str, Any]:
    """Field metadata for a flag. ``invert``: a True-by-default bool exposed as ``--no-...``."""
    return {_FLAG_KEY: {"name": name, "help": help, "invert": invert, "metavar": metavar}}


def _flag_fields(cls: type) -> list[tuple[dataclasses.Field[Any], Any, dict[str, Any] | None]]:
    hints = typing.get_type_hints(cls)
    return [(f, hints[f.name], f.metadata.get(_FLAG_KEY)) for f in dataclasses.fields(cls)]


def _default(field: dataclasses.Field[Any]) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    raise TypeError(f"settings field {field.name} needs a default to be a flag")


def add_flags(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type, *, dest_prefix: str = "") -> None:
    """One option per flagged field of ``cls`` (and of its nested settings dataclasses)."""
    for field, kind, spec in _flag_fields(cls):
        dest = dest_prefix + field.name
        if dataclasses.is_dataclass(kind) and isinstance(kind, type):
            add_flags(parser, kind, dest_prefix=dest + "__")
            continue
        if spec is None:
            continue
        default = _default(field)
        shown = " ".join(str(v) for v in default) if isinstance(default, tuple) else default
        text = f"{spec['help']} (default: {shown})"
        if kind is bool:
            if spec["invert"]:
                parser.add_argument(spec["name"], dest=dest, action="store_false", default=default, help=spec["help"])
            else:
                parser.add_argument(spec["name"], dest=dest, action=argparse.BooleanOptionalAction, default=default,
                                    help=text)  # fmt: skip
            continue
        options: dict[str, Any] = {"dest": dest, "default": default, "help": text}
        if get_origin(kind) is Literal:
            options["choices"] = get_args(kind)
            options["type"] = type(get_args(kind)[0])
        elif get_origin(kind) is tuple:
            item_types = get_args(kind)
            options["nargs"], options["type"] = len(item_types), item_types[0]
            options["metavar"] = spec["metavar"] or ("LO", "HI")
        else:
            options["type"] = kind
            options["metavar"] = spec["metavar"] or field.name.upper()
        parser.add_argument(spec["name"], **options)


def from_args(cls: type, args: argparse.Namespace, *, dest_prefix: str = "", **fixed: Any) -> Any:
    """``cls`` built from the parsed flags (unflagged fields keep their defaults; ``fixed`` overrides)."""
    values: dict[str, Any] = {}
    for field, kind, spec in _flag_fields(cls):
        dest = dest_prefix + field.name
        if field.name in fixed:
            values[field.name] = fixed[field.name]
        elif dataclasses.is_dataclass(kind) and isinstance(kind, type):
            values[field.name] = from_args(kind, args, dest_prefix=dest + "__")
        elif spec is not None and hasattr(args, dest):
            value = getattr(args, dest)
            values[field.name] = tuple(value) if get_origin(kind) is tuple else value
    return cls(**values)
