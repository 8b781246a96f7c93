"""Reading query files (.npy or .csv, shape [N, 5] in SPEC order) with clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mp_rbfn.kernel.contract import QUERY_FIELDS, validate_queries
from mp_rbfn.kernel.errors import InvalidQueryError
from mp_rbfn.kernel.vehicle import VehicleProfile


def load_queries(
    path: Path, vehicle: VehicleProfile | None = None, fields: tuple[str, ...] = QUERY_FIELDS
) -> np.ndarray:
    """float64 [N, 5]. CSV: comma-separated, an optional header line of field names, '#' comments. ``vehicle``:
    its limits are checked too (None: a client's file, whose limits the answering model checks)."""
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
        raw = _load_csv(path)
    else:
        raise InvalidQueryError(f"{path}: unsupported file type {suffix!r} (use .npy or .csv)")
    try:
        return validate_queries(raw, vehicle, fields)
    except InvalidQueryError as exc:
        raise InvalidQueryError(f"{path}: {exc}") from None


def _load_csv(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InvalidQueryError(f"{path}: not a text CSV file") from None
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    rows = [ln for ln in lines if ln]
    if rows and not any(_is_number(c) for c in rows[0].split(",")):
        rows = rows[1:]  # a header: no cell of it is a number
    if not rows:
        raise InvalidQueryError(f"{path}: no queries in file")
    out = []
    for lineno, row in enumerate(rows, start=1):
        cells = [c.strip() for c in row.split(",")]
        try:
            out.append([float(c) for c in cells])
        except ValueError:
            raise InvalidQueryError(f"{path}: data row {lineno} is not numeric: {row!r}") from None
        if len(cells) != 5:
            raise InvalidQueryError(f"{path}: data row {lineno} has {len(cells)} values, expected 5: {row!r}")
    return np.asarray(out)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
