"""JSON request bodies parsed with orjson, and an error a client can act on when one does not parse.

orjson (like the JSON standard) has no NaN or Infinity; its message ("unexpected character ... column 15") does
not say so. A body that fails on one of those tokens is told that NaN and Infinity are not JSON numbers, and
that the service takes finite numbers only.
"""

from __future__ import annotations

import re
from typing import Any

import orjson

from mp_rbfn.kernel.errors import MalformedRequestError

# The tokens Python's json module (and JavaScript's JSON.stringify of other languages' floats) writes for
# non-finite floats, at the position orjson stopped (a value start: after [ , : or whitespace).
_NON_FINITE = re.compile(rb"-?(NaN|Infinity|nan|inf)\b")


def load_json(body: bytes, what: str = "the body") -> Any:
    """``orjson.loads(body)``; MalformedRequestError naming the problem (``what``: which part of the request)."""
    try:
        return orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise MalformedRequestError(not_json_message(body, exc, what)) from None


def not_json_message(body: bytes, exc: orjson.JSONDecodeError, what: str = "the body") -> str:
    # orjson stops at the token, or after its sign ("-Infinity": "no digit after sign")
    starts = [p for p in (exc.pos - 1, exc.pos) if 0 <= p < len(body)]
    token = next((m for m in (_NON_FINITE.match(body, p) for p in starts) if m is not None), None)
    if token is not None:
        return (
            f"{what} is not valid JSON: {token.group().decode()} at character {token.start()} is not a JSON number "
            "(JSON has no NaN or Infinity; every value must be a finite number)"
        )
    return f"{what} is not valid JSON: {exc}"
