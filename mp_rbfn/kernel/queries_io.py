"""Reading query files (.npy or .csv, shape [N, 5] in SPEC order; [N, 6] in the a0 variant's) with clear errors."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mp_rbfn.kernel.contract import QUERY_FIELDS, QUERY_FIELDS_A0, validate_queries
from mp_rbfn.kernel.errors import InvalidQueryError
from mp_rbfn.kernel.vehicle import VehicleProfile


def load_queries(
    path: Path, vehicle: VehicleProfile | None = None, fields: tuple[str, ...] | None = QUERY_FIELDS
) -> np.ndarray:
    """float64 [N, len(fields)]. CSV: values separated by commas or whitespace (``10 0 30 2 0.16`` as
    ``10,0,30,2,0.16``), an optional header line of field names, '#' comments. ``vehicle``: its limits are checked
    too (None: a client's file, whose limits the answering model checks). ``fields`` None: a client's file for a
    model whose fields the server knows: the file's width says which (5: QUERY_FIELDS, 6: QUERY_FIELDS_A0)."""
    path = Path(path)
    if not path.is_file():
        raise InvalidQueryError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            raw = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise InvalidQueryError(f"{path}: not a readable .npy array ({exc})") from None
    elif suffix == ".csv":
        raw = _load_csv(path, None if fields is None else len(fields))
    else:
        raise InvalidQueryError(f"{path}: unsupported file type {suffix!r} (use .npy or .csv)")
    if fields is None:
        width = raw.shape[-1] if raw.ndim == 2 else 0
        fields = QUERY_FIELDS_A0 if width == len(QUERY_FIELDS_A0) else QUERY_FIELDS
    try:
        return validate_queries(raw, vehicle, fields)
    except InvalidQueryError as exc:
        raise InvalidQueryError(f"{path}: {exc}") from None


def _load_csv(path: Path, width: int | None = len(QUERY_FIELDS)) -> np.ndarray:
    """The rows of a CSV file, each of ``width`` values (None: 5 or 6, every row the first row's width)."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InvalidQueryError(f"{path}: not a text CSV file") from None
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    rows = [ln for ln in lines if ln]
    if rows and not any(_is_number(c) for c in _cells(rows[0])):
        rows = rows[1:]  # a header: no cell of it is a number
    if not rows:
        raise InvalidQueryError(f"{path}: no queries in file")
    out = []
    for lineno, row in enumerate(rows, start=1):
        cells = _cells(row)
        try:
            out.append([float(c) for c in cells])
        except ValueError:
            raise InvalidQueryError(f"{path}: data row {lineno} is not numeric: {row!r}") from None
        expected = width or (len(out[0]) if len(out[0]) in (len(QUERY_FIELDS), len(QUERY_FIELDS_A0)) else 5)
        if len(cells) != expected:
            what = f"{expected}" if width or lineno > 1 else f"{len(QUERY_FIELDS)} (or {len(QUERY_FIELDS_A0)}: a0)"
            raise InvalidQueryError(f"{path}: data row {lineno} has {len(cells)} values, expected {what}: {row!r}")
    return np.asarray(out)


_SEPARATOR = re.compile(r"\s*,\s*|\s+")  # a comma (spaces around it allowed), or spaces and tabs alone


def _cells(row: str) -> list[str]:
    """A row's cells: "1, 0,2" and "1 0 2" both give ["1", "0", "2"] (a space-separated file was "no queries")."""
    return _SEPARATOR.split(row.strip())


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
