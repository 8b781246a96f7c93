"""REST request bodies: parsed with orjson and validated with the pydantic models of ``schemas``, pydantic's errors
turned into one clear message per mistake (``validation_message``)."""

from __future__ import annotations

from typing import Any, TypeVar

import orjson
from pydantic import BaseModel, ValidationError

from mp_rbfn.kernel.contract import QUERY_FIELDS, QUERY_FIELDS_A0
from mp_rbfn.kernel.errors import MalformedRequestError
from mp_rbfn.service.core.jsonbody import load_json

BodyT = TypeVar("BodyT", bound=BaseModel)


def parse_body(model: type[BodyT], body: bytes) -> BodyT:
    raw = load_json(body)
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise MalformedRequestError(validation_message(exc.errors(), _queries_of(raw))) from None


def _queries_of(raw: Any) -> Any:
    return raw.get("queries") if isinstance(raw, dict) else None


_UNION_TAGS = ("list[float]", "QueryObject")  # the members of a query's union (a row or an object)
_A_QUERY = (
    f"a query is a list of 5 numbers [{', '.join(QUERY_FIELDS)}] (6 for a model of the a0 variant: "
    f"[{', '.join(QUERY_FIELDS_A0)}]) or an object with those fields"
)


def _shown(value: Any) -> str:
    """A value as the client wrote it (JSON), shortened."""
    try:
        text = orjson.dumps(value).decode()
    except TypeError:
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _with_input(error: Any) -> dict[str, Any]:
    """A pydantic error whose message shows what was sent where a value of another type belongs (true, "10"),
    (a row's width is the answering model's to check: the core names its fields)."""
    kind, sent = str(error.get("type", "")), error.get("input")
    if kind.endswith("_type") and "input" in error:
        return {**error, "msg": f"{error.get('msg')}, got {_shown(sent)}"}
    return dict(error)


def _row_fields(rows: Any, index: Any) -> tuple[str, ...]:
    """The field names of a sent row by its width (6: the a0 variant's), the paper's when it is not known."""
    try:
        row = rows[index]
    except (TypeError, KeyError, IndexError):
        return QUERY_FIELDS
    return QUERY_FIELDS_A0 if isinstance(row, list) and len(row) == len(QUERY_FIELDS_A0) else QUERY_FIELDS


def _errors_without_union_tags(errors: Any, rows: Any = None) -> list[dict[str, Any]]:
    """Pydantic reports a bad query once per union member; keep the member's errors that match what was sent
    (a list or an object), drop the tag from the location and name a row's field (queries.0.v0, not queries.0.0;
    ``rows``: the sent queries, whose widths tell the a0 variant's rows). A flat list of numbers where the list of
    queries belongs is one mistake, said once."""
    out: list[dict[str, Any]] = []
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for e in errors:
        loc = tuple(e.get("loc", ()))
        tags = [p for p in loc if p in _UNION_TAGS]
        if not tags:
            out.append(_with_input(e))
            continue
        cut = loc.index(tags[0])
        rest = loc[cut + 1 :]
        names = _row_fields(rows, loc[cut - 1]) if cut else QUERY_FIELDS
        if tags[0] == "list[float]" and len(rest) == 1 and isinstance(rest[0], int) and rest[0] < len(names):
            rest = (names[rest[0]],)  # the row's column: its field's name
        groups.setdefault(loc[:cut], []).append({**e, "loc": loc[:cut] + rest})
    numbers: list[dict[str, Any]] = []  # items that are a number where a query belongs
    for where, items in groups.items():
        relevant = [_with_input(e) for e in items if e.get("type") not in ("list_type", "model_type", "dict_type")]
        out.extend(relevant)
        if not relevant:
            item = {"loc": where, "msg": f"{_A_QUERY}, got {_shown(items[0].get('input'))}"}
            (numbers if _is_number(items[0].get("input")) else out).append(item)
    first = [e["loc"][-1] for e in numbers]
    if len(numbers) >= 2 and len(numbers) == len(groups) and first == list(range(len(numbers))):
        # [10, 0, 30, 2, 0.16] where [[10, 0, 30, 2, 0.16]] belongs: one mistake, said once (not once per number)
        msg = f"a list of queries ({_A_QUERY}); got a flat list of numbers: one query is [[v0, delta0, xf, yf, thetaf]]"
        out.insert(0, {"loc": numbers[0]["loc"][:-1], "msg": msg})
    else:
        out.extend(numbers)
    return out


def validation_message(errors: Any, rows: Any = None) -> str:
    """One message for pydantic's ``errors`` (at most five mistakes named); ``rows``: the sent queries (a list, or a
    mapping of query index to row), to name a row's fields by its width."""
    errors = _errors_without_union_tags(errors, rows)
    parts = []
    for e in list(errors)[:5]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {e.get('msg')}")
    more = len(list(errors)) - 5
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")
