"""The clients check what needs no model before they send (issue 26): a query's width, numbers only, finite values
within float32, with the messages of ``mp-rbfn predict``. Against an address where nothing listens: an error that
is not InvalidQueryError would show that the request was sent."""

from __future__ import annotations

import re
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

from mp_rbfn.kernel.errors import InvalidQueryError
from mp_rbfn.service.clients.grpc_client import GrpcClient
from mp_rbfn.service.clients.rest_client import RestClient, as_queries

NOWHERE_HTTP, NOWHERE_GRPC = "http://127.0.0.1:9", "127.0.0.1:9"
NAN = float("nan")
FIVE_OR_SIX = (
    "a query is 5 numbers (v0, delta0, xf, yf, thetaf), or 6 for a model of the a0 variant (v0, delta0, a0, xf, yf, "
    "thetaf)"
)

CASES: list[tuple[str, Any, str]] = [
    ("nan", [NAN, 0, 30, 2, 0.1], "query 0: v0 is nan (must be finite)"),
    ("inf in a batch", [[10, 0, 30, 2, 0.1], [10, 0, 30, np.inf, 0.1]], "query 1: yf is inf (must be finite)"),
    ("beyond float32", [10, 0, 1e39, 2, 0.1], "query 0: xf is 1e+39 (exceeds the float32 range of a query)"),
    ("4 numbers", [10, 0, 30, 2], f"{FIVE_OR_SIX}, got 4"),
    ("rows of 7", np.zeros((3, 7)), f"{FIVE_OR_SIX}, got 7"),
    ("ragged rows", [[10, 0, 30, 2, 0.1], [10, 0, 30]], "query 1: a query is 5 numbers (v0, delta0, xf, yf, thetaf)"),
    ("a bool", [[True, 0, 30, 2, 0.1]], "query 0: v0 = True is not a number"),
    ("a string", [[10, 0, "30", 2, 0.1]], "query 0: xf = '30' is not a number"),
    ("a named string", {"v0": 10, "delta0": 0, "xf": 30, "yf": 2, "thetaf": "0"}, "query 0: thetaf = '0' is not a"),
    ("empty", [], "no queries: the batch is empty"),
]


@pytest.mark.parametrize(("case", "queries", "message"), CASES, ids=[c[0] for c in CASES])
def test_both_clients_refuse_before_sending(case: str, queries: Any, message: str) -> None:
    with RestClient(NOWHERE_HTTP, timeout_s=2) as rest, GrpcClient(NOWHERE_GRPC, timeout_s=2) as client:
        for predict in (rest.predict, client.predict):
            with pytest.raises(InvalidQueryError) as err:
                predict(queries)
            assert message in str(err.value), err.value


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"v0": NAN}, "v0 is nan (must be finite)"),
        ({"v0": 10.0, "delta0": "0"}, "delta0 = '0' is not a number"),
        ({"v0": 10.0, "xf": (0.0, np.inf, 3.0)}, "xf[1] is inf (must be finite)"),
        ({"v0": 10.0, "origin": (0.0, NAN, 0.0)}, "origin[1] is nan (must be finite)"),
    ],
)
def test_both_clients_check_a_grid_and_an_origin_before_sending(kwargs: dict[str, Any], message: str) -> None:
    with RestClient(NOWHERE_HTTP, timeout_s=2) as rest, GrpcClient(NOWHERE_GRPC, timeout_s=2) as client:
        for grid in (rest.grid, client.grid):
            with pytest.raises(InvalidQueryError, match=re.escape(message)):
                grid(**kwargs)
        if "origin" in kwargs:
            for predict in (rest.predict, client.predict):
                with pytest.raises(InvalidQueryError, match=r"origin\[1\] is nan"):
                    predict([10, 0, 30, 2, 0.16], origin=kwargs["origin"])


def test_good_queries_keep_their_values() -> None:
    q = [[10, 0, 30, 2, 0.16], [np.float32(3.5), 0.1, 12, -1, 0]]
    np.testing.assert_array_equal(as_queries(q), np.asarray(q, dtype=np.float32))
    assert as_queries([10, 0, 30, 2, 0.16]).shape == (1, 5)
    assert as_queries(np.ones((4, 5), np.float64)).dtype == np.dtype("<f4")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["nan", "0", "30", "2", "0.1"], "mp-rbfn predict: error: query 0: v0 is nan (must be finite)"),
        (["10", "0", "30", "2"], f"mp-rbfn predict: error: {FIVE_OR_SIX}, got 4"),
    ],
)
def test_predict_cli_says_what_is_wrong_in_one_line(argv: list[str], message: str) -> None:
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "predict", *argv, "--url", NOWHERE_HTTP]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stdout == "", done.stderr
    assert done.stderr.strip() == message
