"""The Open Inference Protocol v2 codec (``mp_rbfn/service/core/v2.py``) without a transport: request headers
and binary tensor data in, replies out, every refusal named; metadata from a real core on the shipped model."""

from __future__ import annotations

import asyncio
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest

from mp_rbfn import __version__
from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.kernel.errors import MalformedRequestError, ModelNotFoundError
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.core import v2

Q = np.array([[10, 0, 30, 2, 0.16], [5, 0.1, 20, -1, 0]], dtype=np.float32)


def header(**over: Any) -> dict[str, Any]:
    spec = {"name": "queries", "datatype": "FP32", "shape": [2, 5], "data": Q.reshape(-1).tolist()}
    return {"inputs": [spec], **over}


def test_server_metadata() -> None:
    assert v2.server_metadata() == {"name": "mp-rbfn", "version": __version__, "extensions": ["binary_tensor_data"]}
    assert v2.OUTPUTS == ("trajectories", "accelerations", "p_feasible", "kinematic_violation", "in_domain")
    assert v2.HEADER_LENGTH == "Inference-Header-Content-Length"


def test_model_metadata_from_a_real_core(tmp_path: Path) -> None:
    from mp_rbfn.service.core.dataplane import InferenceCore
    from mp_rbfn.service.settings import ServeSettings

    for version in ("1", "2"):
        shutil.copytree(REPO_MODELS_DIR / "mp-rbfn" / "1", tmp_path / "mp-rbfn" / version)

    async def main() -> tuple[dict[str, Any], dict[str, Any]]:
        core = InferenceCore(ServeSettings.load(models_dir=tmp_path, threads=1))
        await core.start()
        try:
            return v2.model_metadata(core, "mp-rbfn", None), v2.model_metadata(core, "mp-rbfn", 1)
        finally:
            await core.drain(1.0)

    every, one = asyncio.run(main())
    assert every == {
        "name": "mp-rbfn", "versions": ["1", "2"], "platform": "onnxruntime_onnx",
        "inputs": [{"name": "queries", "datatype": "FP32", "shape": [-1, 5]}],
        "outputs": [{"name": "trajectories", "datatype": "FP32", "shape": [-1, 31, 5]},
                    {"name": "p_feasible", "datatype": "FP32", "shape": [-1]},
                    {"name": "kinematic_violation", "datatype": "FP32", "shape": [-1]},
                    {"name": "in_domain", "datatype": "BOOL", "shape": [-1]}],
        "parameters": {"vehicle": "paper", **{f"vehicle.{k}": v for k, v in PAPER.numbers().items()},
                       "query_fields": "v0,delta0,xf,yf,thetaf", "ocp_variant": "free-a0", "outputs": "trajectories"},
    }  # fmt: skip
    assert one["versions"] == ["1"] and one["outputs"] == every["outputs"]
    assert every["parameters"]["vehicle.wheelbase_m"] == 2.6  # a manifest from before profiles is the paper's


@pytest.mark.parametrize(("datatype", "dtype"), [("FP32", "<f4"), ("FP64", "<f8"), ("FP16", "<f2")])
def test_binary_inputs_of_each_float_type(datatype: str, dtype: str) -> None:
    raw = Q.astype(dtype).tobytes()
    got = v2.decode_input("queries", datatype, [2, 5], raw, None)
    assert got.dtype == np.float32 and got.shape == (2, 5)
    np.testing.assert_allclose(got, Q, rtol=1e-3)


def test_json_inputs_nested_or_flat() -> None:
    for data in (Q.tolist(), Q.reshape(-1).tolist()):
        got = v2.decode_input("queries", "FP32", [2, 5], None, data)
        assert got.dtype == np.float32 and got.shape == (2, 5)
        np.testing.assert_array_equal(got, Q)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("q", "FP32", [2, 5], None, []), "unknown input 'q'; the model takes one input 'queries' \\[N, 5\\]"),
        (("queries", "INT32", [2, 5], None, []), "input 'queries': datatype 'INT32' unsupported; send FP32"),
        (("queries", "FP32", [10], None, []), r"shape must be \[N, 5\] with N >= 1, got \[10\]"),
        (("queries", "FP32", [2, 4], None, []), r"got \[2, 4\]"),
        (("queries", "FP32", [0, 5], None, []), r"got \[0, 5\]"),
        (("queries", "FP32", [1, 5, 1], None, []), r"got \[1, 5, 1\]"),
        (("queries", "FP32", [2, 5], b"\0" * 39, None), r"39 bytes do not hold \[2, 5\] FP32 \(40 bytes\)"),
        (("queries", "FP64", [1, 5], b"\0" * 20, None), r"20 bytes do not hold \[1, 5\] FP64 \(40 bytes\)"),
        (("queries", "FP32", [2, 5], None, [1, 2, 3]), r"3 values do not fill shape \[2, 5\]"),
        (("queries", "FP32", [1, 5], None, ["a", 1, 2, 3, 4]), 'data\\[0\\] \\(v0 of query 0\\) is "a", not a number'),
        (("queries", "FP32", [1, 5], None, [1, 2, True, 3, 4]), r"data\[2\] \(xf of query 0\) is true, not a number"),
        (("queries", "FP32", [1, 5], None, [1, 2, 3, 4, None]), r"data\[4\] \(thetaf of query 0\) is null"),
        (("queries", "FP32", [1, 5], None, [[1, 2], [3]]), "data must be numbers: rows of different lengths"),
    ],
)
def test_bad_inputs_are_named(args: tuple[Any, ...], message: str) -> None:
    with pytest.raises(MalformedRequestError, match=message):
        v2.decode_input(*args)


def test_output_names() -> None:
    assert [v2.check_output_name(n) for n in v2.OUTPUTS] == list(v2.OUTPUTS)
    with pytest.raises(MalformedRequestError, match="unknown output 'x'; the outputs are trajectories, accelerations, "
                                                    "p_feasible, kinematic_violation"):  # fmt: skip
        v2.check_output_name("x")


def test_output_tensors_in_request_order_trajectories_by_default() -> None:
    class Result:
        trajectories = np.zeros((2, 31, 5), np.float64)
        p_feasible = np.array([0.5, 1.0])
        kinematic_violation = np.array([0.0, 2.0], np.float32)

    got = v2.output_tensors(["kinematic_violation", "p_feasible"], Result())
    assert [n for n, _ in got] == ["kinematic_violation", "p_feasible"] and all(a.dtype == np.float32 for _, a in got)
    default = v2.output_tensors([], Result())
    assert [n for n, _ in default] == ["trajectories"] and default[0][1].dtype == np.float32
    assert default[0][1].shape == (2, 31, 5)


@pytest.mark.parametrize(("text", "want"), [("0", 0), ("17", 17), ("007", 7), (None, None), ("", None), ("²", None),
                                            ("-1", None), ("1.5", None), ("١", None), (" 1", None)])  # fmt: skip
def test_decimal(text: str | None, want: int | None) -> None:
    assert v2.decimal(text) == want


def test_versions() -> None:
    assert v2.parse_version(None) is None and v2.parse_version("") is None
    assert v2.parse_version("1") == 1 and v2.parse_version("12") == 12
    for bad in ("0", "-1", "x", "²", "1.0"):
        with pytest.raises(ModelNotFoundError, match=f"version '{bad}' is not a positive integer"):
            v2.parse_version(bad)


def test_split_body_with_and_without_binary() -> None:
    head = orjson.dumps(header())
    got, binary = v2.split_body(head, None)
    assert got == header() and binary == b""
    got, binary = v2.split_body(head + b"\x01\x02", str(len(head)))
    assert got == header() and binary == b"\x01\x02"
    got, binary = v2.split_body(head, str(len(head)))  # the whole body is the header
    assert binary == b""
    for bad in ("x", "-1", str(len(head) + 3), "²"):
        with pytest.raises(MalformedRequestError, match=f"Inference-Header-Content-Length '{bad}' does not fit a "
                                                        f"{len(head)}-byte body"):  # fmt: skip
            v2.split_body(head, bad)
    with pytest.raises(MalformedRequestError, match="not valid JSON"):
        v2.split_body(head, str(len(head) - 1))
    for body in (b"[]", b'{"inputs": []}', b'{"inputs": {}}', b"{}", b"3"):
        with pytest.raises(MalformedRequestError, match='needs "inputs"'):
            v2.split_body(body, None)


def test_decode_request_json_defaults() -> None:
    got = v2.decode_request(header(), b"")
    np.testing.assert_array_equal(got.queries, Q)
    assert (got.outputs, got.wants_binary, got.strict, got.id) == ([], False, None, None)


def test_decode_request_binary_outputs_strict_and_id() -> None:
    spec = {"name": "queries", "datatype": "FP32", "shape": [2, 5], "parameters": {"binary_data_size": 40}}
    req = {"id": "r1", "inputs": [spec], "parameters": {"binary_data_output": True, "strict": False},
           "outputs": [{"name": "p_feasible"}, {"name": "trajectories"}]}  # fmt: skip
    got = v2.decode_request(req, Q.tobytes())
    np.testing.assert_array_equal(got.queries, Q)
    assert (got.outputs, got.wants_binary, got.strict, got.id) == (["p_feasible", "trajectories"], True, False, "r1")
    # an output's binary_data overrides the request's; the last one that says so wins
    req["outputs"] = [{"name": "trajectories", "parameters": {"binary_data": False}}, {"name": "p_feasible"}]
    assert v2.decode_request(req, Q.tobytes()).wants_binary is False
    req["parameters"] = {}
    req["outputs"] = [{"name": "trajectories", "parameters": {"binary_data": True}}]
    assert v2.decode_request(req, Q.tobytes()).wants_binary is True
    req["parameters"] = {"strict": True}
    assert v2.decode_request(req, Q.tobytes()).strict is True


@pytest.mark.parametrize(
    ("req", "binary", "message"),
    [
        ({"inputs": [header()["inputs"][0]] * 2}, b"", "exactly one input \\('queries'\\), got 2"),
        ({"inputs": [{"name": "queries", "datatype": "FP32", "shape": [2, 5]}]}, b"",
         "input 'queries' has neither data nor binary_data_size"),
        ({"inputs": [{"name": "queries", "datatype": "FP32", "shape": [2, 5], "parameters": {"binary_data_size": 41}}]},
         Q.tobytes(), "binary_data_size 41 does not match the 40 binary bytes"),
        ({"inputs": [{"name": "queries", "datatype": "FP32", "shape": [2.5, 5], "data": []}]}, b"", "inputs.0.shape.0"),
        ({"inputs": [3]}, b"", "inputs.0: must be an object"),
        ({"inputs": [header()["inputs"][0]], "outputs": [{"name": "nope"}]}, b"", "unknown output 'nope'"),
        ({"inputs": [header()["inputs"][0]], "parameters": {"strict": "false"}}, b"", "parameters.strict"),
        ({"inputs": []}, b"", "the inference request header: inputs"),
    ],
)  # fmt: skip
def test_bad_requests_are_named(req: dict[str, Any], binary: bytes, message: str) -> None:
    with pytest.raises(MalformedRequestError, match=message):
        v2.decode_request(req, binary)


def test_many_problems_are_summarised() -> None:
    req = {"inputs": [{"name": 1, "datatype": 2, "shape": "x"}], "id": 3, "outputs": 4, "parameters": 5}
    with pytest.raises(MalformedRequestError, match=r"; and 1 more$") as err:
        v2.decode_request(req, b"")
    assert str(err.value).count(";") == 5


def test_encode_reply_json() -> None:
    tensors = [("trajectories", np.arange(10, dtype=np.float32).reshape(2, 5)), ("p_feasible", np.array([0.5, 1]))]
    body, length = v2.encode_reply("abc", "mp-rbfn", 3, tensors, False)
    assert length is None
    assert json.loads(body) == {
        "model_name": "mp-rbfn", "model_version": "3", "id": "abc",
        "outputs": [{"name": "trajectories", "datatype": "FP32", "shape": [2, 5], "data": list(range(10))},
                    {"name": "p_feasible", "datatype": "FP32", "shape": [2], "data": [0.5, 1.0]}],
    }  # fmt: skip
    body, _ = v2.encode_reply(None, "m", 1, tensors[:1], False)
    assert "id" not in json.loads(body)


def test_encode_reply_binary() -> None:
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    b = np.array([7.0, 8.0], dtype=np.float64)
    body, length = v2.encode_reply(None, "m", 2, [("trajectories", a), ("p_feasible", b)], True)
    assert length is not None
    head = json.loads(body[:length])
    assert head["outputs"] == [
        {"name": "trajectories", "datatype": "FP32", "shape": [2, 3], "parameters": {"binary_data_size": 24}},
        {"name": "p_feasible", "datatype": "FP32", "shape": [2], "parameters": {"binary_data_size": 8}},
    ]
    assert body[length:] == a.tobytes() + b.astype("<f4").tobytes()


def test_problems_are_named_exactly() -> None:
    bad_shape = {"inputs": [{"name": "queries", "datatype": "FP32", "shape": [2.5, 5], "data": []}]}
    with pytest.raises(MalformedRequestError) as err:
        v2.decode_request(bad_shape, b"")
    assert str(err.value) == "the inference request header: inputs.0.shape.0: Input should be a valid integer"
    two = {"inputs": [{"name": 1, "datatype": "FP32", "shape": [1, 5], "data": []}], "id": 2}
    with pytest.raises(MalformedRequestError) as err:
        v2.decode_request(two, b"")
    assert str(err.value) == ("the inference request header: id: Input should be a valid string; inputs.0.name: "
                              "Input should be a valid string")  # fmt: skip
    with pytest.raises(MalformedRequestError) as err:
        v2.decode_request([], b"")  # type: ignore[arg-type]
    assert str(err.value) == "the inference request header: header: must be an object"


def test_a_header_without_inputs_is_named_exactly() -> None:
    with pytest.raises(MalformedRequestError) as err:
        v2.split_body(b"{}", None)
    assert str(err.value) == 'the inference request needs "inputs": [{name, shape, datatype, data}]'


def test_five_problems_are_listed_without_a_remainder() -> None:
    req = {"inputs": [{"name": 1, "datatype": 2, "shape": "x"}], "id": 3, "outputs": 4}
    with pytest.raises(MalformedRequestError) as err:
        v2.decode_request(req, b"")
    assert str(err.value).count(": Input should be") == 5 and not str(err.value).endswith("more")
